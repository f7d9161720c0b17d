"""The evaluator cannot silently lie: bad policy files are one ``error:`` line before any output,
policy folders resolve, diverged closed loops are marked and excluded, MuJoCo's log goes to the
output folder, export refuses non-finite parameters, deployment clips come from the config."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # `experiments` is a top-level folder of the repo, not installed
    sys.path.insert(0, str(REPO))

from experiments import evaluate as eval_cli  # noqa: E402
from experiments import export as export_cli  # noqa: E402
from experiments import render as render_cli  # noqa: E402
from stablemimic_jax.evaluation import runner as ev  # noqa: E402
from stablemimic_jax.deploy import export  # noqa: E402
from stablemimic_jax.robots import g1  # noqa: E402
from stablemimic_jax.learning import networks as N  # noqa: E402

FAST = ["--workers", "1", "--max-seconds", "2.5", "--trials", "2"]


# ----------------------------------------------------------------------------- helpers
def _exported(tmp_path: Path, kind: str = "mlp", name: str = "policy.onnx", seed: int = 0) -> Path:
    params, norm = export.random_policy(kind, seed)
    path, _ = export.export(params, norm, tmp_path / name)
    return path


def _set_initializer(model: onnx.ModelProto, prefix: str, fn) -> None:
    """Replace every initializer whose name starts with ``prefix`` by ``fn(its array)``."""
    hits = 0
    for i, t in enumerate(model.graph.initializer):
        if t.name.startswith(prefix):
            model.graph.initializer[i].CopyFrom(numpy_helper.from_array(fn(numpy_helper.to_array(t)), t.name))
            hits += 1
    assert hits, prefix


def _drop_action_clip(model: onnx.ModelProto) -> None:
    """Rewire the graph so ``action_mean`` is the unclipped mean (as a file exported before
    clipping, or a foreign one)."""
    clip = next(n for n in model.graph.node if n.op_type == "Clip" and "action_mean" in n.output)
    src = clip.input[0]
    model.graph.node.remove(clip)
    for n in model.graph.node:
        n.output[:] = ["action_mean" if o == src else o for o in n.output]
        n.input[:] = ["action_mean" if i == src else i for i in n.input]


def _tiny_onnx(path: Path, in_dim: int = N.ACTOR_OBS, out_name: str = "action_mean") -> Path:
    w = numpy_helper.from_array(np.zeros((in_dim, N.ACTION), np.float32), "w")
    graph = helper.make_graph([helper.make_node("MatMul", ["obs", "w"], [out_name])], "tiny",
                              [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", in_dim])],
                              [helper.make_tensor_value_info(out_name, TensorProto.FLOAT, ["batch", N.ACTION])],
                              initializer=[w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def _one_error_line(capfd) -> str:
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    return lines[0]


def _write_checkpoint(run: Path, kind: str, params, norm, history: int | None = None,
                      preset: str | None = None) -> Path:
    """A training run folder with one checkpoint in the trainer's format (orbax item of flat
    leaves + JSON sidecar with config and leaf paths), holding just the deployable leaves that
    ``checkpoint.load_checkpoint_params`` reads; ``history``: its config's ``env.history``;
    ``preset``: its config's preset (default ``kind``'s)."""
    import jax
    import orbax.checkpoint as ocp

    from stablemimic_jax import config as Cfg

    cfg = Cfg.make_config(preset or ("moe" if kind == "moe" else "mlp"), "smoke")
    leaves, paths = [], []
    for field, tree in (("params", params), ("normalizer", norm)):
        for kp, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
            paths.append(f".{field}{jax.tree_util.keystr(kp)}")
            leaves.append(np.asarray(x))
    ck = run / "checkpoints" / "ckpt_00000001"
    ck.parent.mkdir(parents=True)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(ck.resolve(), {f"leaf_{i:05d}": x for i, x in enumerate(leaves)})
    ckptr.wait_until_finished()
    ckptr.close()
    cfg_dict = Cfg.config_to_dict(cfg)
    if history is not None:
        cfg_dict["env"]["history"] = history
    ck.with_suffix(".json").write_text(json.dumps({"iteration": 1, "env_steps": 0, "config": cfg_dict,
                                                   "leaf_paths": paths}))
    return run


# ----------------------------------------------------------------------------- C: bad policy files
def _bad_text(tmp):
    p = tmp / "policy.onnx"
    p.write_text("this is not a model\n")
    return p


def _bad_input(tmp):
    return _tiny_onnx(tmp / "p883.onnx", in_dim=N.ACTOR_OBS - 1)


def _bad_output(tmp):
    return _tiny_onnx(tmp / "actions.onnx", out_name="actions")


def _bad_json(tmp):
    p = _exported(tmp)
    meta = json.loads(p.with_suffix(".json").read_text())
    meta["inputs"]["obs"] = ["batch", N.ACTOR_OBS + 1]
    p.with_suffix(".json").write_text(json.dumps(meta))
    return p


def _bad_json_clip(tmp):
    p = _exported(tmp)
    meta = json.loads(p.with_suffix(".json").read_text())
    meta["action_clip"] = 2.0  # the graph clips at 5
    p.with_suffix(".json").write_text(json.dumps(meta))
    return p


BAD = {"text file": (_bad_text, "not a valid ONNX model"), "input 883": (_bad_input, "[batch, 884]"),
       "output name": (_bad_output, "'action_mean'"), "json input": (_bad_json, "inputs.obs"),
       "json clip": (_bad_json_clip, "action_clip")}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_policy_file_is_one_error_line_and_no_output(case, tmp_path, capfd):
    make, says = BAD[case]
    src = tmp_path / "src"
    src.mkdir()
    path = make(src)
    capfd.readouterr()
    for arg in (path, src):  # the file, and the policy folder holding it
        out = tmp_path / "out"
        assert eval_cli.main(["--policy", str(arg), "--out", str(out), "--protocol", "tracking", *FAST]) == 2
        assert says in _one_error_line(capfd)
        assert not out.exists()
        assert render_cli.main(["--policy", str(arg), "--plot", str(out / "g.png"), "--seconds", "0.2"]) == 2
        assert says in _one_error_line(capfd)
        assert not out.exists()
    with pytest.raises(export.PolicyFileError, match=says.replace("[", r"\[").replace("]", r"\]")):
        ev.load_policy(path)


def test_good_export_passes_the_checks(tmp_path):
    for kind in ("moe", "mlp"):
        p = _exported(tmp_path, kind, f"{kind}.onnx")
        info = export.inspect_onnx(p)
        assert info["kind"] == kind and (info["obs_clip"], info["action_clip"]) == (10.0, 5.0)
        assert info["metadata"]["inputs"]["obs"] == ["batch", N.ACTOR_OBS]


# ----------------------------------------------------------------------------- D: policy folders
def test_resolve_policy_folder_rules(tmp_path):
    folder = tmp_path / "moe_lafan"
    folder.mkdir()
    with pytest.raises(export.PolicyFileError, match="no .onnx file"):
        ev.resolve_policy(folder)
    p = _exported(folder, "moe")
    for name in ("config.json", "metrics.csv", "README.md"):
        (folder / name).write_text("x\n")
    (folder / "artifact").mkdir()
    (folder / "eval").mkdir()
    assert ev.resolve_policy(folder) == ("onnx", str(p))
    assert ev.resolve_policy(p) == ("onnx", str(p))
    _exported(folder, "mlp", "other.onnx")
    with pytest.raises(export.PolicyFileError, match="2 .onnx files"):
        ev.resolve_policy(folder)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    assert ev.resolve_policy(run) == ("checkpoint", str(run))
    (run / "checkpoints" / "ckpt_00000005").mkdir()
    assert ev.resolve_policy(run / "checkpoints" / "ckpt_00000005")[0] == "checkpoint"
    with pytest.raises(export.PolicyFileError, match="not an .onnx file"):
        ev.resolve_policy(folder / "config.json")
    with pytest.raises(export.PolicyFileError, match="no such policy"):
        ev.resolve_policy(tmp_path / "missing")
    assert ev.resolve_policy("random-moe:3") == ("builtin", "random-moe:3")


def test_evaluate_and_render_take_a_policy_folder(tmp_path, capfd):
    folder = tmp_path / "policies" / "moe_lafan"
    folder.mkdir(parents=True)
    _exported(folder, "moe")
    (folder / "config.json").write_text("{}\n")
    assert eval_cli.main(["--policy", str(folder), "--protocol", "tracking", "--workers", "1",
                          "--max-seconds", "1.4"]) == 0
    s = json.loads((folder / "eval" / "summary.json").read_text())
    assert s["policy_file"] == str((folder / "policy.onnx").resolve())
    assert s["policy_info"]["kind"] == "moe" and s["policy_info"]["action_clip"] == 5.0
    assert s["tracking"]["clips"][0]["diverged"] is False and s["diverged"] == 0
    assert (folder / "eval" / "tracking_table.md").exists()
    assert render_cli.main(["--policy", str(folder), "--plot", str(tmp_path / "g.png"), "--seconds", "0.4",
                            "--push", "none"]) == 0
    assert (tmp_path / "g.png").exists()
    capfd.readouterr()
    # a plain .onnx needs --out
    assert eval_cli.main(["--policy", str(folder / "policy.onnx"), "--protocol", "tracking"]) == 2
    assert "--out is required" in _one_error_line(capfd)


# ----------------------------------------------------------------------------- B: divergence
def test_all_nan_policy_is_diverged_everywhere(tmp_path, capfd, monkeypatch):
    """MuJoCo would zero NaN controls and the rollout would get a plausible MPBPE: instead every
    clip and trial is diverged, a failure, out of the means; nothing non-finite is written."""
    src = tmp_path / "nan"
    src.mkdir()
    p = _exported(src, "mlp")
    model = onnx.load(str(p))
    _set_initializer(model, "policy/output/bias", lambda a: np.full_like(a, np.nan))
    onnx.save(model, str(p))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    out = tmp_path / "out"
    capfd.readouterr()
    assert eval_cli.main(["--policy", str(src), "--out", str(out), "--protocol", "all", *FAST]) == 0
    err = capfd.readouterr().err
    assert sum("diverged" in ln for ln in err.splitlines()) == 1 and "3 of 3 rollouts diverged" in err
    text = (out / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    s = json.loads(text)
    clip = s["tracking"]["clips"][0]
    assert clip["diverged"] and clip["fell"] and clip["mpbpe"] is None and clip["evaluated_frames"] == 0
    assert clip["diverged_frame"] == 1 and "non-finite policy output" in clip["diverged_reason"]
    assert s["tracking"]["mean_over_clips"]["mpbpe"] is None
    for t in s["recovery"]["trials"]:
        assert t["diverged"] and t["fell"] and not t["success"] and t["limb_speed_p95"] is None
    o = s["recovery"]["overall"]
    assert o["n"] == 2 and o["diverged"] == 2 and o["success_rate"] == 0.0 and o["fell_rate"] == 100.0
    assert o["limb_speed_p95"] is None and o["n_window"] == 0
    assert "| yes | yes |" in (out / "tracking_table.md").read_text()  # Fell, Diverged
    assert "Diverged" in (out / "recovery_table.md").read_text()
    assert json.loads((out / "per_trial" / "recovery_trials.json").read_text())[0]["diverged"] is True
    assert not (cwd / "MUJOCO_LOG.TXT").exists()


def test_unclipped_huge_actions_are_diverged(tmp_path, capfd):
    """An ONNX without an action clip (exported before clipping, or foreign) whose outputs are
    ~1e20: MuJoCo clamps the controls to ctrlrange without a word and every actuator saturates,
    driving joints far past their limits; the rollout is diverged, not a plausible MPBPE."""
    src = tmp_path / "huge"
    src.mkdir()
    p = _exported(src, "mlp")
    p.with_suffix(".json").unlink()
    model = onnx.load(str(p))
    _drop_action_clip(model)
    _set_initializer(model, "policy/output/bias", lambda a: np.full_like(a, 1e20))
    onnx.save(model, str(p))
    assert export.inspect_onnx(p)["action_clip"] is None
    out = tmp_path / "out"
    capfd.readouterr()
    assert eval_cli.main(["--policy", str(p), "--out", str(out), "--protocol", "tracking", *FAST]) == 0
    err = capfd.readouterr().err
    assert "no observation and/or action Clip node" in err and "1 of 1 rollouts diverged" in err
    clip = json.loads((out / "summary.json").read_text())["tracking"]["clips"][0]
    assert clip["diverged"] and clip["fell"] and clip["mpbpe"] is None
    assert "outside its range" in clip["diverged_reason"] or "MuJoCo" in clip["diverged_reason"]


def test_mujoco_log_goes_to_out_not_cwd(tmp_path, capfd, monkeypatch):
    """A MuJoCo instability warning during a CLI run (forced here: a huge joint velocity at the
    start) lands in OUT/MUJOCO_LOG.TXT, not in the working directory nor on the console."""
    set_state = ev.Runner.set_state

    def blow_up(self, ref, frame):
        set_state(self, ref, frame)
        self.data.qvel[10] = 1e12

    monkeypatch.setattr(ev.Runner, "set_state", blow_up)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    out = tmp_path / "out"
    capfd.readouterr()
    assert eval_cli.main(["--policy", "zero", "--out", str(out), "--protocol", "tracking", *FAST]) == 0
    cap = capfd.readouterr()
    assert "Nan, Inf or huge value" not in cap.err + cap.out  # MuJoCo's console echo is off
    clip = json.loads((out / "summary.json").read_text())["tracking"]["clips"][0]
    assert clip["diverged"] and "mjWARN_BADQVEL" in clip["diverged_reason"]
    assert "QVEL" in (out / "MUJOCO_LOG.TXT").read_text()
    assert not (cwd / "MUJOCO_LOG.TXT").exists() and Path.cwd() == cwd
    assert ev.mujoco.MjLogConfig.get().logfile == "MUJOCO_LOG.TXT"  # restored after the run


class _Sabotage:
    """Zero actions, but corrupts the simulation once (a stand-in for a physics blow-up)."""

    kind, name = "zero", "sabotage"

    def __init__(self, at: int, fn):
        self.at, self.fn, self.n, self.data = at, fn, 0, None

    def __call__(self, obs):
        if self.n == self.at:
            self.fn(self.data)
        self.n += 1
        return np.zeros((len(obs), N.ACTION), np.float32), None


@pytest.fixture(scope="module")
def stand():
    from stablemimic_jax.motion import library as motion

    arr = np.zeros((60, 36))
    arr[:, 2] = g1.STAND_HEIGHT
    arr[:, 6] = 1.0
    arr[:, 7:] = g1.DEFAULT_JOINT_POS
    return ev.Reference.from_motion(motion.convert(arr, name="stand"))


def _qvel(d):
    d.qvel[10] = 1e12


def _teleport(d):
    d.qpos[0] += 150.0


def _joint(d):
    d.qpos[7 + g1.JOINT_NAMES.index("left_knee_joint")] = 5.0


def _qacc(d):
    d.qvel[6:] = 1e3  # every joint at 1e3 rad/s: |qacc| ~ 2e7 > 1e6, below MuJoCo's own 1e10 check


@pytest.mark.parametrize("fn,reason", [(_qvel, "mjWARN_BADQVEL"), (_teleport, "m from its start"),
                                       (_joint, "outside its range")])
def test_divergence_detectors_stop_the_rollout(stand, fn, reason, tmp_path, monkeypatch):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    pol = _Sabotage(5, fn)
    runner = ev.Runner(pol, [stand])
    pol.data = runner.data
    with ev.mujoco_log_to(tmp_path / "out"):
        rec = runner.rollout(stand, 0, 20, record_state=True)
    div = rec["divergence"]
    assert div is not None and reason in div["reason"] and div["frame"] == 6
    assert len(rec["root_pos"]) == 6 and len(rec["qpos"]) == 6 and len(rec["action"]) == 5
    assert len(rec["tau"]) == 5 * runner.n_substeps
    s = ev.analyze_recovery(rec, stand, ev.Push(2, 2, (1.0, 0.0), 100.0))
    assert s["diverged"] and s["fell"] and not s["success"] and s["torque_p95"] is None
    assert not (cwd / "MUJOCO_LOG.TXT").exists()
    if reason.startswith("mjWARN"):
        assert "QVEL" in (tmp_path / "out" / "MUJOCO_LOG.TXT").read_text()
    # an undisturbed rollout of the same length does not diverge
    assert ev.Runner(ev.ZeroPolicy(), [stand]).rollout(stand, 0, 20)["divergence"] is None


def test_qacc_threshold(stand, tmp_path):
    pol = _Sabotage(3, _qacc)
    runner = ev.Runner(pol, [stand])
    pol.data = runner.data
    with ev.mujoco_log_to(tmp_path):
        rec = runner.rollout(stand, 0, 10)
    assert rec["divergence"] is not None and "|qacc|" in rec["divergence"]["reason"]  # ours, before MuJoCo's
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def _huge_output(params, kind, scale=1e38, sign_by_expert=False):
    """Output layers scaled to ``scale``; ``sign_by_expert``: the motion expert's all positive, the
    recovery expert's all negative (opposite infinities, whatever the input)."""
    out = {}
    for n in (("policy",) if kind == "mlp" else ("motion_expert", "recovery_expert")):
        s = -1.0 if (sign_by_expert and n == "recovery_expert") else 1.0
        layer = params["actor"][n]["output"]
        k = np.abs(np.asarray(layer["kernel"])) if sign_by_expert else np.asarray(layer["kernel"])
        out[n] = {"kernel": s * scale * k / np.abs(k).max(), "bias": s * np.full_like(np.asarray(layer["bias"]), scale)}
    for n, layer in out.items():
        params["actor"][n] = {**params["actor"][n], "output": layer}
    return params


def test_checkpoint_with_huge_output_weights(tmp_path):
    """From a run folder (checkpoint.load_checkpoint_params; clips from its config): a MoE whose experts
    overflow to opposite infinities blends to NaN, which no clip hides: diverged. An MLP with huge
    weights is clipped to +-action_clip: bounded, not diverged (and it falls)."""
    params, norm = export.random_policy("moe", 1)
    run = _write_checkpoint(tmp_path / "moe_run", "moe", _huge_output(params, "moe", sign_by_expert=True), norm)
    pol = ev.load_policy(run)
    assert isinstance(pol, ev.JaxPolicy) and (pol.obs_clip, pol.action_clip) == (10.0, 5.0)
    refs = ev.load_references(None)
    res = ev.Runner(pol, refs).recovery_trial(ev.load_disturbances()["trials"][0], horizon_s=1.0, onset_s=0.5)
    s = res["summary"]
    assert s["diverged"] and "non-finite policy output" in s["diverged_reason"] and not s["success"]
    assert res["window"] is None

    params, norm = export.random_policy("mlp", 2)
    run = _write_checkpoint(tmp_path / "mlp_run", "mlp", _huge_output(params, "mlp", scale=1e30), norm)
    runner = ev.Runner(ev.load_policy(run), refs)
    rec = runner.rollout(refs[0], 0, 60)
    assert rec["divergence"] is None
    assert np.abs(rec["action"]).max() == 5.0 and np.mean(np.abs(rec["action"]) == 5.0) > 0.9


def test_export_refuses_non_finite_params(tmp_path, capfd):
    params, norm = export.random_policy("mlp", 0)
    layer = dict(params["actor"]["policy"]["output"])
    layer["bias"] = np.asarray(layer["bias"]).copy()
    layer["bias"][3] = np.nan
    params["actor"]["policy"] = {**params["actor"]["policy"], "output": layer}
    with pytest.raises(ValueError, match="non-finite"):
        export.export(params, norm, tmp_path / "direct" / "policy.onnx")
    assert not (tmp_path / "direct").exists()
    run = _write_checkpoint(tmp_path / "run", "mlp", params, norm)
    capfd.readouterr()
    out = tmp_path / "exported" / "policy.onnx"
    assert export_cli.main([str(run), "--out", str(out)]) == 2
    assert "non-finite" in _one_error_line(capfd)
    assert not out.exists() and not out.parent.exists()
    # a finite checkpoint exports, with its config's clips in the graph and in policy.json
    params, norm = export.random_policy("mlp", 0)
    good = _write_checkpoint(tmp_path / "good", "mlp", params, norm)
    assert export_cli.main([str(good), "--out", str(out)]) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert (meta["obs_clip"], meta["action_clip"]) == (10.0, 5.0)
    assert export.inspect_onnx(out)["action_clip"] == 5.0


def test_deploy_clips_from_config_with_fallbacks():
    from stablemimic_jax import config as Cfg

    new = SimpleNamespace(ppo=SimpleNamespace(obs_clip=3.0), env=SimpleNamespace(action_clip=2.0))
    assert export.deploy_clips(new) == (3.0, 2.0)
    old = SimpleNamespace(ppo=SimpleNamespace(), env=SimpleNamespace())  # a config from before the fields
    assert export.deploy_clips(old) == (10.0, 5.0)
    from stablemimic_jax.config import EnvConfig

    cfg = Cfg.make_config("moe", "smoke")  # today's TrainConfig, with or without the clip fields
    want = (getattr(Cfg.PPOConfig(), "obs_clip", 10.0), getattr(EnvConfig(), "action_clip", 5.0))
    assert export.deploy_clips(cfg) == want
    with pytest.raises(ValueError, match="obs_clip"):
        export.build_onnx(*export.random_policy("mlp", 0), obs_clip=float("nan"))


def test_history_2_policy_exports_checks_and_evaluates(stand, tmp_path, capfd):
    """A policy trained with ``env.history=2`` (obs 2 x 221 = 442): the export records history 2
    (graph input and policy.json), passes ``inspect_onnx``, and the evaluator builds a 2-frame
    history for it (ONNX file, policy folder and checkpoint alike); a policy.json whose history
    disagrees with the graph is one ``error:`` line."""
    import jax

    from stablemimic_jax.envs.obs import make_layout

    lay = make_layout(history=2)
    params = N.make_networks("moe", gate_tau=0.8, layout=lay).init(jax.random.PRNGKey(3))
    norm = N.init_normalizer_params(layout=lay)
    run = _write_checkpoint(tmp_path / "run", "moe", params, norm, history=2)
    capfd.readouterr()
    path = tmp_path / "h2" / "policy.onnx"
    assert export_cli.main([str(run), "--out", str(path)]) == 0
    assert "obs 442 = 2 x 221" in capfd.readouterr().out
    md = json.loads(path.with_suffix(".json").read_text())
    assert md["inputs"]["obs"] == ["batch", 442]
    assert (md["observation"]["history"], md["observation"]["size"], md["observation"]["frame_size"]) == (2, 442, 221)
    info = export.inspect_onnx(path)
    assert info["kind"] == "moe" and info["layout"] == lay
    onnx_pol, ckpt_pol = ev.load_policy(path.parent), ev.load_policy(run)
    assert onnx_pol.layout == ckpt_pol.layout == lay
    obs = np.random.default_rng(0).normal(size=(4, 442)).astype(np.float32)
    np.testing.assert_allclose(onnx_pol(obs)[0], ckpt_pol(obs)[0], atol=1e-4, rtol=1e-6)
    seen = []
    runner = ev.Runner(lambda o: (seen.append(o.shape), onnx_pol(o))[1], [stand], layout=lay)
    rec = runner.rollout(stand, 0, 5)
    assert rec["divergence"] is None and rec["action"].shape == (5, N.ACTION) and seen == [(1, 442)] * 5
    assert ev.Runner(onnx_pol, [stand]).layout.history == 2  # the policy's own layout by default
    with pytest.raises(ValueError, match="the policy takes history 2"):
        ev.Runner(onnx_pol, [stand], layout=make_layout())
    # the default export is unchanged: history 4, 884
    assert export.inspect_onnx(_exported(tmp_path))["layout"] == make_layout()
    # a policy.json recording history 4 for the 442-wide graph
    path.with_suffix(".json").write_text(json.dumps(export.policy_metadata("moe", 0.8, path.name)))
    with pytest.raises(export.PolicyFileError, match=r"input \[batch, 442\] is 2 history frames x 221, but "
                                                     r"policy.json records observation.history 4"):
        export.inspect_onnx(path)
    capfd.readouterr()
    out = tmp_path / "out"
    assert eval_cli.main(["--policy", str(path), "--out", str(out), "--protocol", "tracking", *FAST]) == 2
    assert "observation.history 4" in _one_error_line(capfd)
    assert not out.exists()


# ----------------------------------------------------------------------------- issue 21: --out
def test_evaluations_into_one_folder_never_mix(tmp_path, capfd):
    """Issue 21.2: a recovery eval, then a tracking eval into the same --out: the folder is the
    tracking eval's alone (no stale recovery table beside a summary without recovery), and only
    the tracking table is printed. A folder holding other files is refused, untouched."""
    out = tmp_path / "eval"
    assert eval_cli.main(["--policy", "zero", "--out", str(out), "--protocol", "recovery", *FAST]) == 0
    assert (out / "recovery_table.md").is_file() and (out / "per_trial" / "recovery_trials.json").is_file()
    capfd.readouterr()
    assert eval_cli.main(["--policy", "zero", "--out", str(out), "--protocol", "tracking", *FAST]) == 0
    cap = capfd.readouterr()
    assert "Complete-sequence tracking" in cap.out and "Recovery from" not in cap.out
    assert "recovery" not in json.loads((out / "summary.json").read_text())
    left = sorted(p.name for p in out.rglob("*recovery*"))
    assert left == [], left
    assert (out / "tracking_table.md").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["eval"]  # no temporary folder left beside it

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert eval_cli.main(["--policy", "zero", "--out", str(mine), "--protocol", "tracking", *FAST]) == 2
    assert "holds files that are not an evaluation's (notes.txt)" in _one_error_line(capfd)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


@pytest.mark.parametrize("where", ["sys", "under_a_file"])
def test_unwritable_out_is_one_error_line_before_any_rollout(where, tmp_path, capfd, monkeypatch):
    """Issue 21.3: ``--out /sys/x`` or a path under a file: one ``error:`` line, exit 2, and no
    rollout started."""
    if where == "sys":
        if not Path("/sys").is_dir():
            pytest.skip("no /sys here")
        out = Path("/sys/x")
    else:
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "eval"
    from stablemimic_jax.evaluation import pool as eval_pool

    def no_rollout(*a, **k):
        raise AssertionError("a rollout started")
    monkeypatch.setattr(eval_pool, "run_tasks", no_rollout)
    capfd.readouterr()
    assert eval_cli.main(["--policy", "zero", "--out", str(out), "--protocol", "tracking", *FAST]) == 2
    line = _one_error_line(capfd)
    assert line.startswith(f"error: --out {out}: cannot write there"), line


def test_recovery_against_the_stand_command(tmp_path):
    """``--motions stand``: the recovery protocol on the embedded static-standing command (the
    disturbances' dance clips fall back to it by index); no shorter-than-a-trial warning."""
    import warnings

    from stablemimic_jax.paths import STAND_MOTION

    out = tmp_path / "eval"
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        assert eval_cli.main(["--policy", "zero", "--out", str(out), "--protocol", "recovery", "--motions", "stand",
                              *FAST]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["motions"] == [STAND_MOTION] and s["clips"] == ["stand"]
    assert [t["clip"] for t in s["recovery"]["trials"]] == ["stand", "stand"]


def test_stand_run_is_evaluated_against_its_own_command(tmp_path, capfd):
    """A stand-preset run (or a policy folder with its config.json) defaults to ``--motions
    stand``; other runs keep the embedded dance; an explicit --motions wins."""
    from stablemimic_jax import config as Cfg
    from stablemimic_jax.paths import DEFAULT_MOTIONS, STAND_MOTION

    params, norm = export.random_policy("moe", 0)
    stand_run = _write_checkpoint(tmp_path / "stand_run", "moe", params, norm, preset="stand")
    moe_run = _write_checkpoint(tmp_path / "moe_run", "moe", params, norm)
    folder = tmp_path / "published"
    folder.mkdir()
    _exported(folder, "moe")
    (folder / "config.json").write_text(json.dumps({"run_id": "x", **Cfg.config_to_dict(Cfg.make_config("stand"))}))
    capfd.readouterr()

    def picked(policy, *extra):
        args = eval_cli._parse(["--policy", str(policy), "--out", str(tmp_path / "o"), "--protocol", "recovery",
                                *extra])
        refs = eval_cli._check_inputs(args, ev)[3]
        return ev.resolve_motion_paths(args.motions), [r.name for r in refs]

    assert picked(stand_run) == ([STAND_MOTION], ["stand"])
    assert "stand-preset policy" in capfd.readouterr().err
    assert picked(folder) == ([STAND_MOTION], ["stand"])
    assert picked(moe_run) == (list(DEFAULT_MOTIONS), ["dance_default"])
    assert picked(stand_run, "--motions", DEFAULT_MOTIONS[0]) == (list(DEFAULT_MOTIONS), ["dance_default"])
    assert eval_cli.trained_preset("builtin", "zero") is None
