"""Runs of one stretch side by side: medians of the main signals by fifth of the common iterations.

    python docs/gpu_h100_stage2_ab/by_fifth.py docs/gpu_h100_stage2_ab/cpu_B64_metrics.csv.gz \
        docs/gpu_h100_stage2_ab/cpu_lr3e-4_metrics.csv.gz [--from 1943]

Each run's rows after --from (the resumed artifact's last iteration) are cut to the length of the
shortest run, split into five equal parts; each cell is the median of that part (the counts
`term/*` are sums). The last lines: the largest actor-gradient norm over its median, the rows with
a real reward per step below 0 after the first 300, and the longest mean tracking episode.
"""

import argparse
import csv
import math
import statistics as st
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repo root: experiments/
from experiments.ablation_table import read_rows  # noqa: E402

MEDIANS = ("rollout/reward", "episode/length_tracking", "wm/update_norm_actor", "wm/ema_gap_actor",
           "wm/grad_norm_actor", "wm/imagined_return", "loss/model", "wm/model_loss_command",
           "wm/model_loss_recovery", "gate/motion_weight_recovery", "gate/motion_weight_target_recovery", "loss/gate_ce")
SUMS = ("term/recovery_success_down", "term/recovery_timeout_down")


def load(path: Path, split: int) -> list[dict]:
    """The rows after iteration ``split`` (`read_rows`: a run folder, a .csv or a .csv.gz)."""
    return [r for r in read_rows(path) if int(float(r["iteration"])) > split]


def col(rows, key):
    return [float(r[key]) if r.get(key) not in (None, "") else math.nan for r in rows]


def label(p: Path) -> str:
    """``B_metrics.csv.gz`` -> ``B``; a run folder or its ``metrics.csv`` -> the folder's name."""
    stem = p.name.removesuffix(".gz").removesuffix(".csv").removesuffix("_metrics")
    return p.parent.name if stem == "metrics" else stem


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("metrics", nargs="+", type=Path, help="metrics CSVs (.csv / .csv.gz) or run folders")
    ap.add_argument("--from", dest="split", type=int, default=1943)
    a = ap.parse_args()
    names = [label(p) for p in a.metrics]
    if len(set(names)) < len(names):
        raise SystemExit(f"error: two runs share the label {max(names, key=names.count)!r} "
                         "(the file name less .csv/.gz/_metrics, or the folder of a metrics.csv): rename one")
    try:
        runs = {name: load(p, a.split) for name, p in zip(names, a.metrics)}
    except (OSError, ValueError, EOFError, csv.Error) as e:  # read_rows' messages name the file
        raise SystemExit(f"error: {e}")
    n = min(len(r) for r in runs.values())
    if n < 5:
        raise SystemExit(f"error: {min(runs, key=lambda k: len(runs[k]))}: {n} rows after iteration {a.split}, need 5")
    print(f"{n} common iterations after {a.split}, medians (sums for term/*) by fifth")
    edges = [round(n * k / 5) for k in range(6)]
    for key in MEDIANS + SUMS:
        print(f"\n{key}")
        for name, rows in runs.items():
            v = col(rows[:n], key)
            cells = []
            for lo, hi in zip(edges, edges[1:]):
                part = [x for x in v[lo:hi] if math.isfinite(x)]
                cells.append(float("nan") if not part else (sum(part) if key in SUMS else st.median(part)))
            print(f"  {name:>14s} " + " ".join(f"{c:9.4g}" for c in cells))
    print()
    for name, rows in runs.items():
        g = [x for x in col(rows[:n], "wm/grad_norm_actor") if math.isfinite(x)]
        rw = col(rows[:n], "rollout/reward")
        ln = [x for x in col(rows[:n], "episode/length_tracking") if math.isfinite(x)]
        print(f"{name:>14s}: max grad/median {max(g) / st.median(g):6.1f}, reward<0 rows after 300: "
              f"{sum(1 for x in rw[300:] if x < 0)}, longest tracking episode {max(ln):.0f} steps")


if __name__ == "__main__":
    main()
