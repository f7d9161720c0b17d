"""Matched plain-MuJoCo evaluation: complete-sequence tracking and the 100-push recovery protocol.

    python -m experiments.evaluate --policy policy.onnx|POLICY_DIR|RUN_DIR --protocol tracking|recovery|all \
        [--motions dance | stand | FILE_OR_DIR ...] [--out DIR] [--workers N] [--trials N] [--max-seconds S] \
        [--command live|held]

``--policy``: an exported ``.onnx`` (used as it is, its clips included), a policy folder (a folder
with exactly one ``*.onnx``, e.g. ``policies/moe_lafan/`` with ``policy.onnx`` + ``policy.json``;
``--out`` then defaults to ``POLICY_DIR/eval/``), a training run folder (with ``checkpoints/``:
its latest checkpoint) or a checkpoint, and ``zero`` (PD holding the default pose) or
``random-moe`` / ``random-mlp`` (random-init actors) for dry runs. The policy is checked before
anything is written: a bad policy file (not ONNX, wrong input size, wrong output names, a graph
that disagrees with its ``policy.json``) is one ``error:`` line on stderr and exit 2.
``--motions`` takes what ``motion.load_motions`` takes; ``dance`` is the LAFAN1 dance subset
(``motion.SUBSETS``) in ``../shared/data/lafan1_g1``, ``stand`` the embedded static-standing
command ``motions/stand.csv``; default: the embedded ``motions/dance_default.csv``, except for a
policy trained with the ``stand`` preset (a run folder, a checkpoint, or a policy folder with the
run's ``config.json``), which is evaluated against ``stand`` (its own command: after the push it
must stand still in the default pose again). Definitions (initialization interval, push onset, fall and success
rules, the 3 s window, divergence) are in ``stablemimic_jax.evaluation.runner``'s docstring and repeated
in ``DIR/summary.json`` and in the table captions.

A diverged rollout (non-finite policy output, MuJoCo instability warning, huge ``qacc``, a body
> 100 m away, a joint > 1 rad outside its range) stops early, is marked ``diverged`` in every
table and in ``summary.json``, counts as a failure and is kept out of the means; one warning
gives the count. MuJoCo's log goes to ``DIR/MUJOCO_LOG.TXT``.

Writes to DIR: ``tracking_table.{md,csv,tex}``, ``recovery_table.{md,csv,tex}``,
``recovery_by_direction.{md,csv,tex}`` (each with the paper's MoE and BeyondMimic rows, "paper
(reported)", as far as ``evaluation.PAPER_ROWS`` knows them), ``summary.json`` (every number),
``figures.json`` (the data of every plot), ``per_trial/*.{csv,json}``, ``trajectories/*.npz``
(body positions per frame), ``plots/*.png``. They are written into a fresh folder beside DIR and
swapped in whole when the evaluation is complete, so DIR never mixes two evaluations (an earlier
evaluation's DIR is replaced; a DIR holding other files is refused), and only the tables this call
computed are printed. An unwritable DIR is one ``error:`` line and exit 2 before any rollout.
"""

from __future__ import annotations

import os

from stablemimic_jax.xla_flags import add_xla_flags

# One thread per worker process (set before jax / onnxruntime load; inherited by spawned workers).
# (Not "intra_op_parallelism_threads=1", which this line carried before: it is no XLA flag, and XLA
# stops reading XLA_FLAGS at it, so every flag after it was silently dropped.)
add_xla_flags("--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import secrets  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

# ----------------------------------------------------------------------------- tables

TRACK_COLS = [("clip", "Clip", "s"), ("mpbpe", "MPBPE (mm)", ".1f"), ("mpbpe_13", "MPBPE$_{13}$ (mm)", ".1f"),
              ("mjae", "MJAE ($10^{-3}$ rad)", ".1f"), ("mjave", "MJAVE ($10^{-3}$ rad/s)", ".1f"),
              ("accel", "Acc. err. (mm/frame$^2$)", ".2f"), ("accel_13", "Acc. err.$_{13}$ (mm/frame$^2$)", ".2f"),
              ("fell", "Fell", "s"), ("diverged", "Diverged", "s"), ("evaluated_frames", "Frames", "d")]
REC_COLS = [("name", "Policy", "s"), ("n", "Trials", "d"), ("success_rate", "Succ. (%)", ".1f"),
            ("fell_rate", "Fell (%)", ".1f"), ("fell_before_push", "Pre-push falls", "d"),
            ("diverged", "Diverged", "d"), ("recovery_time_s", "T$_{rec}$ (s)", ".2f"),
            ("n_window", "3 s windows", "d"),
            ("limb_speed_p95", "Limb v P95 (m/s)", ".2f"), ("limb_path_length", "Limb path, 4 limbs (m)", ".2f"),
            ("joint_speed_p95", "Joint v P95 (rad/s)", ".2f"),
            ("pd_target_rate_p95", "Target rate P95 (rad/s)", ".2f"),
            ("torque_p95", "Torque P95 (Nm)", ".1f"), ("positive_energy_j", "Pos. energy (J)", ".1f"),
            ("pelvis_displacement_m", "Pelvis disp. (m)", ".2f")]
DIR_COLS = [("direction", "Direction", "s"), ("n", "Trials", "d"), ("success_rate", "Succ. (%)", ".1f"),
            ("fell_rate", "Fell (%)", ".1f"), ("diverged", "Diverged", "d"),
            ("recovery_time_s", "T$_{rec}$ (s)", ".2f"),
            ("limb_speed_p95", "Limb v P95 (m/s)", ".2f"), ("limb_path_length", "Limb path, 4 limbs (m)", ".2f")]


def _fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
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
    tex = [r"\begin{table}[t]", r"\centering", f"\\caption{{{_tex_text(caption)}}}",
           r"\begin{tabular}{l" + "r" * (len(cols) - 1) + "}", r"\toprule",
           " & ".join(esc(h) for h in heads) + r" \\", r"\midrule"]
    tex += [" & ".join(esc(c) for c in row) + r" \\" for row in cells]
    tex += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    stem.with_suffix(".tex").write_text("\n".join(tex) + "\n")


def _tex_text(s: str) -> str:
    """Plain caption text for LaTeX (no math in it)."""
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("%", r"\%"), ("&", r"\&"), ("#", r"\#"),
                 (">=", "$\\geq$"), ("<", "$<$"), (">", "$>$")):
        s = s.replace(a, b)
    return s


def clean(o):
    """JSON-ready copy: numpy scalars/arrays to Python, any non-finite float to None (no NaN or
    inf is ever written as a result)."""
    if isinstance(o, dict):
        return {k: clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return clean(o.tolist())
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o


def dump_json(o) -> str:
    return json.dumps(clean(o), allow_nan=False, default=_json_default)


def write_rows(stem: Path, rows: list[dict]) -> None:
    rows = clean(rows)
    stem.with_suffix(".json").write_text(json.dumps(rows, indent=1, allow_nan=False) + "\n")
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
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and not math.isfinite(x))]
    return float(np.mean(xs)) if xs else None


def paper_rows(table: str, label_key: str) -> list[dict]:
    """The paper's rows of one table ("paper (reported)"; only the values ``PAPER_ROWS`` has)."""
    from stablemimic_jax.evaluation import runner as ev

    rows = []
    for m in ev.PAPER_METHODS:
        vals = ev.PAPER_ROWS[table].get(m, {})
        if table == "recovery_by_direction" and vals:  # one row per direction the paper has
            rows += [{label_key: f"{d} ({ev.paper_label(m)})", **vals[d]} for d in ev.DIRECTIONS if d in vals]
        else:
            rows.append({label_key: ev.paper_label(m), **vals})
    return rows


def paper_note(table: str) -> str:
    from stablemimic_jax.evaluation import runner as ev

    have = {m: v for m, v in ev.PAPER_ROWS[table].items() if v}
    found = "; ".join(f"{m}: {', '.join(sorted(v))}" for m, v in have.items()) or "none"
    return (f"Rows 'paper (reported)': the paper's numbers as far as this repository has them "
            f"({ev.PAPER_SOURCE}); filled: {found}; '-' = not available here, never estimated.")


def recovery_rule(horizon_s: float) -> str:
    """The fall and success rules with their thresholds (the recovery tables' captions)."""
    from stablemimic_jax.evaluation import runner as ev

    return (f"Fall: first frame with pelvis height < {ev.FALL_HEIGHT:.2f} m or pelvis tilt > {ev.FALL_TILT_DEG:g} deg. "
            f"Recovered: after the fall and after the push, {ev.RECOVER_WINDOW_S:g} s of consecutive frames with "
            f"pelvis height >= {ev.RECOVER_HEIGHT_FRACTION:g} x the command's pelvis height and MPBPE (B = 14) "
            f"< {ev.RECOVER_MPBPE_MM:g} mm, ending within the {horizon_s:g} s horizon after the push onset "
            "(no policy or command reset).")


# ----------------------------------------------------------------------------- protocols

def tracking(args, policy_spec, refs, out: Path) -> dict:
    from stablemimic_jax.evaluation import runner as ev
    from stablemimic_jax.evaluation.pool import run_tasks

    tasks = [("tracking", i, {"max_seconds": args.max_seconds}) for i in range(len(refs))]
    print(f"[tracking] {len(tasks)} clip(s), {sum(r.length for r in refs)} frames", file=sys.stderr)
    res = run_tasks(policy_spec, refs, tasks, args.workers, tmp_dir=out, log_dir=out)
    rows = [r["summary"] for r in res]
    keys = ("mpbpe", "mpbpe_13", "mjae", "mjave", "accel", "accel_13")
    good = [r for r in res if not r["summary"]["diverged"]]  # diverged clips: out of every mean
    per = {k: (np.concatenate([r["trajectory"][f"per_frame_{k}"] for r in good]) if good else np.zeros(0))
           for k in keys}
    n_div = sum(r["diverged"] for r in rows)
    mean_row = {"clip": "mean (clips)", **{k: _nanmean([r[k] for r in rows if not r["diverged"]]) for k in keys},
                "fell": f"{sum(r['fell'] for r in rows)}/{len(rows)}", "diverged": f"{n_div}/{len(rows)}",
                "evaluated_frames": sum(r["evaluated_frames"] for r in rows)}
    all_row = {"clip": "all frames", **{k: ev.finite_mean(v) for k, v in per.items()},
               "fell": mean_row["fell"], "diverged": mean_row["diverged"],
               "evaluated_frames": mean_row["evaluated_frames"]}
    write_table(out / "tracking_table", rows + [mean_row, all_row] + paper_rows("tracking", "clip"), TRACK_COLS,
                f"Complete-sequence tracking ({args.policy_name}); first {ev.INIT_SECONDS:g} s of each clip "
                f"excluded. MPBPE and acceleration error: mean over B = 14 key bodies, the pelvis included (the "
                f"paper's formula); the _13 columns average the 13 non-pelvis bodies. A diverged clip counts as "
                f"fell and is left out of the means ({n_div} of {len(rows)} diverged). " + paper_note("tracking"))
    write_rows(out / "per_trial" / "tracking_clips", rows)
    for r in res:
        np.savez_compressed(out / "trajectories" / f"tracking_{r['summary']['clip']}.npz", **r["trajectory"])
    step = max(1, int(np.isfinite(per["mpbpe"]).sum() // 20000))
    ok = np.isfinite(per["mpbpe"]) & np.isfinite(per["mjae"])
    scatter = {"mpbpe_mm": per["mpbpe"][ok][::step].round(2).tolist(),
               "mjae_1e-3rad": per["mjae"][ok][::step].round(2).tolist(), "subsample": step}
    return {"clips": rows, "mean_over_clips": mean_row, "all_frames": all_row, "diverged": n_div,
            "figures": {"tracking_error_scatter": scatter}}


def recovery(args, policy_spec, refs, out: Path) -> dict:
    from stablemimic_jax.evaluation import runner as ev
    from stablemimic_jax.evaluation.pool import run_tasks

    dist = ev.load_disturbances(args.disturbances)
    trials = dist["trials"][: args.trials] if args.trials else dist["trials"]
    horizon = ev.HORIZON_S if args.max_seconds is None else min(ev.HORIZON_S, args.max_seconds - ev.PUSH_ONSET_S)
    tasks = [("recovery", t, {"command": args.command, "horizon_s": horizon}) for t in trials]
    print(f"[recovery] {len(tasks)} trial(s), command {args.command}, horizon {horizon:g} s after the push",
          file=sys.stderr)
    res = run_tasks(policy_spec, refs, tasks, args.workers, tmp_dir=out, log_dir=out)
    rows = [r["summary"] for r in res]
    windows = [r["window"] for r in res]
    for r in res:
        np.savez_compressed(out / "trajectories" / f"recovery_{r['summary']['id']:03d}.npz", **r["trajectory"])
    write_rows(out / "per_trial" / "recovery_trials", rows)

    overall = ev.aggregate_recovery(rows, windows, name=f"{args.policy_name} ({args.command})")
    by_dir = [ev.aggregate_recovery([r for r in rows if r["direction"] == d],
                                    [w for r, w in zip(rows, windows) if r["direction"] == d], direction=d)
              for d in ev.DIRECTIONS]
    n = len(rows)
    rule = recovery_rule(horizon)
    metrics_note = (f"Success and fall rates over all {n} trials; a diverged trial counts as fell and not "
                    f"recovered and is left out of every mean ({overall['diverged']} diverged). Motion, control "
                    f"and load metrics over the fixed {ev.POST_FALL_S:g} s after the first fallen frame: P95 over "
                    f"the pooled samples of all trials with a complete window ({overall['n_window']}; "
                    f"{overall['window_incomplete']} falls too late for one), limb path = window integral of "
                    f"the hand and foot speeds SUMMED over the 4 limbs, energy and pelvis displacement = means over "
                    f"those trials.")
    write_table(out / "recovery_table", [overall] + paper_rows("recovery", "name"), REC_COLS,
                f"Recovery from {n} torso pushes ({ev.FORCE_RANGE[0]:g}-{ev.FORCE_RANGE[1]:g} N, "
                f"{ev.PUSH_DURATION_S:g} s, {ev.PUSH_ONSET_S:g} s after the start), command {args.command}. {rule} "
                f"{metrics_note} " + paper_note("recovery"))
    write_table(out / "recovery_by_direction", by_dir + paper_rows("recovery_by_direction", "direction"), DIR_COLS,
                f"Recovery by push direction (torso heading frame; +x forward, +y left), {n} trials. {rule} "
                f"{metrics_note} " + paper_note("recovery_by_direction"))

    # fall-aligned limb speed and success curve
    pre, post = int(1.0 / ev.DT), int(5.0 / ev.DT)
    curves = []
    for r in res:
        s = r["summary"]
        if not s["fell"] or s["diverged"]:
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
        with warnings.catch_warnings():  # columns no trial reaches are NaN (written as null)
            warnings.simplefilter("ignore", RuntimeWarning)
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
    return {"overall": overall, "by_direction": by_dir, "trials": rows, "diverged": overall["diverged"],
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
        d = {k: v for k, v in figs["success_by_direction"].items() if v is not None}  # directions with trials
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

def _error(msg: object) -> int:
    print("error: " + " ".join(str(msg).split()), file=sys.stderr)  # always exactly one line
    return 2


# What an evaluation writes into --out: a folder holding only these (or nothing) is replaced whole.
EVAL_TABLES = ("tracking_table", "recovery_table", "recovery_by_direction")
EVAL_ENTRIES = {"summary.json", "figures.json", "per_trial", "trajectories", "plots", "MUJOCO_LOG.TXT",
                *(f"{t}.{ext}" for t in EVAL_TABLES for ext in ("md", "csv", "tex"))}


def _check_out(out: Path) -> None:
    """Before any rollout: ``--out`` must be a new, empty or earlier evaluation folder (replaced
    whole at the end), and its parent writable (the fresh folder is built beside it)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in EVAL_ENTRIES)
        if foreign:
            raise ValueError(f"--out {out}: holds files that are not an evaluation's ({', '.join(foreign[:5])}"
                             f"{', ...' if len(foreign) > 5 else ''}); give a new or empty folder, or an earlier "
                             "evaluation's folder (it is replaced whole)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = Path(tempfile.mkdtemp(prefix=f".{out.name}.write-test-", dir=out.parent))
        probe.rmdir()
    except OSError as e:
        raise ValueError(f"--out {out}: cannot write there ({e.strerror or e})") from None


def _swap_in(tmp: Path, out: Path) -> None:
    """Replace ``out`` by the complete ``tmp`` (as publish_policy does): rename the old one away,
    rename ``tmp`` to ``out``, delete the old one."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.eval-old-{os.getpid()}-{secrets.token_hex(3)}"
        os.rename(out, old)
    os.rename(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Parse, check every input and --out (before any output exists), run the protocols into a
    fresh folder beside --out, write the outputs and swap the folder in whole."""
    args = _parse(argv)
    from stablemimic_jax.evaluation import runner as ev

    args.disturbances = args.disturbances or ev.DISTURBANCES_FILE
    t0 = time.perf_counter()
    try:
        form, resolved, info, refs = _check_inputs(args, ev)
        final: Path = args.out.resolve()
        _check_out(final)
    except (OSError, RuntimeError, ValueError) as e:
        return _error(e)
    if form == "onnx" and (info["obs_clip"] is None or info["action_clip"] is None):
        print(f"warning: {resolved} has no observation and/or action Clip node (exported before clipping); "
              "evaluated as it is", file=sys.stderr)
    # Everything is written into a fresh folder beside --out and swapped in whole at the end: no
    # table of an earlier evaluation is ever left beside (or printed as) this one's.
    try:
        out = Path(tempfile.mkdtemp(prefix=f".{final.name}.eval-tmp-", dir=final.parent))
        for sub in ("per_trial", "trajectories", "plots"):
            (out / sub).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return _error(f"--out {final}: cannot write there ({e.strerror or e})")
    try:
        return _evaluate(args, ev, form, info, resolved, refs, out, final, t0)
    finally:
        shutil.rmtree(out, ignore_errors=True)  # gone already after the swap; else a failed run's


def _evaluate(args, ev, form, info, resolved, refs, out: Path, final: Path, t0: float) -> int:
    """The protocols into ``out`` (the fresh folder), then the outputs and the swap to ``final``."""
    policy_spec = str(Path(resolved).resolve()) if form != "builtin" else resolved
    summary = _summary_head(args, ev, form, policy_spec, info, refs)
    figs: dict = {}
    try:
        if args.protocol in ("tracking", "all"):
            summary["tracking"] = tracking(args, policy_spec, refs, out)
            figs.update(summary["tracking"].pop("figures"))
        if args.protocol in ("recovery", "all"):
            summary["recovery"] = recovery(args, policy_spec, refs, out)
            figs.update(summary["recovery"].pop("figures"))
    except (OSError, RuntimeError, ValueError) as e:
        return _error(e)
    return _write_outputs(summary, figs, out, final, t0)


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True,
                   help=".onnx, policy folder (one *.onnx), run dir / checkpoint, zero, random-moe, random-mlp")
    p.add_argument("--protocol", choices=("tracking", "recovery", "all"), default="all")
    p.add_argument("--motions", nargs="+", default=None,
                   help="motion files/dirs, 'dance' (LAFAN1 dance subset) or 'stand' (motions/stand.csv, the "
                        "static-standing command); default motions/dance_default.csv, 'stand' for a stand-preset run")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (required, except for a policy folder: default POLICY_DIR/eval)")
    p.add_argument("--workers", type=int, default=None, help="processes (default os.cpu_count())")
    p.add_argument("--trials", type=int, default=None, help="first N recovery trials (default all 100)")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="cap each rollout: tracking clips truncated to S s, recovery rollouts to S s in total")
    p.add_argument("--command", choices=("live", "held"), default="live",
                   help="recovery: live command (default) or held at the push onset")
    p.add_argument("--disturbances", type=Path, default=None, help="default the package's evaluation/disturbances.json")
    p.add_argument("--name", default=None, help="policy name in the tables")
    return p.parse_args(argv)


def _check_inputs(args: argparse.Namespace, ev):
    """``(policy form, resolved spec, policy info, references)``; sets ``args.policy_name`` and the
    default ``args.out``. Everything that can be wrong with the inputs is checked here, before any
    output folder exists (OSError / RuntimeError / ValueError)."""
    form, resolved = ev.resolve_policy(args.policy)
    policy = ev.load_policy(args.policy)  # checks the file; workers load their own copy
    info = ev.describe_policy(policy)
    args.policy_name = args.name or getattr(policy, "name", str(args.policy))
    del policy
    if args.out is None:
        if not (form == "onnx" and Path(args.policy).is_dir()):
            raise ValueError("--out is required (only a policy folder has a default output, POLICY_DIR/eval/)")
        args.out = Path(args.policy) / "eval"
    if args.protocol in ("recovery", "all") and args.max_seconds is not None \
            and args.max_seconds - ev.PUSH_ONSET_S <= ev.PUSH_DURATION_S:
        raise ValueError(f"--max-seconds must exceed the push onset {ev.PUSH_ONSET_S:g} s + the push duration "
                         f"{ev.PUSH_DURATION_S:g} s")
    if args.motions is None and trained_preset(form, resolved) == "stand":
        args.motions = ["stand"]
        print("motions: a stand-preset policy, evaluated against its static-standing command (--motions stand, "
              "motions/stand.csv); give --motions to choose others", file=sys.stderr)
    return form, resolved, info, ev.load_references(args.motions)


def trained_preset(form: str, resolved: str) -> str | None:
    """The ``preset`` of the run a policy comes from: a run folder's / checkpoint's saved config, or
    the ``config.json`` beside an ``.onnx`` (a policy folder); None when there is none to read."""
    try:
        if form == "checkpoint":
            from stablemimic_jax.runs.checkpoint import resume_config

            return resume_config(resolved).preset
        if form == "onnx":
            cfg = Path(resolved).parent / "config.json"
            if cfg.is_file():
                return json.loads(cfg.read_text()).get("preset")
    except (OSError, ValueError, KeyError, AttributeError):
        return None
    return None


def _summary_head(args: argparse.Namespace, ev, form: str, policy_spec: str, info: dict, refs) -> dict:
    """``summary.json`` before the results: the policy, the motions and every definition used."""
    return {"policy": str(args.policy), "policy_file": policy_spec if form != "builtin" else None,
            "policy_name": args.policy_name, "policy_info": info, "protocol": args.protocol,
            "motions": ev.resolve_motion_paths(args.motions), "clips": [r.name for r in refs],
            "definitions": {
                "control_dt": ev.DT, "physics_dt": ev.SIM_DT, "substeps": ev.N_SUBSTEPS, "actions": "deterministic mean",
                "deployed_actor": "the ONNX graph as it is (normalized obs clipped to +-obs_clip, action mean "
                                  "to +-action_clip); a checkpoint gets the clips of its config",
                "init_interval_s": ev.INIT_SECONDS, "push_onset_s_after_start": ev.PUSH_ONSET_S,
                "push_duration_s": ev.PUSH_DURATION_S, "horizon_s_after_onset": ev.HORIZON_S,
                "fall": f"pelvis height < {ev.FALL_HEIGHT} m or pelvis tilt > {ev.FALL_TILT_DEG} deg",
                "success": (f"after the fall and after the push, {ev.RECOVER_WINDOW_S} s (consecutive frames) "
                            f"with pelvis height >= {ev.RECOVER_HEIGHT_FRACTION} x command pelvis height and "
                            f"MPBPE (B = 14) < {ev.RECOVER_MPBPE_MM} mm, within the horizon; no policy/command "
                            "reset; all trials in the denominator"),
                "post_fall_window_s": ev.POST_FALL_S,
                "post_fall_window": (f"the {ev.WINDOW_STEPS} control steps after the first fallen frame; P95 "
                                     "over the pooled samples of all trials with a complete window; limb path "
                                     "summed over the 4 limbs; energy, displacement: means over those trials"),
                "mpbpe": "mm, mean over B = 14 key bodies (pelvis included, zero error by construction), "
                         "pelvis-relative in each pelvis's yaw frame; mpbpe_13: over the 13 non-pelvis bodies",
                "accel": "mm/frame^2, B = 14 as mpbpe; accel_13: the 13 non-pelvis bodies",
                "divergence": (f"non-finite policy output, MuJoCo warning {'/'.join(ev.MUJOCO_BAD_WARNINGS)}, "
                               f"|qacc| > {ev.DIVERGE_QACC:g}, a body > {ev.DIVERGE_DISTANCE_M:g} m from its "
                               f"start, a joint > {ev.DIVERGE_JOINT_RAD:g} rad outside its range: the rollout "
                               "stops, counts as a failure, no metrics, out of the means"),
                "command": args.command, "max_seconds": args.max_seconds},
            "paper_reported": {"source": ev.PAPER_SOURCE, "rows": ev.PAPER_ROWS},
            "workers": args.workers or os.cpu_count()}


def _write_outputs(summary: dict, figs: dict, out: Path, final: Path, t0: float) -> int:
    """``summary.json``, ``figures.json``, the plots into ``out``, swapped in as ``final``; the
    tables this call computed and any divergence on the console."""
    n_div = sum(summary[k]["diverged"] for k in ("tracking", "recovery") if k in summary)
    n_all = len(summary.get("tracking", {}).get("clips", [])) + len(summary.get("recovery", {}).get("trials", []))
    summary["diverged"] = n_div
    log = final / "MUJOCO_LOG.TXT"  # where it will be after the swap
    summary["mujoco_log"] = str(log) if (out / log.name).exists() else None  # MuJoCo writes it only when it warns
    summary["wall_s"] = time.perf_counter() - t0
    try:
        (out / "summary.json").write_text(dump_json(summary) + "\n")
        (out / "figures.json").write_text(dump_json(figs) + "\n")
        plots(figs, out / "plots")
        _swap_in(out, final)
    except OSError as e:
        return _error(f"--out {final}: cannot write there ({e.strerror or e})")
    computed = [t for t, p in (("tracking_table", "tracking"), ("recovery_table", "recovery"),
                               ("recovery_by_direction", "recovery")) if p in summary]
    for name in computed:  # only the tables this call computed (the folder holds no others)
        print((final / f"{name}.md").read_text())
    if n_div:
        print(f"warning: {n_div} of {n_all} rollouts diverged (marked 'diverged' in the tables and summary.json, "
              f"counted as failures, left out of the means; reasons in per_trial/"
              + (f", MuJoCo's log {log}" if summary["mujoco_log"] else "") + ")", file=sys.stderr)
    print(f"wrote {final} in {summary['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
