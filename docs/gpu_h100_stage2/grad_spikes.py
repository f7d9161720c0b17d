"""The actor-gradient bursts of a `--learner wm` run, and what the real reward did after each.

    python docs/gpu_h100_stage2/grad_spikes.py policies/wm_moe_two_stage/metrics.csv [--from 1943] [--above 20]

Per stage (iterations <= --from and after it): the median, 99th percentile and maximum of
``wm/grad_norm_actor``; then each burst (rows above --above, bursts split by gaps of > 10
iterations) with its peak, the peak's multiple of the stage's median, the mean reward per env step
over the 20 iterations before it and the lowest over the 15 after it.
"""

import argparse
import csv
import gzip
import math
import statistics


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("metrics")
    ap.add_argument("--from", dest="split", type=int, default=1943, help="last iteration of the first stage")
    ap.add_argument("--above", type=float, default=20.0, help="a burst: actor gradient norm above this")
    a = ap.parse_args()
    opener = gzip.open if a.metrics.endswith(".gz") else open
    with opener(a.metrics, "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    val = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else math.nan  # noqa: E731
    it = [int(float(r["iteration"])) for r in rows]
    g = [val(r, "wm/grad_norm_actor") for r in rows]
    rw = [val(r, "rollout/reward") for r in rows]
    finite = lambda xs: [x for x in xs if math.isfinite(x)]  # noqa: E731
    print("| stage | iterations | median | p99 | max | rows above |")
    print("|---|---|---|---|---|---|")
    med = {}
    for name, keep in (("1", lambda i: i <= a.split), ("2", lambda i: i > a.split)):
        xs = finite([x for i, x in zip(it, g) if keep(i)])
        if not xs:
            continue
        xs_sorted = sorted(xs)
        med[name] = statistics.median(xs)
        print(f"| {name} | {sum(1 for i in it if keep(i))} | {med[name]:.3f} | {xs_sorted[int(0.99 * (len(xs) - 1))]:.2f} "
              f"| {max(xs):.1f} | {sum(x > a.above for x in xs)} |")
    bursts: list[list[int]] = []
    for k, x in enumerate(g):
        if math.isfinite(x) and x > a.above:
            if bursts and k - bursts[-1][-1] <= 10:
                bursts[-1].append(k)
            else:
                bursts.append([k])
    print(f"\n| burst at iteration | peak | x median | reward before (20 it) | lowest reward after (15 it) |")
    print("|---|---|---|---|---|")
    for b in bursts:
        k0, peak = b[0], max(g[k] for k in b)
        m = med["1" if it[k0] <= a.split else "2"]
        before = finite(rw[max(0, k0 - 20):k0 - 2])
        after = finite(rw[k0:k0 + 15])
        print(f"| {it[k0]} | {peak:.0f} | {peak / m:.0f} | {statistics.mean(before) if before else math.nan:+.3f} "
              f"| {min(after) if after else math.nan:+.3f} |")


if __name__ == "__main__":
    main()
