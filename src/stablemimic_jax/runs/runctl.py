"""Host-loop control of a training run: stop signals and the non-finite update guard.

* ``StopSignals``: inside ``with StopSignals() as stop:`` the first SIGINT or SIGTERM only sets
  ``stop.signum``; the loop finishes the iteration under way, saves a checkpoint (+ artifact) and
  raises ``Interrupted`` (exit status 128 + signal: 130 for SIGINT, 143 for SIGTERM). The handlers
  then fall back to the OS default, so a second signal kills the process at once (a checkpoint
  being written then stays incomplete and is ignored by resume).
* ``NonfiniteGuard``: reads the update's ``guard/nonfinite_update`` metric (1.0 when the update
  found a non-finite loss / gradient / param / normalizer and skipped itself, leaving the state
  unchanged); every skip is reported with its count, ``limit`` skips in a row stop the run.
"""

from __future__ import annotations

import os
import signal
import threading
from typing import Any

from stablemimic_jax.learning.state import GUARD_METRIC  # noqa: F401  (the learner writes it)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TrainingError(RuntimeError):
    """The run stopped because it cannot go on (e.g. non-finite updates); CLI exit status 1."""


class Interrupted(Exception):
    """The run stopped on SIGINT/SIGTERM after saving (``checkpoint`` is None when no iteration
    ran since the start, so there was nothing new to save)."""

    def __init__(self, signum: int, iteration: int, checkpoint=None, message: str = ""):
        super().__init__(message or f"interrupted by {signal.Signals(signum).name} at iteration {iteration}")
        self.signum = signum
        self.iteration = iteration
        self.checkpoint = checkpoint

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum)


class StopSignals:
    """Turn the first SIGINT/SIGTERM into a stop request (see the module docstring). Outside
    the main thread (where Python cannot install handlers) it does nothing."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        for s in STOP_SIGNALS:  # a second signal: the OS default, i.e. die at once
            signal.signal(s, signal.SIG_DFL)
        # os.write, not print: the handler may run in the middle of a print to the same stream
        name = signal.Signals(signum).name
        os.write(2, f"\n{name}: finishing this iteration, then saving a checkpoint and stopping "
                    f"({name} again aborts at once)\n".encode())

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()


class NonfiniteGuard:
    """Count skipped (non-finite) updates; ``observe`` returns True once ``limit`` are in a row."""

    def __init__(self, limit: int, stream=None):
        self.limit = limit
        self.stream = stream
        self.in_row = 0
        self.total = 0
        self.first_in_row: int | None = None

    @staticmethod
    def skipped(metrics: dict) -> bool:
        v = metrics.get(GUARD_METRIC, 0.0)
        return float(v) > 0.5

    def observe(self, iteration: int, metrics: dict) -> bool:
        """``iteration``: the one whose update this was (1-based). Prints a warning per skip."""
        if not self.skipped(metrics):
            self.in_row, self.first_in_row = 0, None
            return False
        self.in_row += 1
        self.total += 1
        if self.first_in_row is None:
            self.first_in_row = iteration
        print(f"warning: iteration {iteration}: non-finite loss/gradient/state, update skipped "
              f"({self.in_row} in a row, {self.total} in this run; the run stops after {self.limit} in a row)",
              file=self.stream, flush=True)
        return self.in_row >= self.limit
