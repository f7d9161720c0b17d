"""Publish a trained policy as a self-contained folder (the repo's ``policies/moe_lafan/``).

    python -m experiments.publish_policy RUN_DIR_OR_ARTIFACT --out policies/moe_lafan \
        --device "one NVIDIA H100 80GB" [--gpu-minutes 14.2] [--log train_log.txt]

The folder holds what a user needs to evaluate, render, fine-tune or continue the run without
training first:

  policy.onnx, policy.json   the deployable actor (both experts + gate + blend, clips) and its metadata
  artifact/                  the compact resume artifact (<= 16 MiB a file; `train --resume <folder>`)
  config.json                the run's config
  metrics.csv                the whole learning curve so far (up to the artifact's iteration): the
                             chunks' curves merged into one
  chunks.json                one record per training chunk (date, GPU, minutes, iterations from -> to,
                             env steps, reward per step and tracking episode length at its end)
  train_log.txt              the training log (``--log``, or a collected chunk's log tail)
  README.md                  iterations, env steps, GPU time, the chunk table and the commands that
                             made, evaluate and render it

A run grows in chunks (``experiments/chunk.py``): publishing a collected chunk folder (``collect
DIR``: artifact, metrics, ``chunk.json``) onto an existing policy folder of the same run merges the
curve (the folder's rows up to the chunk's first iteration, then the chunk's) and appends the chunk
row; only the newest artifact is kept. A chunk that starts at iteration 0 begins a new run: the
old curve and chunk table go.

The folder is built next to the target and swapped in whole, so a failed publish leaves the old
one; its ``eval/`` (tables of the previous policy) is dropped, since it no longer matches.
Errors print one ``error:`` line and exit 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path


def _metrics_rows(path: Path, last_iteration: int) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return [], []
    header, body = rows[0], rows[1:]
    it = header.index("iteration")
    keep: dict[int, list[str]] = {}
    for r in body:  # the last row of an iteration wins (resumed chunks)
        if r and int(float(r[it])) <= last_iteration:
            keep[int(float(r[it]))] = r
    return header, [keep[k] for k in sorted(keep)]


_NOT_SET = ("run_id", "motions", "getup_motions", "iterations", "preset", "size", "learner", "devices")


def _set_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (list, tuple)):
        return ",".join(_set_value(x) for x in v)
    return repr(v) if isinstance(v, float) else str(v)


def made_by(cfg: dict) -> str:
    """The ``experiments.train`` command line of a run's config: its preset, ``--learner wm``, and
    ``--set`` with every field that differs from the preset's (motions as placeholders)."""
    from stablemimic_jax.config import config_to_dict, make_config

    preset = cfg.get("preset", "moe")
    base = config_to_dict(make_config(preset, cfg.get("size", "full")))
    sets = [f"{k}={_set_value(new)}" for k, (_, new) in config_changes(base, cfg).items()]
    learner = " --learner wm" if cfg.get("learner", "ppo") == "wm" else ""
    return (f"python -m experiments.train {preset}{learner} --motions <{len(cfg.get('motions', []))} command CSVs> "
            f"--getup-motions <{len(cfg.get('getup_motions', []))} get-up CSVs> --max-minutes M"
            + (" \\\n    --set " + " ".join(sets) if sets else ""))


def _flat(cfg: dict, prefix: str = "") -> dict:
    """``{"a.b": leaf}`` of a config dict (the ``--set`` keys), without the fields ``--set`` never takes."""
    out = {}
    for k, v in cfg.items():
        if prefix == "" and k in _NOT_SET:
            continue
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(old: dict, new: dict) -> dict:
    """``{"key": [old, new]}`` for every ``--set`` field that differs from ``old`` to ``new``: a
    resumed chunk's changes (a chunk that turned the recovery half on, say), recorded in its
    ``chunks.json`` row so a run trained in stages says which settings each stage ran with; and
    (`made_by`) a run's ``--set`` against its preset."""
    a, b = _flat(old), _flat(new)
    return {k: [a.get(k), v] for k, v in b.items() if k in a and _set_value(a[k]) != _set_value(v)}


def _as_resumed(cfg: dict) -> dict:
    """An earlier chunk's saved config as the resume read it: a field it lacks (added to the code
    after it was written) gets the code's default, so a later chunk that set it counts it as
    changed (the seventh stretch's stage 2 set ``wm.bptt_clip_ratio``, which stage 1's config did
    not have, and its README gave it to stage 1). A config the code cannot read stays as it is."""
    from stablemimic_jax.config import config_from_dict, config_to_dict
    try:
        return dict(config_to_dict(config_from_dict(cfg)), **({"run_id": cfg["run_id"]} if "run_id" in cfg else {}))
    except (ValueError, TypeError):
        return cfg


def _revert(cfg: dict, changes: dict) -> dict:
    """``cfg`` with each changed field set back to its value before the chunk."""
    cfg = json.loads(json.dumps(cfg))
    for key, (was, _) in changes.items():
        *path, leaf = key.split(".")
        node = cfg
        for p in path:
            node = node[p]
        node[leaf] = was
    return cfg


def made_by_chunks(cfg: dict, chunks: list[dict]) -> str:
    """The commands of a run grown in chunks: the first chunk's ``train`` line (the newest config
    with the later chunks' changes undone), then one ``--resume ... --set`` line per chunk that
    changed a setting."""
    first = cfg
    for c in reversed(chunks[1:]):
        first = _revert(first, c.get("changed", {}))
    lines = [made_by(first)]
    for k, c in enumerate(chunks[1:], 2):
        if c.get("changed"):
            sets = " ".join(f"{key}={_set_value(new)}" for key, (_, new) in c["changed"].items())
            lines.append(f"# chunk {k} (from iteration {c['iteration_from']}) resumed with:\n"
                         f"python -m experiments.train --resume <chunk {k - 1}'s run> --out <run> --max-minutes M "
                         f"--set {sets}")
    return "\n".join(lines)


def _sum_col(header, rows, name) -> float:
    if name not in header:
        return 0.0
    i = header.index(name)
    return sum(float(r[i]) for r in rows if i < len(r) and r[i] not in ("", "nan"))


def _last_value(header, rows, name, window: int = 10) -> float:
    """Mean of the finite values of ``name`` over the last ``window`` rows (NaN when none)."""
    if name not in header:
        return float("nan")
    i = header.index(name)
    vals = [float(r[i]) for r in rows[-window:] if i < len(r) and r[i] not in ("", "nan")]
    vals = [v for v in vals if v == v]
    return sum(vals) / len(vals) if vals else float("nan")


def merge_curves(old: tuple[list[str], list[list[str]]], new: tuple[list[str], list[list[str]]],
                 first_new_iteration: int) -> tuple[list[str], list[list[str]]]:
    """One continuous curve: ``old``'s rows up to ``first_new_iteration``, then ``new``'s rows
    (a header that gained columns widens; cells a row lacks stay empty)."""
    (oh, orows), (nh, nrows) = old, new
    header = list(oh) + [k for k in nh if k not in oh] if oh else list(nh)

    def widen(h, rows):
        idx = {k: i for i, k in enumerate(h)}
        return [[r[idx[k]] if k in idx and idx[k] < len(r) else "" for k in header] for r in rows]
    it = lambda r: int(float(r[0]))  # noqa: E731 - "iteration" is the first column
    kept = [r for r in widen(oh, orows) if it(r) <= first_new_iteration] if oh else []
    return header, kept + [r for r in widen(nh, nrows) if it(r) > first_new_iteration]


def _chunk_rows(chunks: list[dict]) -> str:
    lines = ["| chunk | date | GPU | minutes | iterations | env steps | reward / step | tracking episode (steps) |",
             "|---|---|---|---|---|---|---|---|"]
    for k, c in enumerate(chunks, 1):
        lines.append(f"| {k} | {c.get('date', '?')} | {c.get('device') or '?'} | {c.get('wall_minutes', float('nan')):.1f} "
                     f"| {c['iteration_from']} -> {c['iteration_to']} | {c['env_steps_to']:,} "
                     f"| {c.get('reward_per_step', float('nan')):+.4f} | {c.get('tracking_episode_length', float('nan')):.1f} |")
    return "\n".join(lines)


def publish(src: Path, out: Path, device: str, gpu_minutes: float | None = None, log: Path | None = None) -> Path:
    from stablemimic_jax.deploy import export
    from stablemimic_jax.runs.artifact import find_artifact, read_manifest
    from stablemimic_jax.runs.checkpoint import load_checkpoint_params, run_folder_of
    from stablemimic_jax.config import config_from_dict

    art = find_artifact(src)
    if art is None:
        raise FileNotFoundError(f"{src}: no resume artifact (expected {src}/artifact/manifest.json)")
    _, manifest = read_manifest(art)
    iteration, env_steps, cfg = int(manifest["iteration"]), int(manifest["env_steps"]), manifest["config"]
    run = run_folder_of(art)
    tmp = out.parent / f".{out.name}.publish-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        shutil.copytree(art, tmp / "artifact")
        (tmp / "config.json").write_text(json.dumps({"run_id": manifest.get("run_id"), **cfg}, indent=2))
        kind, params, norm, tau = load_checkpoint_params(tmp)
        train_cfg = config_from_dict(cfg)
        obs_clip, action_clip = export.deploy_clips(train_cfg)
        layout = export.deploy_layout(train_cfg)  # its env.history: the exported input is history x 221
        export.export(params, norm, tmp / "policy.onnx", gate_tau=float(tau), kind=kind, obs_clip=obs_clip,
                      action_clip=action_clip, layout=layout)
        header, rows = ([], [])
        if (run / "metrics.csv").is_file():
            header, rows = _metrics_rows(run / "metrics.csv", iteration)
        # ---- chunks: this source continues the folder's run from `first` (0: a new run)
        chunk = json.loads((run / "chunk.json").read_text()) if (run / "chunk.json").is_file() else None
        old_chunks = json.loads((out / "chunks.json").read_text()) if (out / "chunks.json").is_file() else []
        first = int(chunk["iteration_from"]) if chunk else (int(float(rows[0][0])) - 1 if rows else 0)
        if first > 0 and (out / "metrics.csv").is_file():
            header, rows = merge_curves(_metrics_rows(out / "metrics.csv", first), (header, rows), first)
        chunks = [c for c in old_chunks if c["iteration_to"] <= first] if first > 0 else []
        old_cfg = (_as_resumed(json.loads((out / "config.json").read_text()))
                   if first > 0 and chunks and (out / "config.json").is_file() else None)
        chunk = dict(chunk or {"date": time.strftime("%Y-%m-%d"), "device": device, "iteration_from": first,
                               "wall_minutes": _sum_col(header, [r for r in rows if int(float(r[0])) > first],
                                                        "time/iteration_s") / 60.0},
                     iteration_to=iteration, env_steps_to=env_steps,
                     reward_per_step=_last_value(header, rows, "rollout/reward"),
                     tracking_episode_length=_last_value(header, rows, "episode/length_tracking"))
        chunk["device"] = chunk.get("device") or device
        changed = config_changes(old_cfg, cfg) if old_cfg else {}
        if changed:
            chunk["changed"] = changed
        chunks.append(chunk)
        (tmp / "chunks.json").write_text(json.dumps(chunks, indent=2))
        if header:
            with open(tmp / "metrics.csv", "w", newline="") as f:
                csv.writer(f).writerows([header] + rows)
        if log is None and (run / "train_log_tail.txt").is_file():
            log = run / "train_log_tail.txt"
        if log is not None:
            shutil.copy(log, tmp / "train_log.txt")
        iter_min = _sum_col(header, rows, "time/iteration_s") / 60.0
        gpu = f"{gpu_minutes:.1f} GPU minutes in all (starts, compiles and saves included)" if gpu_minutes else ""
        motions = ", ".join(Path(m).stem for m in cfg["motions"])
        getups = ", ".join(Path(m).stem for m in cfg["getup_motions"])
        wm = cfg.get("learner", "ppo") == "wm"
        actor = ("MoE actor: motion expert + recovery expert + proprioceptive gate" if cfg.get("actor", "moe") == "moe"
                 else "single-MLP actor")
        learner = ("world-model learner (`--learner wm`: backpropagation through rollouts imagined in a learned "
                   "model; the exported actor is the EMA of the online one)" if wm else "PPO")
        of = "the world-model learner" if wm else "of the paper's 30,000"
        (tmp / "README.md").write_text(f"""# `{out.name}`: a StableMimic `{cfg['preset']}` policy for the Unitree G1

Trained with this repo's {learner}; {actor}; in MJX on {cfg['ppo']['num_envs']} envs,
{device}.

| | |
|---|---|
| iterations | {iteration:,} ({of}) |
| env steps | {env_steps:,} |
| training time | {iter_min:.1f} min of rollout + update{('; ' + gpu) if gpu else ''} |
| command motions | {motions} |
| get-up motions | {getups} (cut into fall-to-stand segments: `segment_getups={cfg.get('segment_getups')}`) |

## Chunks

The run grows across short GPU stretches (`python -m experiments.chunk`); reward per step and
tracking episode length are means over the chunk's last 10 logged iterations.

{_chunk_rows(chunks)}

This is an early point of a {'long' if wm else '30,000-iteration'} run, published so that the whole pipeline can be
evaluated, rendered and continued without training first. Its tables are in `eval/`.

Files: `policy.onnx` + `policy.json` (the deployable actor: input {layout.history} history frames x
{layout.frame_size} = {layout.actor_size}, obs clip +-{obs_clip:g}, action clip +-{action_clip:g}), `artifact/` (the compact resume artifact: params, optimizer, normalizer, sampler,
iteration, rng, config; env states are re-reset on load), `config.json`, `metrics.csv` (the whole
curve so far){', `train_log.txt`' if log else ''}.

## Commands

```bash
# made by (the 14 LAFAN1 clips from ../shared/data/lafan1_g1; chunks of --max-minutes on fresh GPUs)
{made_by_chunks(cfg, chunks)}
python -m experiments.train --resume policies/{out.name} --out runs/{out.name} --max-minutes M   # continue
python -m experiments.publish_policy runs/{out.name} --out policies/{out.name} --device "<GPU>"

# evaluate (plain MuJoCo, the matched protocols; tables into policies/{out.name}/eval/)
python -m experiments.evaluate --policy policies/{out.name} --protocol all --motions dance

# render a push-fall-recovery rollout
python -m experiments.render --policy policies/{out.name} --command <a dance CSV> --push +x:550 \\
    --seconds 8 --out push.mp4 --strip push.png --plot gate.png
```
""")
        if out.exists():
            old = out.parent / f".{out.name}.publish-old"
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.publish_policy", description=__doc__.split("\n\n")[0])
    ap.add_argument("source", type=Path, help="run folder (with artifact/) or an artifact folder")
    ap.add_argument("--out", type=Path, required=True, help="policy folder to (re)write, e.g. policies/moe_lafan")
    ap.add_argument("--device", default="device not recorded", help="what it was trained on, for the README")
    ap.add_argument("--gpu-minutes", type=float, default=None, help="total GPU minutes behind it, for the README")
    ap.add_argument("--log", type=Path, default=None, help="training log to include")
    args = ap.parse_args(argv)
    try:
        out = publish(args.source, args.out, args.device, args.gpu_minutes, args.log)
    except (OSError, ValueError, KeyError) as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)
        return 2
    print(f"published {out}: " + ", ".join(sorted(p.name for p in out.iterdir())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
