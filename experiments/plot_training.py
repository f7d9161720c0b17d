"""Training curves of a run folder: reward by term, episode length by regime, std, KL/lr, gate, episode ends.

    python -m experiments.plot_training runs/moe-XXXX --out docs/training_curves.png [--title T]

Reads the run's metrics.csv (one row per logged iteration; a duplicated iteration keeps its last
row) and writes one PNG with six panels.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

from stablemimic_jax.envs.regimes import REGIME_NAMES



def read_metrics(run_dir: Path) -> dict[str, list[float]]:
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no metrics.csv (is {run_dir} a training run folder?)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no logged iterations yet")
    # A run resumed by an older trainer (or a crash between log and checkpoint) may have logged an
    # iteration twice: keep the last row of each iteration, in iteration order.
    by_it: dict[float, dict] = {}
    for r in rows:
        try:
            key = float(r.get("iteration"))
        except (TypeError, ValueError):
            continue
        by_it.pop(key, None)
        by_it[key] = r
    rows = [by_it[k] for k in sorted(by_it)]
    if not rows:
        raise ValueError(f"{path}: no row has a numeric iteration")

    def num(v: str) -> float:
        try:
            return float(v)
        except (TypeError, ValueError):
            return math.nan

    return {k: [num(r.get(k)) for r in rows] for k in rows[0]}


def plot(m: dict[str, list[float]], out: Path, title: str) -> None:
    """Six panels: reward per step by term, episode length by start regime, action std, approx KL
    and lr, gate weight by target, and recovery successes / timeouts per rollout. Panels whose
    metrics a (older) run did not log fall back to what it has."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = m["iteration"]
    fig, ax = plt.subplots(2, 3, figsize=(16, 8))
    a = ax[0, 0]
    terms = [k for k in m if k.startswith("reward/")]
    a.plot(it, m["rollout/reward"], "k.-", lw=2, label="total")
    for k in terms or ["rollout/reward_task"]:
        a.plot(it, m[k], lw=1, label=k.split("/", 1)[1])
    a.axhline(0.0, color="0.5", lw=0.5)
    a.set(title="reward per step, by term", xlabel="iteration")
    a.legend(fontsize=6, ncol=2)
    a = ax[0, 1]
    a.plot(it, m["episode/length"], ".-", label="all")
    for r in ("tracking", "recovery"):
        if f"episode/length_{r}" in m:
            a.plot(it, m[f"episode/length_{r}"], ".-", label=f"{r} resets")
    a.set(title="episode length (finished episodes)", xlabel="iteration", ylabel="steps (50 Hz)")
    a.legend(fontsize=7)
    a = ax[0, 2]
    a.plot(it, m["ppo/std"], ".-")
    a.set(title="action std (shared)", xlabel="iteration")
    a = ax[1, 0]
    a.semilogy(it, m["ppo/approx_kl"], ".-", label="approx KL")
    a.semilogy(it, m["ppo/lr"], ".-", label="lr")
    a.set(title="approx KL and learning rate", xlabel="iteration")
    a.legend(fontsize=7)
    a = ax[1, 1]
    keys = [k for k in ("gate/motion_weight_target_motion", "gate/motion_weight_target_recovery") if k in m]
    keys = keys or [f"gate/motion_weight_{r}" for r in REGIME_NAMES if f"gate/motion_weight_{r}" in m]
    for k in keys:
        a.plot(it, m[k], ".-", label=k.split("/", 1)[1])
    a.set(title="gate weight of the motion expert", xlabel="iteration", ylim=(-0.02, 1.02))
    a.legend(fontsize=7)
    a = ax[1, 2]
    succ = m.get("term/recovery_success", m.get("counts/recoveries"))
    fail = m.get("term/recovery_timeout", m.get("counts/recovery_failures"))
    if succ is not None:
        a.plot(it, succ, ".-", label="recovery successes")
    if fail is not None:
        a.plot(it, fail, ".-", label="recovery timeouts")
    for k in ("term/tracking_ee_height", "term/tracking_anchor_height", "term/tracking_anchor_ori"):
        if k in m:
            a.plot(it, m[k], lw=0.8, label=k.split("/", 1)[1])
    a.set(title="episode ends per rollout", xlabel="iteration")
    a.legend(fontsize=6)
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--title", default=None)
    args = p.parse_args(argv)
    try:
        m = read_metrics(args.run_dir)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    plot(m, args.out, args.title or str(args.run_dir))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
