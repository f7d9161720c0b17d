"""Matched plain-MuJoCo evaluation: complete-sequence tracking and the 100-push recovery protocol.

    python -m experiments.evaluate --policy policy.onnx|RUN_DIR --protocol tracking|recovery|all \
        [--motions dance | FILE_OR_DIR ...] --out DIR [--workers N] [--trials N] [--max-seconds S] \
        [--command live|held]

``--policy`` also accepts ``zero`` (PD holding the default pose) and ``random-moe`` /
``random-mlp`` (random-init actors) for dry runs. ``--motions`` takes what
``motion.load_motions`` takes; ``dance`` is the LAFAN1 dance subset (``motion.SUBSETS``) in
``../shared/data/lafan1_g1``; default: the embedded ``motions/dance_default.csv``.
Definitions (initialization interval, push onset, fall and success rules) are in
``stablemimic_jax.evaluation``'s docstring and repeated in ``DIR/summary.json``.

Writes to DIR: ``tracking_table.{md,csv,tex}``, ``recovery_table.{md,csv,tex}``,
``recovery_by_direction.{md,csv,tex}``, ``summary.json`` (every number), ``figures.json`` (the data
of every plot), ``per_trial/*.{csv,json}``, ``trajectories/*.npz`` (body positions per frame),
``plots/*.png``.
"""

from __future__ import annotations

import os

# One thread per worker process (set before jax / onnxruntime load; inherited by spawned workers).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

# ----------------------------------------------------------------------------- tables

TRACK_COLS = [("clip", "Clip", "s"), ("mpbpe", "MPBPE (mm)", ".1f"), ("mjae", "MJAE ($10^{-3}$ rad)", ".1f"),
              ("mjave", "MJAVE ($10^{-3}$ rad/s)", ".1f"), ("accel", "Acc. err. (mm/frame$^2$)", ".2f"),
              ("fell", "Fell", "s"), ("evaluated_frames", "Frames", "d")]
REC_COLS = [("name", "Policy", "s"), ("n", "Trials", "d"), ("success_rate", "Succ. (%)", ".1f"),
            ("fell_rate", "Fell (%)", ".1f"), ("fell_before_push", "Pre-push falls", "d"),
            ("recovery_time_s", "T$_{rec}$ (s)", ".2f"),
            ("limb_speed_p95", "Limb v P95 (m/s)", ".2f"), ("limb_path_length", "Limb path (m)", ".2f"),
            ("joint_speed_p95", "Joint v P95 (rad/s)", ".2f"),
            ("pd_target_rate_p95", "Target rate P95 (rad/s)", ".2f"),
            ("torque_p95", "Torque P95 (Nm)", ".1f"), ("positive_energy_j", "Pos. energy (J)", ".1f"),
            ("pelvis_displacement_m", "Pelvis disp. (m)", ".2f")]
DIR_COLS = [("direction", "Direction", "s"), ("n", "Trials", "d"), ("success_rate", "Succ. (%)", ".1f"),
            ("fell_rate", "Fell (%)", ".1f"), ("recovery_time_s", "T$_{rec}$ (s)", ".2f"),
            ("limb_speed_p95", "Limb v P95 (m/s)", ".2f")]


def _fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if spec == "s":
        return "yes" if v is True else "no" if v is False else str(v)
    return format(v, spec)


def write_table(stem: Path, rows: list[dict], cols: list[tuple[str, str, str]], caption: str) -> None:
    heads = [h for _, h, _ in cols]
    cells = [[_fmt(r.get(k), f) for k, _, f in cols] for r in rows]
    md_head = [h.replace("$", "").replace("{", "").replace("}", "") for h in heads]
    md = [f"<!-- {caption} -->", "| " + " | ".join(md_head) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    md += ["| " + " | ".join(c) + " |" for c in cells]
    stem.with_suffix(".md").write_text("\n".join(md) + "\n")
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([k for k, _, _ in cols])
        for r in rows:
            w.writerow(["" if r.get(k) is None else r.get(k) for k, _, _ in cols])
    esc = lambda s: s.replace("_", r"\_").replace("%", r"\%") if "$" not in s else s.replace("%", r"\%")
    tex = [r"\begin{table}[t]", r"\centering", f"\\caption{{{caption}}}",
           r"\begin{tabular}{l" + "r" * (len(cols) - 1) + "}", r"\toprule",
           " & ".join(esc(h) for h in heads) + r" \\", r"\midrule"]
    tex += [" & ".join(esc(c) for c in row) + r" \\" for row in cells]
    tex += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    stem.with_suffix(".tex").write_text("\n".join(tex) + "\n")


def write_rows(stem: Path, rows: list[dict]) -> None:
    stem.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=_json_default) + "\n")
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows([{k: ("" if r.get(k) is None else r.get(k)) for k in keys} for r in rows])


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _nanmean(xs) -> float | None:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(xs)) if xs else None


# ----------------------------------------------------------------------------- protocols

def tracking(args, policy_spec, refs, out: Path) -> dict:
    from stablemimic_jax import evaluation as ev

    tasks = [("tracking", i, {"max_seconds": args.max_seconds}) for i in range(len(refs))]
    print(f"[tracking] {len(tasks)} clip(s), {sum(r.length for r in refs)} frames", file=sys.stderr)
    res = ev.run_tasks(policy_spec, refs, tasks, args.workers, tmp_dir=out)
    rows = [r["summary"] for r in res]
    per = {k: np.concatenate([r["trajectory"][f"per_frame_{k}"] for r in res]) for k in ("mpbpe", "mjae", "mjave", "accel")}
    mean_row = {"clip": "mean (clips)", **{k: _nanmean([r[k] for r in rows]) for k in per},
                "fell": f"{sum(r['fell'] for r in rows)}/{len(rows)}",
                "evaluated_frames": sum(r["evaluated_frames"] for r in rows)}
    all_row = {"clip": "all frames", **{k: float(np.nanmean(v)) if np.any(np.isfinite(v)) else None for k, v in per.items()},
               "fell": mean_row["fell"], "evaluated_frames": mean_row["evaluated_frames"]}
    write_table(out / "tracking_table", rows + [mean_row, all_row], TRACK_COLS,
                f"Complete-sequence tracking ({args.policy_name}); first {ev.INIT_SECONDS:g} s of each clip excluded.")
    write_rows(out / "per_trial" / "tracking_clips", rows)
    for r in res:
        np.savez_compressed(out / "trajectories" / f"tracking_{r['summary']['clip']}.npz", **r["trajectory"])
    step = max(1, int(np.isfinite(per["mpbpe"]).sum() // 20000))
    ok = np.isfinite(per["mpbpe"]) & np.isfinite(per["mjae"])
    scatter = {"mpbpe_mm": per["mpbpe"][ok][::step].round(2).tolist(),
               "mjae_1e-3rad": per["mjae"][ok][::step].round(2).tolist(), "subsample": step}
    return {"clips": rows, "mean_over_clips": mean_row, "all_frames": all_row,
            "figures": {"tracking_error_scatter": scatter}}


def recovery(args, policy_spec, refs, out: Path) -> dict:
    from stablemimic_jax import evaluation as ev

    dist = ev.load_disturbances(args.disturbances)
    trials = dist["trials"][: args.trials] if args.trials else dist["trials"]
    horizon = ev.HORIZON_S if args.max_seconds is None else min(ev.HORIZON_S, args.max_seconds - ev.PUSH_ONSET_S)
    if horizon <= ev.PUSH_DURATION_S:
        raise ValueError(f"--max-seconds must exceed the push onset {ev.PUSH_ONSET_S} s + push duration")
    tasks = [("recovery", t, {"command": args.command, "horizon_s": horizon}) for t in trials]
    print(f"[recovery] {len(tasks)} trial(s), command {args.command}, horizon {horizon:g} s after the push",
          file=sys.stderr)
    res = ev.run_tasks(policy_spec, refs, tasks, args.workers, tmp_dir=out)
    rows = [r["summary"] for r in res]
    for r in res:
        np.savez_compressed(out / "trajectories" / f"recovery_{r['summary']['id']:03d}.npz", **r["trajectory"])
    write_rows(out / "per_trial" / "recovery_trials", rows)
    metric_keys = [k for k, _, _ in REC_COLS[6:]]

    def agg(sel: list[dict], **extra) -> dict:
        n = len(sel)
        rec_t = [r["recovery_time_s"] for r in sel if r["recovery_time_s"] is not None]
        d = {**extra, "n": n, "success_rate": 100.0 * sum(r["success"] for r in sel) / max(n, 1),
             "fell_rate": 100.0 * sum(r["fell"] for r in sel) / max(n, 1),
             "fell_before_push": sum(r["fell_before_push"] for r in sel),
             **{k: _nanmean([r[k] for r in sel]) for k in metric_keys}}
        d["recovery_time_s"] = float(np.mean(rec_t)) if rec_t else None
        d["recovery_time_median_s"] = float(np.median(rec_t)) if rec_t else None
        return d

    overall = agg(rows, name=f"{args.policy_name} ({args.command})")
    by_dir = [agg([r for r in rows if r["direction"] == d], direction=d) for d in ev.DIRECTIONS]
    write_table(out / "recovery_table", [overall], REC_COLS,
                f"Recovery from {len(rows)} torso pushes ({ev.FORCE_RANGE[0]:g}-{ev.FORCE_RANGE[1]:g} N, "
                f"{ev.PUSH_DURATION_S:g} s), command {args.command}; physical metrics over the "
                f"{ev.POST_FALL_S:g} s after the fall, means over fallen trials.")
    write_table(out / "recovery_by_direction", by_dir, DIR_COLS, "Recovery by push direction (torso heading frame).")

    # fall-aligned limb speed and success curve
    pre, post = int(1.0 / ev.DT), int(5.0 / ev.DT)
    curves = []
    for r in res:
        s = r["summary"]
        if not s["fell"]:
            continue
        v = np.linalg.norm(r["trajectory"]["key_lin_vel"][:, list(ev.LIMBS)], axis=-1).mean(-1)
        c = np.full(pre + post + 1, np.nan)
        f = s["fall_frame"]
        lo, hi = max(0, f - pre), min(len(v), f + post + 1)
        c[lo - f + pre:hi - f + pre] = v[lo:hi]
        curves.append(c)
    t_rel = (np.arange(-pre, post + 1) * ev.DT).round(3)
    if curves:
        cv = np.array(curves)
        limb = {"t_from_fall_s": t_rel.tolist(), "mean": np.nanmean(cv, 0).round(4).tolist(),
                "p25": np.nanpercentile(cv, 25, 0).round(4).tolist(),
                "p75": np.nanpercentile(cv, 75, 0).round(4).tolist(), "n": len(curves)}
    else:
        limb = {"t_from_fall_s": t_rel.tolist(), "mean": [], "p25": [], "p75": [], "n": 0}
    onset = int(round(ev.PUSH_ONSET_S / ev.DT))
    t_succ = sorted((r["recovery_frame"] + int(round(ev.RECOVER_WINDOW_S / ev.DT)) - onset) * ev.DT
                    for r in rows if r["success"])
    grid = np.arange(0, int(round(horizon / ev.DT)) + 1) * ev.DT
    succ_curve = {"t_after_push_s": grid[::5].round(3).tolist(),
                  "success_rate": (100.0 * np.searchsorted(t_succ, grid[::5], side="right") / len(rows)).round(2).tolist(),
                  "note": "time at which the 1.0 s success window is complete"}
    return {"overall": overall, "by_direction": by_dir, "trials": rows,
            "figures": {"fall_aligned_limb_speed": limb, "recovery_success_curve": succ_curve,
                        "success_by_direction": {d["direction"]: d["success_rate"] for d in by_dir}}}


# ----------------------------------------------------------------------------- plots

def plots(figs: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if "fall_aligned_limb_speed" in figs and figs["fall_aligned_limb_speed"]["n"]:
        f = figs["fall_aligned_limb_speed"]
        fig, ax = plt.subplots(figsize=(5, 3))
        ax.plot(f["t_from_fall_s"], f["mean"], label=f"mean (n={f['n']})")
        ax.fill_between(f["t_from_fall_s"], f["p25"], f["p75"], alpha=0.3, label="25-75 %")
        ax.axvline(0, color="k", lw=0.8)
        ax.set(xlabel="time from fall (s)", ylabel="limb speed (m/s)", title="Fall-aligned hand/foot speed")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "fall_aligned_limb_speed.png", dpi=150)
        plt.close(fig)
    if "recovery_success_curve" in figs:
        f = figs["recovery_success_curve"]
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3), gridspec_kw={"width_ratios": [2, 1]})
        a1.step(f["t_after_push_s"], f["success_rate"], where="post")
        a1.set(xlabel="time after push onset (s)", ylabel="recovered (%)", ylim=(0, 100), title="Recovery success")
        d = figs["success_by_direction"]
        a2.bar(list(d), list(d.values()))
        a2.set(ylabel="success (%)", ylim=(0, 100), title="by direction")
        fig.tight_layout()
        fig.savefig(out / "recovery_success.png", dpi=150)
        plt.close(fig)
    if "tracking_error_scatter" in figs:
        f = figs["tracking_error_scatter"]
        fig, ax = plt.subplots(figsize=(4, 4))
        ax.scatter(f["mjae_1e-3rad"], f["mpbpe_mm"], s=2, alpha=0.3)
        ax.set(xlabel="MJAE (1e-3 rad)", ylabel="MPBPE (mm)", title="Per-frame body vs joint error")
        fig.tight_layout()
        fig.savefig(out / "tracking_error_scatter.png", dpi=150)
        plt.close(fig)


# ----------------------------------------------------------------------------- main

def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help=".onnx, run dir / checkpoint, zero, random-moe, random-mlp")
    p.add_argument("--protocol", choices=("tracking", "recovery", "all"), default="all")
    p.add_argument("--motions", nargs="+", default=None,
                   help="motion files/dirs or 'dance' (LAFAN1 dance subset); default motions/dance_default.csv")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=int, default=None, help="processes (default os.cpu_count())")
    p.add_argument("--trials", type=int, default=None, help="first N recovery trials (default all 100)")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="cap each rollout: tracking clips truncated to S s, recovery rollouts to S s in total")
    p.add_argument("--command", choices=("live", "held"), default="live",
                   help="recovery: live command (default) or held at the push onset")
    p.add_argument("--disturbances", type=Path, default=None, help="default experiments/disturbances.json")
    p.add_argument("--name", default=None, help="policy name in the tables")
    args = p.parse_args(argv)

    from stablemimic_jax import evaluation as ev

    args.disturbances = args.disturbances or ev.DISTURBANCES_FILE
    t0 = time.perf_counter()
    try:
        policy = ev.load_policy(args.policy)  # fail early; workers load their own copy
        args.policy_name = args.name or getattr(policy, "name", str(args.policy))
        del policy
        refs = ev.load_references(args.motions)
    except (OSError, RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out: Path = args.out
    for sub in ("per_trial", "trajectories", "plots"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    policy_spec = str(Path(args.policy).resolve()) if Path(args.policy).exists() else args.policy
    summary = {"policy": str(args.policy), "policy_name": args.policy_name, "protocol": args.protocol,
               "motions": ev.resolve_motion_paths(args.motions), "clips": [r.name for r in refs],
               "definitions": {
                   "control_dt": ev.DT, "physics_dt": 0.005, "substeps": 4, "actions": "deterministic mean",
                   "init_interval_s": ev.INIT_SECONDS, "push_onset_s_after_start": ev.PUSH_ONSET_S,
                   "push_duration_s": ev.PUSH_DURATION_S, "horizon_s_after_onset": ev.HORIZON_S,
                   "fall": f"pelvis height < {ev.FALL_HEIGHT} m or pelvis tilt > {ev.FALL_TILT_DEG} deg",
                   "success": (f"after the fall, {ev.RECOVER_WINDOW_S} s (consecutive frames) with pelvis height >= "
                               f"{ev.RECOVER_HEIGHT_FRACTION} x command pelvis height and MPBPE < "
                               f"{ev.RECOVER_MPBPE_MM} mm, within the horizon; no policy/command reset"),
                   "post_fall_window_s": ev.POST_FALL_S,
                   "mpbpe": "mm, 13 non-pelvis key bodies, pelvis-relative in each pelvis's yaw frame",
                   "command": args.command, "max_seconds": args.max_seconds},
               "workers": args.workers or os.cpu_count()}
    figs: dict = {}
    try:
        if args.protocol in ("tracking", "all"):
            summary["tracking"] = tracking(args, policy_spec, refs, out)
            figs.update(summary["tracking"].pop("figures"))
        if args.protocol in ("recovery", "all"):
            summary["recovery"] = recovery(args, policy_spec, refs, out)
            figs.update(summary["recovery"].pop("figures"))
    except (OSError, RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary["wall_s"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default) + "\n")
    (out / "figures.json").write_text(json.dumps(figs, default=_json_default) + "\n")
    plots(figs, out / "plots")
    for name in ("tracking_table.md", "recovery_table.md", "recovery_by_direction.md"):
        if (out / name).exists():
            print((out / name).read_text())
    print(f"wrote {out} in {summary['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
