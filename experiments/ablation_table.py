"""The ablation table of several runs at equal iterations: one metric's mean per iteration window.

    python -m experiments.ablation_table docs/cpu_dance64/wm_moe_*_metrics.csv.gz [--window 130] [--windows 4]
        [--metric episode/length_tracking] [--median wm/grad_norm_actor] [--out curves.png] [--labels ...]

Reads ``metrics.csv`` files (plain or gzip, a run folder or the file), and prints a markdown table:
per run, the mean of ``--metric`` over iterations 1..w, w+1..2w, ... (finite values only; ``-``
for a window without one), the iterations logged, and the median of each ``--median`` metric over
the same windows' rows. ``--out`` also plots ``--metric``'s running mean (40 rows) against the
iteration. This is the table of the README's "What holds `wm` back" (single runs: they rank
settings, differences under about 4 steps are noise).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import math
import statistics
import sys
from pathlib import Path


def read_rows(path: Path) -> list[dict]:
    """The rows of a metrics CSV (``path`` a run folder, a ``.csv`` or a ``.csv.gz``)."""
    if path.is_dir():
        path = path / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no metrics CSV")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "iteration" not in rows[0]:
        raise ValueError(f"{path}: no 'iteration' column (is it a metrics.csv?)")
    return rows


def points(rows, key: str) -> list[tuple[int, float]]:
    """(iteration, value) of the rows with a finite ``key`` (empty and non-numeric cells skipped)."""
    out = []
    for r in rows:
        try:
            it, v = int(r["iteration"]), float(r.get(key) or "nan")
        except ValueError:
            continue
        if math.isfinite(v):
            out.append((it, v))
    return out


def _values(rows, key: str, lo: int, hi: int) -> list[float]:
    return [v for it, v in points(rows, key) if lo <= it <= hi]


def window_means(rows, key: str, window: int, windows: int) -> list[float]:
    """Mean of ``key`` over iterations 1..window, window+1..2 window, ... (NaN where none)."""
    out = []
    for k in range(windows):
        v = _values(rows, key, k * window + 1, (k + 1) * window)
        out.append(sum(v) / len(v) if v else float("nan"))
    return out


def label_of(path: Path) -> str:
    name = path.name if path.is_dir() else path.name.split(".")[0]
    return name.removesuffix("_metrics")


def table(runs, labels, metric: str, medians, window: int, windows: int) -> str:
    """``runs``: the rows of each run (`read_rows`)."""
    fmt = lambda x: "-" if not math.isfinite(x) else f"{x:.3g}"
    head = f"| run | iterations | {metric} per {window} iterations |" + "".join(f" median {m} |" for m in medians)
    lines = [head, "|" + "---|" * (3 + len(medians))]
    for rows, label in zip(runs, labels):
        means = window_means(rows, metric, window, windows)
        meds = []
        for m in medians:
            v = _values(rows, m, 1, window * windows)
            meds.append(statistics.median(v) if v else float("nan"))
        lines.append(f"| {label} | {len(rows)} | {', '.join(fmt(x) for x in means)} |"
                     + "".join(f" {fmt(x)} |" for x in meds))
    return "\n".join(lines)


def plot(runs, labels, metric: str, out: Path, xmax: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    colors = plt.cm.tab10.colors if len(runs) <= 10 else plt.cm.tab20.colors
    for i, (rows, label) in enumerate(zip(runs, labels)):
        pts = points(rows, metric)
        ys = [sum(p[1] for p in pts[max(0, j - 39): j + 1]) / len(pts[max(0, j - 39): j + 1]) for j in range(len(pts))]
        ax.plot([p[0] for p in pts], ys, lw=1.6, label=label, color=colors[i % len(colors)])
    ax.set_xlim(0, xmax)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"{metric}, running mean of 40 rows")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="metrics CSVs (.csv / .csv.gz) or run folders")
    ap.add_argument("--labels", nargs="*", default=None)
    ap.add_argument("--metric", default="episode/length_tracking")
    ap.add_argument("--median", nargs="*", default=[], help="metrics whose median over the windows is printed")
    ap.add_argument("--window", type=int, default=130)
    ap.add_argument("--windows", type=int, default=4)
    ap.add_argument("--out", type=Path, default=None, help="also plot the metric's curves here (png)")
    a = ap.parse_args(argv)
    labels = a.labels or [label_of(p) for p in a.runs]
    if len(labels) != len(a.runs):
        print(f"error: --labels: {len(labels)} labels for {len(a.runs)} runs", file=sys.stderr)
        return 2
    if a.window < 1 or a.windows < 1:
        print("error: --window and --windows must be >= 1", file=sys.stderr)
        return 2
    runs = []
    for path in a.runs:  # every file read before anything is printed
        try:
            runs.append(read_rows(path))
        except (FileNotFoundError, ValueError) as e:  # the message names the file
            print(f"error: {e}", file=sys.stderr)
            return 2
        except (OSError, EOFError, csv.Error, UnicodeDecodeError) as e:  # not gzip, truncated, unreadable
            print(f"error: {path}: {e}", file=sys.stderr)
            return 2
    print(table(runs, labels, a.metric, a.median, a.window, a.windows))
    if a.out:
        try:
            plot(runs, labels, a.metric, a.out, a.window * (a.windows + 2))
        except (OSError, ImportError) as e:
            print(f"error: --out {a.out}: {e}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
