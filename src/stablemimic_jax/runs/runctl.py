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

from stablemimic_jax.learning.state import DIAG_PREFIX, GUARD_METRIC  # noqa: F401  (the learner writes them)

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


# ====================================================================== what made an update non-finite
HUGE_TERM = 1e6                   # |coefficient x term| above this: that term swamps the loss


def likely_cause(cfg, metrics: dict) -> tuple[str, str]:
    """``(setting, why)``: the config setting most likely behind a skipped (non-finite) update,
    read from the update's first minibatch (``DIAG_PREFIX`` metrics): a loss term that is
    non-finite or dwarfs the rest (times its coefficient) names its coefficient; a non-finite
    critic gradient alone names ``ppo.value_coef``; a first step whose loss and gradients were
    finite (the updates then made them non-finite) names ``ppo.learning_rate``, the fallback
    (also when no setting can be found: a term non-finite from the rollout's data)."""
    import math

    d = {k[len(DIAG_PREFIX):]: float(v) for k, v in metrics.items() if k.startswith(DIAG_PREFIX)}
    p = cfg.ppo
    lc = p.loss_config()
    align = "ppo.alignment_coef" if p.transition_coef_on == "gate_ce" else "ppo.transition_coef"
    # term: (setting, coefficient in the loss)
    terms = {"surrogate": (None, 1.0), "value": ("ppo.value_coef", lc.value_coef),
             "entropy": ("ppo.entropy_coef", -lc.entropy_coef), "gate_ce": ("ppo.gate_ce_coef", lc.gate_ce_coef),
             "gate_consistency": ("ppo.consistency_coef", lc.consistency_coef),
             "expert_alignment": (align, lc.alignment_coef)}
    grads = {n: d.get(f"grad_norm_{n}", float("nan")) for n in ("actor", "critic")}
    gtext = ", ".join(f"{n} {v:.3g}" for n, v in grads.items())
    if not d:
        return "ppo.learning_rate", "no loss diagnostics in this update's metrics"
    weighted = {t: coef * d[t] for t, (_, coef) in terms.items() if t in d and coef != 0.0}
    bad = [t for t, v in weighted.items() if not math.isfinite(v)]
    big = max(weighted, key=lambda t: abs(weighted[t]) if math.isfinite(weighted[t]) else -1.0, default=None)
    if bad:
        t = bad[0]
        setting, coef = terms[t]
        if setting is not None and math.isfinite(d[t]):  # the coefficient overflows a finite term
            return setting, f"{coef:g} x the {t} term {d[t]:.3g} overflows the loss (gradient norm {gtext})"
        return "ppo.learning_rate", (f"the {', '.join(bad)} term(s) of the first minibatch went non-finite from "
                                     f"the rollout's data, not a coefficient (gradient norm {gtext}); no "
                                     "setting found, the learning rate is the usual suspect")
    if big is not None and abs(weighted[big]) > HUGE_TERM and terms[big][0] is not None:
        return terms[big][0], (f"{terms[big][1]:g} x the {big} term ({d[big]:.3g}) = {weighted[big]:.3g} "
                               f"dwarfs the loss of the first minibatch (gradient norm {gtext})")
    if not math.isfinite(grads["critic"]) and math.isfinite(grads["actor"]):
        return "ppo.value_coef", f"the critic's gradient went non-finite in the first minibatch (gradient norm {gtext})"
    if not math.isfinite(grads["actor"]) and big is not None and terms[big][0] is not None and big != "value":
        return terms[big][0], (f"the actor's gradient went non-finite in the first minibatch; its largest term: "
                               f"{big} ({weighted[big]:.3g}; gradient norm {gtext})")
    return "ppo.learning_rate", (f"the first minibatch's loss and gradients were finite (gradient norm {gtext}); "
                                 "the steps made them non-finite")


def _setting_value(cfg, dotted: str):
    obj = cfg
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def nonfinite_advice(cfg, metrics: dict, run_dir) -> str:
    """The advice sentence of the non-finite stop: the setting most likely at fault
    (``likely_cause``) and the ``--resume ... --set`` command with the preset's value for it (a
    tenth of it when the run already uses the preset's value)."""
    from stablemimic_jax.config import make_config

    setting, why = likely_cause(cfg, metrics)
    now = _setting_value(cfg, setting)
    try:
        default = _setting_value(make_config(cfg.preset, cfg.size), setting)
    except ValueError:
        default = now
    if isinstance(now, (int, float)) and default == now:
        new, whose = now / 10.0, "a tenth of the current value"
    else:
        new, whose = default, f"the {cfg.preset} preset's value"
    return (f"likely cause: {setting}={now:g} ({why}); resume with {whose}: python -m experiments.train "
            f"--resume {run_dir} --set {setting}={new:g}")
