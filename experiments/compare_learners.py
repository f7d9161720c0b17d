"""Learning curves of several runs side by side, against training minutes (PPO against ``wm``).

    python -m experiments.compare_learners RUN_A RUN_B ... --out docs/learners.png [--labels A B] [--title T]

Reads each run's ``metrics.csv`` and plots, against the cumulative training time of the logged
iterations (``time/iteration_s``; compile left out) and against env steps: the normalized tracking
return of finished tracking episodes, the tracking episode length (s), the reward per real env
step, and the share of finished recoveries that succeeded (successes / (successes + timeouts),
summed over the window: iterations of the two learners hold different numbers of env steps). Curves are running means over a window of the
run's rows (episodes finish rarely at 64 envs, so single rows are noisy; rows without a finished
episode are skipped). Prints a table: minutes, env steps and the last-window means per run.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from experiments.plot_training import read_metrics

PANELS = (("episode/normalized_tracking_return", "normalized tracking return", 1.0),
          ("episode/length_tracking", "tracking episode length (s)", 0.02),
          ("rollout/reward", "reward per env step", 1.0),
          ("recovery/success_share", "recovery successes / (successes + timeouts)", 1.0))


def _smooth(xs: list[float], ys: list[float], window: int) -> tuple[list[float], list[float]]:
    pts = [(x, y) for x, y in zip(xs, ys) if math.isfinite(y)]
    out_x, out_y = [], []
    for i in range(len(pts)):
        w = [p[1] for p in pts[max(0, i - window + 1): i + 1]]
        out_x.append(pts[i][0])
        out_y.append(sum(w) / len(w))
    return out_x, out_y


def _series(m: dict, key: str) -> list[float]:
    return [float(v) for v in m.get(key, [])] or [math.nan] * len(m["iteration"])


def success_share(m: dict, window: int) -> list[float]:
    """successes / (successes + timeouts) over the last ``window`` rows (NaN with none finished)."""
    ok, bad = _series(m, "term/recovery_success"), _series(m, "term/recovery_timeout")
    out = []
    for i in range(len(ok)):
        a = sum(v for v in ok[max(0, i - window + 1): i + 1] if math.isfinite(v))
        b = sum(v for v in bad[max(0, i - window + 1): i + 1] if math.isfinite(v))
        out.append(a / (a + b) if a + b > 0 else math.nan)
    return out


def summarize(runs: list[tuple[str, dict]], window: int) -> str:
    head = ["run", "iterations", "minutes", "env steps"] + [p[1] for p in PANELS] + ["recovery timeouts / row"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, m in runs:
        minutes = sum(v for v in _series(m, "time/iteration_s") if math.isfinite(v)) / 60.0
        row = [label, f"{int(m['iteration'][-1])}", f"{minutes:.1f}", f"{int(m['env_steps'][-1]):,}"]
        for key, _, scale in PANELS + (("term/recovery_timeout", "", 1.0),):
            if key == "recovery/success_share":
                share = [y for y in success_share(m, window) if math.isfinite(y)]
                row.append(f"{share[-1]:.3f}" if share else "-")
                continue
            ys = [y for y in _series(m, key) if math.isfinite(y)][-window:]
            row.append(f"{scale * sum(ys) / len(ys):.3f}" if ys else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--labels", nargs="+")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="")
    ap.add_argument("--window", type=int, default=50, help="running-mean window (rows)")
    args = ap.parse_args(argv)
    labels = args.labels or [r.name for r in args.runs]
    if len(labels) != len(args.runs):
        print(f"error: {len(args.runs)} runs but {len(labels)} labels", file=sys.stderr)
        return 2
    try:
        runs = [(lab, read_metrics(r)) for lab, r in zip(labels, args.runs)]
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(PANELS), figsize=(4.2 * len(PANELS), 6.5), squeeze=False)
    for label, m in runs:
        t, acc = [], 0.0
        for v in _series(m, "time/iteration_s"):
            acc += v if math.isfinite(v) else 0.0
            t.append(acc / 60.0)
        steps = _series(m, "env_steps")
        for j, (key, name, scale) in enumerate(PANELS):
            ys = success_share(m, args.window) if key == "recovery/success_share" else \
                [scale * y for y in _series(m, key)]
            for row, xs in enumerate((t, steps)):
                x, y = _smooth(xs, ys, 1 if key == "recovery/success_share" else args.window)
                axes[row][j].plot(x, y, label=label)
                axes[row][j].set_title(name, fontsize=9)
                axes[row][j].set_xlabel("training minutes" if row == 0 else "env steps", fontsize=8)
    axes[0][0].legend(fontsize=8)
    if args.title:
        fig.suptitle(args.title)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(summarize(runs, args.window))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
