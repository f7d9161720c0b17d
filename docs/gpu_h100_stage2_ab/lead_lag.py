"""What moves first when the `wm` learner's real reward crashes: the median profile around each crash.

    python docs/gpu_h100_stage2_ab/lead_lag.py docs/gpu_h100_stage2_ab/A_metrics.csv.gz [--from 1943]

A crash onset: the first iteration with a real reward per step below 0 after a mean of more
than 0.035 over the iterations 20 to 5 before it, at least 60 iterations after the previous onset.
For each metric, each onset's value at lags -12..+4 iterations minus the metric's median over
lags -40..-15 of that onset; printed is the median over the onsets. Stage 1 rows (iterations
<= --from) are left out.
"""

import argparse
import csv
import gzip
import math
import statistics as st

KEYS = ("rollout/reward", "wm/grad_norm_actor", "loss/model", "loss/critic", "wm/imagined_return",
        "wm/imagined_survival", "wm/imagined_reward_action_rate", "wm/critic_target", "wm/grad_norm_critic")
LAGS = range(-12, 5, 2)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("metrics")
    ap.add_argument("--from", dest="split", type=int, default=1943)
    a = ap.parse_args()
    opener = gzip.open if a.metrics.endswith(".gz") else open
    with opener(a.metrics, "rt", newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(float(r["iteration"])) > a.split]

    def col(key):
        return [float(r[key]) if r.get(key) not in (None, "") else math.nan for r in rows]

    rw = col("rollout/reward")
    onsets = []
    for k in range(20, len(rows)):
        if rw[k] < 0 and st.mean(rw[k - 20:k - 5]) > 0.035 and (not onsets or k - onsets[-1] > 60):
            onsets.append(k)
    print(f"{a.metrics}: {len(onsets)} crash onsets, at iterations "
          f"{', '.join(str(int(float(rows[k]['iteration']))) for k in onsets)}")
    print("| metric (minus its level before) | " + " | ".join(f"lag {d:+d}" for d in LAGS) + " |")
    print("|---|" + "---|" * len(LAGS))
    for key in KEYS:
        v = col(key)
        prof = []
        for lag in LAGS:
            vals = []
            for k in onsets:
                base = [x for x in v[max(0, k - 40):k - 15] if math.isfinite(x)]
                if 0 <= k + lag < len(v) and base and math.isfinite(v[k + lag]):
                    vals.append(v[k + lag] - st.median(base))
            prof.append(st.median(vals) if vals else math.nan)
        print(f"| {key} | " + " | ".join(f"{x:+.3f}" for x in prof) + " |")


if __name__ == "__main__":
    main()
