"""PPO training loop: CLI dry run, config errors before compile, one tiny iteration, exact resume.

One tiny config (4 envs x 4 steps, 1 epoch x 2 minibatches, clips cut to 300 frames) is compiled
once per session (init ~30 s, rollout ~70 s, update ~7 s on a loaded 2-core CPU) and shared.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # `experiments` is a top-level folder of the repo, not installed
    sys.path.insert(0, str(REPO))

from experiments import train as cli  # noqa: E402
from stablemimic_jax import networks as N  # noqa: E402
from stablemimic_jax import train as T  # noqa: E402

LAFAN = REPO.parent / "shared" / "data" / "lafan1_g1"


def _motion_args() -> list[str]:
    """The embedded defaults once they exist, else two LAFAN clips."""
    if all(Path(p).is_file() for p in T.DEFAULT_MOTIONS + T.DEFAULT_GETUP_MOTIONS):
        return []
    return ["--motions", str(LAFAN / "dance1_subject1.csv"),
            "--getup-motions", str(LAFAN / "fallAndGetUp1_subject1.csv")]


def _motion_fields() -> dict:
    a = _motion_args()
    if not a:
        return {}
    return dict(motions=(a[1],), getup_motions=(a[3],))


TINY = ["ppo.num_envs=4", "ppo.rollout_steps=4", "ppo.epochs=1", "ppo.minibatches=2"]


@pytest.fixture(scope="session")
def tiny():
    cfg = T.make_config("moe", "smoke", TINY, iterations=1, clip_frames=300, checkpoint_every=0,
                        **_motion_fields())
    return cfg, T.Trainer(cfg)


@pytest.fixture
def no_compile(monkeypatch):
    """Any attempt to compile a training function fails the test."""
    def boom(self, *a, **k):
        raise AssertionError(f"{self.name} was compiled")
    monkeypatch.setattr(T._Compiled, "__call__", boom)


def _host(tree):
    return jax.tree.map(lambda x: np.array(x), tree)


# ---------------------------------------------------------------------------------- fast
def _count(out: str, row: str) -> int:
    m = re.search(rf"^{re.escape(row)}\s+([\d,]+)$", out, re.M)
    assert m, f"no {row!r} row in:\n{out}"
    return int(m.group(1).replace(",", ""))


def test_dry_run_parameter_counts_and_layout(capsys, no_compile):
    assert cli.main(["moe", "--dry-run", *_motion_args()]) == 0
    out = capsys.readouterr().out
    assert _count(out, "actor (total)") == N.PAPER_MOE_ACTOR_PARAMS == 1_298_301
    assert _count(out, "actor/gate") == 56_130
    assert _count(out, "actor/motion_expert") == _count(out, "actor/recovery_expert") == 621_085
    assert _count(out, "critic") == N.PAPER_CRITIC_PARAMS == 896_001
    assert "actor obs 884 = 4 history frames" in out and "gate obs 372" in out
    assert "critic obs 1428" in out and "history_with_getup 884" in out and "[1411:1428)" in out

    assert cli.main(["mlp", "--dry-run", "--preset", "smoke", *_motion_args()]) == 0
    out = capsys.readouterr().out
    assert _count(out, "actor (total)") == 1_569_822  # the paper's 1,569,850 minus a 29-D std (28)
    assert _count(out, "critic") == 896_001
    assert "actor/gate" not in out


def test_presets():
    moe, mlp, base = (T.make_config(p) for p in T.PRESETS)
    assert (moe.actor, mlp.actor, base.actor) == ("moe", "mlp", "mlp")
    assert moe.ppo.num_envs == mlp.ppo.num_envs == base.ppo.num_envs == 4096
    assert moe.ppo == mlp.ppo and moe.env == mlp.env
    assert base.env.reset.recovery_fraction == 0.0
    assert base.ppo.gate_ce_coef == base.ppo.consistency_coef == base.ppo.alignment_coef == 0.0
    p = moe.ppo
    assert (p.rollout_steps, p.epochs, p.minibatches, p.gamma, p.lam, p.clip, p.value_coef, p.entropy_coef,
            p.learning_rate, p.desired_kl, p.max_grad_norm, p.gate_ce_coef, p.consistency_coef,
            p.alignment_coef, p.gate_tau, p.init_std) == (24, 5, 4, 0.99, 0.95, 0.2, 1.0, 0.05, 1e-3, 0.01,
                                                          1.0, 0.1, 0.01, 4.0, 1.0, 1.0)
    smoke = T.make_config("tracking_only", "smoke")
    assert smoke.ppo.num_envs == 32 and smoke.iterations <= 5 and smoke.ppo.rollout_steps == 24
    assert smoke.env.reset.recovery_fraction == 0.0
    assert T.config_from_dict(json.loads(json.dumps(T.config_to_dict(smoke)))) == smoke


def test_bad_config_errors_before_compile(capsys, no_compile):
    assert cli.main(["moe", "--num-envs", "30", *_motion_args()]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "divisible by ppo.minibatches" in err
    assert cli.main(["moe", "--set", "ppo.no_such_knob=1"]) == 2
    assert "no field 'no_such_knob'" in capsys.readouterr().err
    assert cli.main(["moe", "--set", "ppo.gamma=1.5"]) == 2
    assert "ppo.gamma" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # argparse: unknown preset
        cli.main(["nope"])
    assert e.value.code == 2
    assert cli.main([]) == 2
    with pytest.raises(ValueError, match="unknown preset"):
        T.make_config("nope")
    with pytest.raises(ValueError, match="unknown size preset"):
        T.make_config("moe", "huge")


def test_missing_or_invalid_motion_errors_before_compile(tmp_path, capsys, no_compile):
    missing = tmp_path / "missing.csv"
    assert cli.main(["moe", "--preset", "smoke", "--motions", str(missing), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing.csv" in err and "not found" in err
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2,3\n")
    good = _motion_args()[:2]  # a valid command motion, so the get-up file is the one rejected
    assert cli.main(["moe", "--preset", "smoke", *good, "--getup-motions", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "bad.csv" in err
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------------- compiled
def test_one_iteration_is_on_policy_changes_params_and_stays_finite(tiny):
    cfg, tr = tiny
    ts = tr.init()
    params0, norm0 = _host(ts.params), _host(ts.normalizer)
    ts, traj = tr.rollout(ts)
    # the stored log-probs are those of the rollout's params and normalizer (exact on-policy start)
    mean, log_std, aux = tr.networks.actor_apply(params0, running_statistics.normalize(traj.obs, norm0["actor"]))
    np.testing.assert_allclose(N.log_prob(mean, log_std, traj.actions), traj.log_prob, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(aux["gate_weights"][..., 0], traj.motion_weight, atol=1e-6)
    assert traj.obs.shape == (4, 4, 884) and traj.critic_obs.shape == (4, 4, 1428)
    assert traj.gate_target.shape == (4, 4, 2) and traj.bootstrap_value.shape == (4,)
    ts, metrics = tr.update(ts, traj)
    m = {k: float(v) for k, v in jax.device_get(metrics).items()}

    assert int(ts.iteration) == 1 and T.env_steps_of(ts) == 16
    changed = jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != b)), ts.params, params0))
    assert all(changed), "every parameter array should move after one adam step"
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(ts.params))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(ts.normalizer))
    nan_ok = {"episode/length", "episode/return"} | {f"gate/motion_weight_{n}" for n in T.REGIME_NAMES} | {
        "gate/motion_weight_target_recovery", "gate/motion_weight_target_motion"}  # NaN: no such sample
    for k, v in m.items():
        assert np.isfinite(v) or k in nan_ok, (k, v)
    assert abs(sum(m[f"regime/frac_{n}"] for n in T.REGIME_NAMES) - 1.0) < 1e-6
    assert cfg.ppo.lr_min <= m["ppo/lr"] <= cfg.ppo.lr_max
    assert float(ts.lr) == pytest.approx(float(ts.opt_state.hyperparams["learning_rate"]))
    assert m["loss/gate_ce"] > 0.0 and m["loss/entropy"] > 0.0


def test_resume_equals_straight_run(tiny, tmp_path):
    cfg, tr = tiny
    straight = T.train(dataclasses.replace(cfg, iterations=4), tmp_path / "a", trainer=tr, tensorboard=False)

    run = tmp_path / "b"
    half = T.train(dataclasses.replace(cfg, iterations=2), run, trainer=tr)
    assert int(half.iteration) == 2
    assert [p.name for p in T.complete_checkpoints(run)] == ["ckpt_00000002"]
    resumed = T.train(dataclasses.replace(cfg, iterations=4), run, resume=run, trainer=tr)

    a, b = _host(straight), _host(resumed)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    assert int(resumed.iteration) == 4 and T.env_steps_of(resumed) == 4 * 16

    # run folder: resolved config, csv of every logged iteration, TensorBoard events, checkpoints
    assert T.config_from_dict(json.loads((run / "config.json").read_text())) == dataclasses.replace(cfg, iterations=4)
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    header = rows[0].split(",")
    assert header[:2] == ["iteration", "env_steps"] and "time/rollout_s" in header and "time/update_s" in header
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4"]
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    assert [p.name for p in T.complete_checkpoints(run)] == ["ckpt_00000002", "ckpt_00000004"]
    meta = json.loads((run / "checkpoints" / "ckpt_00000004.json").read_text())
    assert meta["iteration"] == 4 and meta["config"]["ppo"]["num_envs"] == 4

    # a process killed mid-save leaves an orbax tmp dir or a checkpoint without its sidecar:
    # both are ignored and the latest complete checkpoint is used
    ck = run / "checkpoints"
    (ck / "ckpt_00000006.orbax-checkpoint-tmp-1712345678").mkdir()
    (ck / "ckpt_00000005").mkdir()
    assert T.resolve_checkpoint(run).name == "ckpt_00000004"
    restored = _host(tr.restore(run))
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(FileNotFoundError, match="incomplete"):
        T.resolve_checkpoint(ck / "ckpt_00000005")

    # only the newest `keep` complete checkpoints survive a save
    T.save_checkpoint(run, resumed, cfg, keep=1)
    assert [p.name for p in T.complete_checkpoints(run)] == ["ckpt_00000004"]
    assert not (ck / "ckpt_00000002").exists() and not (ck / "ckpt_00000002.json").exists()

    # CLI resume: the run's saved config, with a longer horizon
    args = cli._parser().parse_args(["--resume", str(run), "--iterations", "6"])
    assert cli.build_config(args) == dataclasses.replace(cfg, iterations=6)
    with pytest.raises(ValueError, match="cannot change when resuming"):
        cli.build_config(cli._parser().parse_args(["--resume", str(run), "--num-envs", "8"]))


def test_checkpoint_to_deployable_policy_and_onnx(tiny, tmp_path):
    """A run folder -> (kind, params, normalizer) without building an env -> ONNX that matches."""
    pytest.importorskip("onnxruntime")
    import onnxruntime as ort

    from experiments import export as export_cli

    cfg, tr = tiny
    run = tmp_path / "run"
    ts = T.train(dataclasses.replace(cfg, iterations=1), run, trainer=tr, tensorboard=False)
    kind, params, norm, tau = T.load_checkpoint_params(run)
    assert (kind, tau) == ("moe", cfg.ppo.gate_tau)
    for x, y in zip(jax.tree.leaves(_host(ts.params)), jax.tree.leaves(_host(params))):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree.leaves(_host(ts.normalizer)), jax.tree.leaves(_host(norm))):
        np.testing.assert_array_equal(x, y)
    assert np.any(np.asarray(norm["actor"].mean) != 0.0)  # the trained statistics, not a fresh init

    onnx_path = tmp_path / "policy.onnx"
    assert export_cli.main([str(run), "--out", str(onnx_path)]) == 0
    obs = np.random.default_rng(0).normal(size=(5, 4, 221)).astype(np.float32)
    obs[:, :, 64:128] = 0.0  # the get-up slots are always zero (their trained std is the 0.01 floor)
    obs = obs.reshape(5, 884)
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    mean_onnx, gate_onnx = sess.run(["action_mean", "gate_weights"], {"obs": obs})
    mean, _, aux = tr.networks.actor_apply(params, running_statistics.normalize(jnp.asarray(obs), norm["actor"]))
    np.testing.assert_allclose(mean_onnx, np.asarray(mean), rtol=1e-5, atol=1e-5)  # float32 parity
    np.testing.assert_allclose(gate_onnx, np.asarray(aux["gate_weights"]), atol=1e-5)
