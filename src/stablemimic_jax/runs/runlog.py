"""The run's log: plain-text progress lines, TensorBoard scalars and ``metrics.csv``.

``RunLogger`` writes one row per logged iteration; on a resume the csv is cut back to the
restored iteration (atomic rewrite) and TensorBoard purges the later steps, so the csv holds
every logged iteration exactly once. ``progress_line`` is the one-line summary printed per
iteration.
"""

from __future__ import annotations

import csv
import io
import math
import os
import secrets
import sys
from pathlib import Path

from stablemimic_jax.runs.files import atomic_write_text
from stablemimic_jax.envs.regimes import REGIME_NAMES
from stablemimic_jax.runs.runctl import NonfiniteGuard


class RunLogger:
    """Plain-text progress lines, TensorBoard scalars and metrics.csv.

    ``start_iteration``: the iteration the run (re)starts from. ``metrics.csv`` rows with a larger
    iteration (logged after the checkpoint that is resumed) are dropped, and TensorBoard gets
    ``purge_step = start_iteration + 1`` so it hides the old events of those steps; the csv then
    holds every logged iteration exactly once. A metric that appears later (a new key) widens the
    csv header (older rows get empty cells) instead of being dropped."""

    def __init__(self, run_dir: Path, total_iterations: int, tensorboard: bool = True, stream=None,
                 start_iteration: int = 0):
        self.run_dir = run_dir
        self.total = total_iterations
        self.stream = stream or sys.stdout
        self.csv_path = run_dir / "metrics.csv"
        self._fields: list[str] | None = None
        self.dropped_rows = 0
        self.last: dict[str, float] = {}  # the metrics of the last logged row
        if self.csv_path.exists():
            self._fields, self.dropped_rows = _truncate_csv(self.csv_path, start_iteration)
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter
            tb_dir = run_dir / "tb"
            old_events = tb_dir.is_dir() and any(p.name.startswith("events.") for p in tb_dir.iterdir())
            # the suffix keeps two writers of the same second (tensorboardX names files by the
            # second) from sharing, i.e. overwriting, one events file
            self.tb = SummaryWriter(logdir=str(tb_dir), purge_step=start_iteration + 1 if old_events else None,
                                    filename_suffix=f".{os.getpid()}.{secrets.token_hex(3)}")

    def log(self, iteration: int, env_steps: int, metrics: dict[str, float]) -> None:
        row = {"iteration": iteration, "env_steps": env_steps, **metrics}
        self.last = dict(metrics)
        if self._fields is None:
            self._fields = list(row)
            with open(self.csv_path, "w", newline="") as f:
                csv.writer(f).writerow(self._fields)
        elif any(k not in self._fields for k in row):
            self._fields += [k for k in row if k not in self._fields]
            _rewrite_csv(self.csv_path, self._fields)
        with open(self.csv_path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt_csv(row.get(k, "")) for k in self._fields])
        if self.tb is not None:
            for k, v in metrics.items():
                if math.isfinite(v):  # e.g. no transition sample yet: NaN stays in the CSV only
                    self.tb.add_scalar(k, v, global_step=iteration)
            self.tb.flush()
        print(progress_line(iteration, self.total, metrics), file=self.stream, flush=True)

    def close(self):
        if self.tb is not None:
            self.tb.close()


def _read_csv(path: Path) -> tuple[list[str] | None, list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return (rows[0] or None, rows[1:]) if rows else (None, [])


def _truncate_csv(path: Path, start_iteration: int) -> tuple[list[str] | None, int]:
    """Keep the rows of iterations <= ``start_iteration`` (atomic rewrite); (header, dropped)."""
    header, rows = _read_csv(path)
    if header is None:
        return None, 0

    def keep(r):
        try:
            return int(float(r[0])) <= start_iteration
        except (IndexError, ValueError):
            return False
    kept = [r for r in rows if keep(r)]
    if len(kept) != len(rows):
        _write_csv(path, header, kept)
    return header, len(rows) - len(kept)


def _rewrite_csv(path: Path, fields: list[str]) -> None:
    header, rows = _read_csv(path)
    old = header or []
    idx = {k: i for i, k in enumerate(old)}
    _write_csv(path, fields, [[r[idx[k]] if k in idx and idx[k] < len(r) else "" for k in fields] for r in rows])


def _write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _fmt_csv(v):
    return f"{v:.8g}" if isinstance(v, float) else v


def progress_line(iteration: int, total: int, m: dict[str, float]) -> str:
    nan = float("nan")
    g = lambda k: m.get(k, nan)  # noqa: E731 - metrics may lack a key (other presets / versions)
    width = len(str(total))
    parts = [f"it {iteration:>{width}}/{total}",
             f"{g('perf/env_steps_per_s'):>9,.0f} steps/s",
             f"rollout {g('time/rollout_s'):.2f}s update {g('time/update_s'):.2f}s",
             f"reward {g('rollout/reward'):+.4f}",
             f"ep_len {g('episode/length'):6.1f}",
             f"ep_ret {g('episode/return'):+8.2f}",
             f"trk_len {g('episode/length_tracking'):5.1f}",
             f"rec ok/timeout {g('term/recovery_success'):.0f}/{g('term/recovery_timeout'):.0f} "
             f"(down {g('term/recovery_success_down'):.0f}/{g('term/recovery_timeout_down'):.0f})"]
    if m.get("assist/level", 0.0) > 0.0:  # the assist curriculum (env.regime.assist_weight)
        parts[-1] += f" assist {g('assist/level'):.2f}"
    if "gate/motion_weight_tracking" in m:
        parts.append("gate w_motion trk {:.2f} rec {:.2f} trn {:.2f}".format(
            *(g(f"gate/motion_weight_{n}") for n in REGIME_NAMES)))
    if "wm/imagined_return" in m:  # the world-model learner
        parts.append(f"trk_ret {g('episode/normalized_tracking_return'):.2f} | model {g('loss/model'):.3f} "
                     f"(step 1 {g('wm/model_loss_step_1'):.3f}) | imagined ret {g('wm/imagined_return'):+.3f} "
                     f"surv {g('wm/imagined_survival'):.2f} | critic {g('loss/critic'):.3f}")
    else:
        parts.append(f"kl {g('ppo/approx_kl'):.4f} (last {g('ppo/approx_kl_last'):.4f}) "
                     f"lr {g('ppo/lr_mean'):.1e} (max {g('ppo/lr_max'):.1e}) std {g('ppo/std'):.2f}")
    if m.get("counts/physics_overflow", 0) > 0:  # MuJoCo Warp budget hit: state was dropped
        parts.append(f"PHYSICS OVERFLOW in {g('counts/physics_overflow'):.0f} env steps "
                     "(raise env.warp_contacts_per_env / env.warp_njmax)")
    if NonfiniteGuard.skipped(m):
        parts.append("UPDATE SKIPPED (non-finite)")
    return " | ".join(parts)
