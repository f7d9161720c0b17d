"""PPO training loop: CLI dry run, config errors before compile, one tiny iteration, exact resume,
the resume artifact, non-finite guard, signals, healing checkpoints, resume truncation.

One tiny config (tests/tiny_config.py: 4 envs x 4 steps, 1 epoch x 2 minibatches, clips cut to
300 frames) is compiled once per session (init ~30 s, rollout ~70 s, update ~7 s on a loaded 2-core
CPU) and shared with test_learning (conftest's `tiny`); the signal and chunk tests run the CLI in
a subprocess, which loads those programs from the session's compilation cache (conftest).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import struct
import subprocess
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
from stablemimic_jax.runs import artifact as A  # noqa: E402
from stablemimic_jax.runs import checkpoint as C  # noqa: E402
from stablemimic_jax import config as Cfg  # noqa: E402
from stablemimic_jax.learning.common import Compiled  # noqa: E402
from stablemimic_jax.learning import networks as N  # noqa: E402
from stablemimic_jax.envs import regimes as R  # noqa: E402
from stablemimic_jax.runs import runctl as RC  # noqa: E402
from stablemimic_jax.runs import runlog as RL  # noqa: E402
from stablemimic_jax.runs import train as T  # noqa: E402
from stablemimic_jax.learning import ppo as TR  # noqa: E402

from tiny_config import LAFAN, TINY, motion_args as _motion_args  # noqa: E402  (fixture `tiny`: conftest)


@pytest.fixture
def no_compile(monkeypatch):
    """Any attempt to compile a training function fails the test."""
    def boom(self, *a, **k):
        raise AssertionError(f"{self.name} was compiled")
    monkeypatch.setattr(Compiled, "__call__", boom)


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
    # no --preset: the full-size plan with a rough time / memory estimate comes first
    plan = next(line for line in out.splitlines() if line.startswith("plan: "))
    assert "4096 envs x 24 steps" in plan and "iterations 1..30000" in plan
    assert "~0.80 s/iteration" in plan and "~6.7 h" in plan and re.search(r"memory ~\d+\.\d GiB", plan), plan

    assert cli.main(["mlp", "--dry-run", "--preset", "smoke", *_motion_args()]) == 0
    out = capsys.readouterr().out
    assert _count(out, "actor (total)") == 1_569_822  # the paper's 1,569,850 minus a 29-D std (28)
    assert _count(out, "critic") == 896_001
    assert "actor/gate" not in out
    assert "plan: " not in out  # smoke size: no full-run estimate


def test_presets():
    moe, mlp, base = (Cfg.make_config(p) for p in ("moe", "mlp", "tracking_only"))
    assert (moe.actor, mlp.actor, base.actor) == ("moe", "mlp", "mlp")
    assert moe.ppo.num_envs == mlp.ppo.num_envs == base.ppo.num_envs == 4096
    assert moe.ppo == mlp.ppo and moe.env == mlp.env
    assert base.env.reset.recovery_fraction == 0.0
    assert base.ppo.gate_ce_coef == base.ppo.consistency_coef == base.ppo.alignment_coef == 0.0
    p = moe.ppo
    assert (p.rollout_steps, p.epochs, p.minibatches, p.gamma, p.lam, p.clip, p.value_coef, p.entropy_coef,
            p.learning_rate, p.desired_kl, p.max_grad_norm, p.gate_ce_coef, p.consistency_coef,
            p.alignment_coef, p.gate_tau, p.init_std) == (24, 5, 4, 0.99, 0.95, 0.2, 1.0, 0.05, 1e-3, 0.01,
                                                          1.0, 0.1, 0.01, 0.01, 1.0, 0.5)
    # the readings (README "Readings"): transition 4.0 on transition samples' gate CE, entropy mean
    assert (p.transition_coef, p.transition_coef_on, p.entropy_reduction, p.grad_clip) == (
        4.0, "gate_ce", "mean", "per_network")
    smoke = Cfg.make_config("tracking_only", "smoke")
    assert smoke.ppo.num_envs == 32 and smoke.iterations <= 5 and smoke.ppo.rollout_steps == 24
    assert smoke.env.reset.recovery_fraction == 0.0
    assert Cfg.config_from_dict(json.loads(json.dumps(Cfg.config_to_dict(smoke)))) == smoke


def test_stand_preset():
    """``stand``: the moe preset (actor, gate losses, recovery resets at 0.5) with the constant
    standing pose as the command and the embedded get-ups; --motions still replaces the command."""
    from stablemimic_jax.paths import DEFAULT_GETUP_MOTIONS, STAND_MOTION

    assert "stand" in Cfg.PRESETS
    moe, stand = Cfg.make_config("moe", "smoke"), Cfg.make_config("stand", "smoke")
    assert (stand.preset, stand.actor, stand.motions) == ("stand", "moe", (STAND_MOTION,))
    assert stand.getup_motions == DEFAULT_GETUP_MOTIONS and stand.env.reset.recovery_fraction == 0.5
    assert stand.env == moe.env and stand.ppo == moe.ppo
    assert Cfg.config_from_dict(json.loads(json.dumps(Cfg.config_to_dict(stand)))) == stand
    Cfg.validate_config(stand)
    build = lambda *a: cli.build_config(cli._parser().parse_args(["stand", "--preset", "smoke", *a]))  # noqa: E731
    assert build() == stand
    own = build("--motions", DEFAULT_GETUP_MOTIONS[0], "--set", "env.reset.recovery_fraction=0.3")
    assert own.motions == (DEFAULT_GETUP_MOTIONS[0],) and own.env.reset.recovery_fraction == 0.3


def test_num_envs_flag_sets_the_field():
    """``--num-envs`` replaces the size preset's ``ppo.num_envs`` (validated as any config);
    ``--set ppo.num_envs=...`` still comes after it."""
    build = lambda *a: cli.build_config(cli._parser().parse_args(["moe", "--preset", "smoke", *a]))  # noqa: E731
    assert build("--num-envs", "8").ppo.num_envs == 8
    assert build("--num-envs", "8", "--set", "ppo.num_envs=16").ppo.num_envs == 16
    assert build().ppo.num_envs == 32
    with pytest.raises(ValueError, match="divisible by ppo.minibatches"):
        build("--num-envs", "30")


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
        Cfg.make_config("nope")
    with pytest.raises(ValueError, match="unknown size preset"):
        Cfg.make_config("moe", "huge")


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
    mean, log_std, aux = tr.networks.actor_apply(params0, N.normalize(traj.obs, norm0["actor"], cfg.ppo.obs_clip))
    np.testing.assert_allclose(N.log_prob(mean, log_std, traj.actions), traj.log_prob, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(aux["gate_weights"][..., 0], traj.motion_weight, atol=1e-6)
    assert traj.obs.shape == (4, 4, 884) and traj.critic_obs.shape == (4, 4, 1428)
    assert traj.gate_target.shape == (4, 4, 2) and traj.bootstrap_value.shape == (4,)
    ts, metrics = tr.update(ts, traj)
    m = {k: float(v) for k, v in jax.device_get(metrics).items()}

    assert int(ts.iteration) == 1 and TR.env_steps_of(ts) == 2 * 16  # + the normalizer warm-up rollout
    changed = jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != b)), ts.params, params0))
    assert all(changed), "every parameter array should move after one adam step"
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(ts.params))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(ts.normalizer))
    nan_ok = {"episode/length", "episode/return"} | {f"gate/motion_weight_{n}" for n in R.REGIME_NAMES} | {
        "gate/motion_weight_target_recovery", "gate/motion_weight_target_motion",
        "episode/length_tracking", "episode/length_recovery"}  # NaN: no such sample
    for k, v in m.items():
        # per-regime reward terms are NaN for a regime with no sample in this tiny rollout
        assert np.isfinite(v) or k in nan_ok or (k.startswith("reward_") and not k.startswith("reward_tracking")), (k, v)
    assert abs(sum(m[f"regime/frac_{n}"] for n in R.REGIME_NAMES) - 1.0) < 1e-6
    assert cfg.ppo.lr_min <= m["ppo/lr"] <= cfg.ppo.lr_max
    assert float(ts.lr) == pytest.approx(float(ts.opt_state.hyperparams["learning_rate"]))
    assert m["loss/gate_ce"] > 0.0 and m["loss/entropy"] > 0.0


def test_resume_equals_straight_run(tiny, tmp_path):
    cfg, tr = tiny
    straight = T.train(dataclasses.replace(cfg, iterations=4), tmp_path / "a", trainer=tr, tensorboard=False)

    run = tmp_path / "b"
    half = T.train(dataclasses.replace(cfg, iterations=2), run, trainer=tr)
    assert int(half.iteration) == 2
    assert [p.name for p in C.complete_checkpoints(run)] == ["ckpt_00000002"]
    resumed = T.train(dataclasses.replace(cfg, iterations=4), run, resume=run, trainer=tr)

    a, b = _host(straight), _host(resumed)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    assert int(resumed.iteration) == 4 and TR.env_steps_of(resumed) == (4 + 1) * 16  # + warm-up

    # run folder: resolved config, csv of every logged iteration, TensorBoard events, checkpoints
    assert Cfg.config_from_dict(json.loads((run / "config.json").read_text())) == dataclasses.replace(cfg, iterations=4)
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    header = rows[0].split(",")
    assert header[:2] == ["iteration", "env_steps"] and "time/rollout_s" in header and "time/update_s" in header
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4"]
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    assert [p.name for p in C.complete_checkpoints(run)] == ["ckpt_00000002", "ckpt_00000004"]
    meta = json.loads((run / "checkpoints" / "ckpt_00000004.json").read_text())
    assert meta["iteration"] == 4 and meta["config"]["ppo"]["num_envs"] == 4

    # a process killed mid-save leaves an orbax tmp dir or a checkpoint without its sidecar:
    # both are ignored and the latest complete checkpoint is used
    ck = run / "checkpoints"
    (ck / "ckpt_00000006.orbax-checkpoint-tmp-1712345678").mkdir()
    (ck / "ckpt_00000005").mkdir()
    assert C.resolve_checkpoint(run).name == "ckpt_00000004"
    restored = _host(C.restore_checkpoint(run, tr.abstract_state()))
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(FileNotFoundError, match="incomplete"):
        C.resolve_checkpoint(ck / "ckpt_00000005")

    # only the newest `keep` complete checkpoints survive a save
    C.save_checkpoint(run, resumed, cfg, keep=1)
    assert [p.name for p in C.complete_checkpoints(run)] == ["ckpt_00000004"]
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
    kind, params, norm, tau = C.load_checkpoint_params(run)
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
    mean, _, aux = tr.networks.actor_apply(params, N.normalize(jnp.asarray(obs), norm["actor"], cfg.ppo.obs_clip))
    np.testing.assert_allclose(mean_onnx, np.asarray(mean), rtol=1e-5, atol=1e-5)  # float32 parity
    np.testing.assert_allclose(gate_onnx, np.asarray(aux["gate_weights"]), atol=1e-5)
    # a PPO run has one actor: asking for the world-model learner's online one is one error line
    with pytest.raises(C.CheckpointError, match="ppo run has one actor"):
        C.load_checkpoint_params(run, actor="online")
    assert export_cli.main([str(run), "--actor", "online", "--out", str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()


# ---------------------------------------------------------------------------------- run management: fast
def test_nonfinite_config_refused_before_compile(capsys, no_compile):
    assert cli.main(["moe", "--set", "ppo.entropy_coef=inf", *_motion_args()]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "ppo.entropy_coef must be a finite number, got inf" in err
    assert len(err.strip().splitlines()) == 1
    assert cli.main(["moe", "--set", "env.rewards.kernel.sigma_body_pos=nan"]) == 2
    assert "env.rewards.kernel.sigma_body_pos must be a finite number, got nan" in capsys.readouterr().err
    assert cli.main(["moe", "--set", "env.randomization.friction=0.3,inf"]) == 2
    assert "env.randomization.friction[1] must be a finite number" in capsys.readouterr().err
    # a config read back from JSON (a checkpoint sidecar / artifact) is validated the same way
    d = Cfg.config_to_dict(Cfg.make_config("moe", "smoke"))
    d["ppo"]["learning_rate"] = float("nan")
    with pytest.raises(ValueError, match="ppo.learning_rate must be a finite number"):
        Cfg.validate_config(Cfg.config_from_dict(json.loads(json.dumps(d))))
    with pytest.raises(ValueError, match="max_nonfinite must be >= 1"):
        Cfg.make_config("moe", "smoke", ["max_nonfinite=0"])


def test_nonfinite_guard_counts_in_a_row(capsys):
    g = RC.NonfiniteGuard(3)
    bad, good = {RC.GUARD_METRIC: 1.0}, {RC.GUARD_METRIC: 0.0}
    assert not g.observe(1, {})  # an update without the guard metric counts as fine
    assert not g.observe(2, bad) and not g.observe(3, bad)
    assert not g.observe(4, good)  # a good update resets the streak, not the total
    assert (g.in_row, g.total) == (0, 2)
    assert not g.observe(5, bad) and not g.observe(6, bad)
    assert g.observe(7, bad) and (g.in_row, g.total, g.first_in_row) == (3, 5, 5)
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 5 and all(line.startswith("warning: iteration ") for line in lines)
    assert "iteration 2: non-finite" in lines[0] and "(1 in a row, 1 in this run" in lines[0]
    assert "(3 in a row, 5 in this run" in lines[-1]
    assert "UPDATE SKIPPED" in RL.progress_line(7, 10, bad) and "SKIPPED" not in RL.progress_line(7, 10, good)


def test_rollout_metrics_count_the_recovery_ends_of_down_starts_apart():
    """``term/recovery_success_down`` / ``_timeout_down``: the recovery ends of episodes with gate
    target (0, 1) only; a recovered-like start (target (1, 0)) counts in ``term/recovery_success``
    alone. The progress line shows both."""
    from types import SimpleNamespace

    import jax.numpy as jnp

    from stablemimic_jax.envs.terminations import TERMINATION_CAUSES
    from stablemimic_jax.learning.common import rollout_metrics

    T, B = 2, 3
    z, zb = jnp.zeros((T, B)), jnp.zeros((T, B), bool)
    ok = zb.at[0, 0].set(True).at[0, 1].set(True).at[1, 2].set(True)  # three successes
    tmo = zb.at[1, 0].set(True).at[1, 1].set(True)                     # two timeouts
    target_rec = jnp.zeros((T, B)).at[:, 1].set(1.0).at[1, 0].set(1.0)  # env 1 throughout, env 0 at t=1
    gate_target = jnp.stack([1.0 - target_rec, target_rec], -1)
    term = {c: zb for c in TERMINATION_CAUSES} | {"recovery_success": ok, "recovery_timeout": tmo}
    info = dict(reward_task=z, episode_length=z, episode_return=z, failed=zb, tracking_failed=zb,
                recovery_failed=tmo, physics_overflow=jnp.zeros((T, B), jnp.int32), start_library=jnp.ones((T, B), jnp.int32),
                episode_tracking_return=z, termination=term, reward_terms={"tracking": z},
                assist_level=jnp.full((T, B), 0.5), assist_share=0.2 * target_rec)
    traj = SimpleNamespace(rewards=z, values=z, dones=(ok | tmo).astype(jnp.float32), regime=jnp.ones((T, B), jnp.int32),
                           motion_weight=z, gate_target=gate_target, info=info)
    m = {k: float(v) for k, v in rollout_metrics(traj, "mlp").items()}
    assert (m["term/recovery_success"], m["term/recovery_timeout"]) == (3.0, 2.0)
    assert (m["term/recovery_success_down"], m["term/recovery_timeout_down"]) == (1.0, 2.0)
    assert "rec ok/timeout 3/2 (down 1/2)" in RL.progress_line(1, 10, m)
    # the assist curriculum's metrics: the mean level, the force share on down recovery steps
    assert m["assist/level"] == 0.5 and abs(m["assist/share_down"] - 0.2) < 1e-6
    assert "(down 1/2) assist 0.50" in RL.progress_line(1, 10, m)
    assert "assist" not in RL.progress_line(1, 10, {**m, "assist/level": 0.0})  # off: not shown


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_stop_signals_first_requests_a_stop_second_kills(sig):
    code = (f"import os, signal, time\n"
            f"from stablemimic_jax.runs.runctl import Interrupted, StopSignals\n"
            f"with StopSignals() as s:\n"
            f"    os.kill(os.getpid(), signal.{sig}); time.sleep(0.3)\n"
            f"    print('requested', s.signum, Interrupted(s.signum, 1).exit_code, flush=True)\n"
            f"    os.kill(os.getpid(), signal.{sig}); time.sleep(10)\n"
            f"    print('survived', flush=True)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")]))
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    num = int(getattr(signal, sig))
    assert res.stdout.split() == ["requested", str(num), str(128 + num)], res.stdout + res.stderr
    assert res.returncode == -num  # the second one: the OS default, at once
    assert f"{sig}: finishing this iteration" in res.stderr


def _fake_state(big: int = 300_000):
    """A TrainingState of plain arrays (no env), one leaf larger than a small test part."""
    from stablemimic_jax.envs.sampler import SamplerState
    r = np.random.default_rng(0)
    return TR.TrainingState(
        params={"a": jnp.asarray(r.normal(size=(big,)), jnp.float32), "b": jnp.asarray(r.normal(size=(3, 5)), jnp.float32)},
        opt_state={"count": jnp.asarray(7, jnp.int32), "mu": jnp.asarray(r.normal(size=(1000,)), jnp.float32)},
        normalizer={"mean": jnp.zeros(4), "std": jnp.ones(4)},
        sampler=SamplerState(cmd_failure=jnp.full(6, 0.5), get_failure=jnp.zeros(2)),
        env_state={"qpos": jnp.ones((4, 30))}, lr=jnp.asarray(1e-3, jnp.float32),
        iteration=jnp.asarray(5, jnp.int32), env_steps=jnp.asarray([0, 80], jnp.int32),
        rng=jnp.asarray([1, 2], jnp.uint32))


def test_artifact_parts_manifest_and_atomic_swap(tmp_path, monkeypatch):
    cfg = Cfg.make_config("moe", "smoke")
    ts = _fake_state()
    limit = 512 * 1024  # the 1.2 MB leaf must be split over three parts
    art = A.save_artifact(tmp_path, ts, cfg, part_limit=limit)
    assert art == (tmp_path / "artifact").resolve()
    manifest = json.loads((art / "manifest.json").read_text())
    assert manifest["iteration"] == 5 and manifest["env_steps"] == 80 and manifest["omitted"] == ["env_state"]
    assert Cfg.config_from_dict(manifest["config"]) == cfg and A.artifact_config(tmp_path) == cfg
    files = sorted(p.name for p in art.iterdir())
    assert files == ["manifest.json"] + [f"part_{k:03d}.npz" for k in range(len(manifest["parts"]))]
    assert len(manifest["parts"]) >= 3
    for pm in manifest["parts"]:
        assert (art / pm["file"]).stat().st_size == pm["bytes"] <= limit
        assert A.sha256_file(art / pm["file"]) == pm["sha256"]
    rec = {r["path"]: r for r in manifest["leaves"]}
    assert not any(p.startswith(".env_state") for p in rec)
    assert len(rec[".params['a']"]["chunks"]) >= 3 and rec[".params['a']"]["shape"] == [300_000]
    assert rec[".rng"]["dtype"] == "<u4" and rec[".iteration"]["shape"] == []
    _, arrays = A.read_artifact(art)
    want = dict(zip(C.leaf_paths(ts.replace(env_state=None)), jax.tree.leaves(ts.replace(env_state=None))))
    assert sorted(arrays) == sorted(want)
    for k, x in want.items():
        np.testing.assert_array_equal(arrays[k], np.asarray(x), err_msg=k)
        assert arrays[k].dtype == np.asarray(x).dtype

    # the previous artifact survives a failed write, and no tmp folder is left behind
    ts2 = ts.replace(iteration=jnp.asarray(6, jnp.int32))
    real_savez, calls = np.savez, []

    def failing(f, **arrays):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real_savez(f, **arrays)
    monkeypatch.setattr(np, "savez", failing)
    with pytest.raises(OSError, match="No space"):
        A.save_artifact(tmp_path, ts2, cfg, part_limit=limit)
    monkeypatch.setattr(np, "savez", real_savez)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["artifact"]
    assert A.read_artifact(tmp_path)[0]["iteration"] == 5
    A.save_artifact(tmp_path, ts2, cfg, part_limit=limit)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["artifact"]
    assert A.read_artifact(tmp_path)[0]["iteration"] == 6
    # a crash between the two renames of the swap: the complete hidden folder is found
    os.rename(tmp_path / "artifact", tmp_path / ".artifact.old-1-abcd")
    assert A.find_artifact(tmp_path) == tmp_path / ".artifact.old-1-abcd"
    os.rename(tmp_path / ".artifact.old-1-abcd", tmp_path / "artifact")

    # damaged parts are refused, naming the file
    part = art / "part_001.npz"
    data = part.read_bytes()
    part.write_bytes(data[:1000] + bytes([data[1000] ^ 0xFF]) + data[1001:])
    with pytest.raises(C.CheckpointError, match=r"part_001\.npz: sha256 differs"):
        A.read_artifact(art)
    part.write_bytes(data[: len(data) // 2])
    with pytest.raises(C.CheckpointError, match=r"part_001\.npz: .* bytes, the manifest says"):
        A.read_artifact(art)
    part.write_bytes(data)

    # nothing non-finite is ever written
    nan_ts = ts.replace(normalizer={"mean": jnp.full(4, jnp.nan), "std": jnp.ones(4)})
    with pytest.raises(C.NonFiniteStateError, match="normalizer"):
        A.save_artifact(tmp_path / "nan", nan_ts, cfg)
    with pytest.raises(C.NonFiniteStateError, match="normalizer"):
        C.save_checkpoint(tmp_path / "nan", nan_ts, cfg)
    assert not (tmp_path / "nan").exists()
    assert C.nonfinite_fields(ts.replace(opt_state={"count": jnp.asarray(1), "mu": jnp.full(3, jnp.inf)})) == ["opt_state"]


def test_atomic_write_error_names_the_target(tmp_path, monkeypatch):
    import builtins
    real_open = builtins.open

    def deny(path, *a, **k):
        if Path(path).name.startswith(".config.json.tmp"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *a, **k)
    monkeypatch.setattr(builtins, "open", deny)
    with pytest.raises(PermissionError) as info:
        C.atomic_write_text(tmp_path / "config.json", "{}")
    msg = str(info.value)
    assert f"cannot write {tmp_path / 'config.json'}" in msg and ".tmp" not in msg
    assert not list(tmp_path.iterdir())


def test_unwritable_out_is_an_error_naming_it(tmp_path, capsys, no_compile):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    out = not_a_dir / "run"
    assert cli.main(["moe", "--preset", "smoke", *_motion_args(), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --out {out}: cannot write there") and ".write-test" not in err


def test_run_logger_truncates_on_resume_and_widens_header(tmp_path):
    def row(i):
        return {"a": float(i)}
    lg = RL.RunLogger(tmp_path, 10, tensorboard=True, stream=open(os.devnull, "w"))
    for i in range(1, 6):
        lg.log(i, 16 * i, row(i))
    lg.close()
    lg = RL.RunLogger(tmp_path, 10, tensorboard=True, stream=open(os.devnull, "w"), start_iteration=3)
    assert lg.dropped_rows == 2
    lg.log(4, 64, {"a": 4.5, "new/key": 1.0})  # a metric that appears later widens the header
    lg.close()
    text = (tmp_path / "metrics.csv").read_text().splitlines()
    assert text[0] == "iteration,env_steps,a,new/key"
    assert [r.split(",")[0] for r in text[1:]] == ["1", "2", "3", "4"]
    assert text[1] == "1,16,1,"
    assert text[4] == "4,64,4.5,1"
    # TensorBoard: the resumed writer starts with purge_step = 4 (hides the old steps >= 4)
    files = list((tmp_path / "tb").iterdir())
    assert len(files) == 2  # two writers in the same second do not share (overwrite) a file
    starts = sorted([e.step for e in _tb_events(f) if e.HasField("session_log")] for f in files)
    assert starts == [[], [4]]


def _tb_events(path: Path):
    from tensorboardX.proto import event_pb2
    data, pos, out = path.read_bytes(), 0, []
    while pos < len(data):
        (n,) = struct.unpack("<Q", data[pos:pos + 8])
        ev = event_pb2.Event()
        ev.ParseFromString(data[pos + 12:pos + 12 + n])
        out.append(ev)
        pos += 12 + n + 4
    return out


def test_plot_training_keeps_the_last_row_of_an_iteration(tmp_path):
    from experiments import plot_training
    (tmp_path / "metrics.csv").write_text("iteration,env_steps,x\n1,16,1\n2,32,2\n3,48,3\n2,32,20\n3,48,30\n4,64,4\n")
    m = plot_training.read_metrics(tmp_path)
    assert m["iteration"] == [1.0, 2.0, 3.0, 4.0] and m["x"] == [1.0, 20.0, 30.0, 4.0]


# ---------------------------------------------------------------------------------- run management: compiled
def _assert_equal_trees(a, b):
    fa, fb = jax.tree_util.tree_flatten_with_path(_host(a))[0], jax.tree.leaves(_host(b))
    assert len(fa) == len(fb)
    for (path, x), y in zip(fa, fb):
        np.testing.assert_array_equal(y, x, err_msg=jax.tree_util.keystr(path))


def _stored(ts):
    return {k: getattr(ts, k) for k in ("params", "opt_state", "normalizer", "sampler", "lr", "iteration",
                                        "env_steps", "rng")}


def test_artifact_resume_matches_checkpoint_resume(tiny, tmp_path):
    cfg, tr = tiny
    run = tmp_path / "run"
    T.train(dataclasses.replace(cfg, iterations=2), run, trainer=tr, tensorboard=False)
    art = run / "artifact"
    manifest = json.loads((art / "manifest.json").read_text())
    assert manifest["iteration"] == 2
    # the paper's networks: 2.19 M params + adam mu/nu (+ normalizer, sampler) ~ 27 MB in 2 parts
    sizes = [pm["bytes"] for pm in manifest["parts"]]
    assert len(sizes) == 2 and max(sizes) <= 16 * 2**20 and 25e6 < sum(sizes) < 30e6, sizes

    ck = C.restore_checkpoint(run, tr.abstract_state())
    a = A.restore_artifact(art, tr)
    _assert_equal_trees(_stored(ck), _stored(a))
    assert jax.tree.structure(a.env_state) == jax.tree.structure(ck.env_state)
    assert not np.array_equal(np.asarray(a.env_state.obs), np.asarray(ck.env_state.obs))  # re-reset
    _assert_equal_trees(A.restore_artifact(art, tr).env_state, a.env_state)  # ... deterministically

    # with the checkpoint's env states put back, the next update is the same, bit for bit
    a = a.replace(env_state=C.restore_checkpoint(run, tr.abstract_state()).env_state)
    ts_ck, m_ck = tr.update(*tr.rollout(ck))
    ts_a, m_a = tr.update(*tr.rollout(a))
    _assert_equal_trees(ts_ck, ts_a)
    _assert_equal_trees(m_ck, m_a)

    # a shipped policy folder (artifact/, no checkpoints/): deployable params, CLI config, resume
    pol = tmp_path / "policies" / "moe_tiny"
    shutil.copytree(art, pol / "artifact")
    kind, params, norm, tau = C.load_checkpoint_params(pol)
    _assert_equal_trees(C.restore_checkpoint(run, tr.abstract_state()).params, params)
    _assert_equal_trees(C.restore_checkpoint(run, tr.abstract_state()).normalizer, norm)
    assert (kind, tau) == ("moe", cfg.ppo.gate_tau)
    args = cli._parser().parse_args(["--resume", str(pol), "--iterations", "3"])
    assert cli.build_config(args) == dataclasses.replace(cfg, iterations=3)
    assert C.run_folder_of(pol / "artifact") == pol.resolve() and C.run_folder_of(pol) == pol.resolve()
    done = T.train(dataclasses.replace(cfg, iterations=3), pol, resume=pol, trainer=tr, tensorboard=False)
    assert int(done.iteration) == 3 and TR.env_steps_of(done) == (3 + 1) * 16  # + warm-up
    assert [p.name for p in C.complete_checkpoints(pol)] == ["ckpt_00000003"]
    assert json.loads((pol / "artifact" / "manifest.json").read_text())["iteration"] == 3
    assert [r.split(",")[0] for r in (pol / "metrics.csv").read_text().splitlines()[1:]] == ["3"]


def test_healing_checkpoint_truncation_and_horizon(tiny, tmp_path, capsys):
    cfg, tr = tiny
    run = tmp_path / "run"
    c3 = dataclasses.replace(cfg, iterations=3, checkpoint_every=1)
    T.train(c3, run, trainer=tr)
    ck1, ck2, ck3 = C.complete_checkpoints(run)
    good2 = _host(C.restore_checkpoint(ck2, tr.abstract_state()))

    # truncate the biggest data file of the newest checkpoint
    big = max((p for p in ck3.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    big.write_bytes(big.read_bytes()[: big.stat().st_size // 2])
    capsys.readouterr()
    ts = C.restore_checkpoint(run, tr.abstract_state())
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {ck3}: cannot restore (") and err[0].endswith(f"); using {ck2}")
    _assert_equal_trees(good2, ts)
    kind, params, norm, _ = C.load_checkpoint_params(run)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {ck3}: cannot restore")
    _assert_equal_trees(good2.params, params)
    with pytest.raises(C.CheckpointError, match=re.escape(f"{ck3}: cannot restore")):
        C.restore_checkpoint(ck3, tr.abstract_state())  # an explicit checkpoint does not fall back

    # resume: from ckpt 2; metrics.csv row 3 of the first run is dropped, iteration 3 logged again
    out = capsys.readouterr()
    T.train(c3, run, resume=run, trainer=tr)
    out = capsys.readouterr()
    assert f"resumed from {ck2} at iteration 2" in out.out and "dropped 1 row(s)" in out.out
    assert [r.split(",")[0] for r in (run / "metrics.csv").read_text().splitlines()[1:]] == ["1", "2", "3"]
    assert C.resolve_checkpoint(run) == ck3 and int(C.restore_checkpoint(ck3, tr.abstract_state()).iteration) == 3  # healed: rewritten
    starts = sorted([e.step for e in _tb_events(f) if e.HasField("session_log")] for f in (run / "tb").iterdir())
    assert starts == [[], [3]]

    # a horizon below the run's iteration: one error line, status 2, config.json untouched
    config_before = (run / "config.json").read_bytes()
    stamp = (run / "config.json").stat().st_mtime_ns
    assert cli.main(["--resume", str(run), "--iterations", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --iterations 2 is below the run's current iteration 3") and err.count("\n") == 1
    with pytest.raises(T.ResumeError, match="below the run's current iteration 3"):
        T.train(dataclasses.replace(cfg, iterations=2), run, resume=run, trainer=tr)
    assert (run / "config.json").read_bytes() == config_before and (run / "config.json").stat().st_mtime_ns == stamp
    # a fresh run must not write over this one
    with pytest.raises(T.ResumeError, match="already holds a run"):
        T.train(c3, run, trainer=tr)
    assert (run / "config.json").stat().st_mtime_ns == stamp


class _Patched:
    """A stand-in for a trainer's compiled function (the loop reads name / _exe / compile_s / waited_s)."""

    def __init__(self, real, fn):
        self.real, self.fn, self.name = real, fn, real.name

    _exe = property(lambda self: self.real._exe)
    compile_s = property(lambda self: self.real.compile_s)
    waited_s = property(lambda self: self.real.waited_s)

    def __call__(self, *args):
        return self.fn(*args)


def test_nonfinite_updates_stop_the_run(tiny, tmp_path, monkeypatch, capsys):
    cfg, tr = tiny
    real = tr.update
    calls = []

    def skipping(ts, traj):
        """The guarded update's contract: 2 real updates, then non-finite ones, skipped (state
        unchanged, iteration not counted) and flagged with guard/nonfinite_update = 1."""
        calls.append(1)
        if len(calls) <= 2:
            return real(ts, traj)
        return ts, {RC.GUARD_METRIC: jnp.float32(1.0)}
    monkeypatch.setattr(tr, "update", _Patched(real, skipping))
    run = tmp_path / "run"
    with pytest.raises(RC.TrainingError, match=r"3 updates in a row were non-finite and skipped \(iterations 3-3"):
        T.train(dataclasses.replace(cfg, iterations=6, checkpoint_every=1), run, trainer=tr, tensorboard=False)
    out = capsys.readouterr().out
    assert out.count("warning: iteration 3: non-finite") == 3 and "(3 in a row, 3 in this run" in out
    assert [p.name for p in C.complete_checkpoints(run)] == ["ckpt_00000001", "ckpt_00000002"]
    rows = _csv_rows(run)
    assert [r["iteration"] for r in rows] == ["1", "2", "3"]  # the stopping skip has its row
    assert [r[RC.GUARD_METRIC] for r in rows] == ["0", "0", "1"]

    # an update without the guard that leaves NaN params: stopped at once, nothing saved; CLI status 1
    def poisoned(ts, traj):
        ts, m = real(ts, traj)
        return ts.replace(params=jax.tree.map(lambda x: x * jnp.nan, ts.params)), m
    monkeypatch.setattr(tr, "update", _Patched(real, poisoned))
    monkeypatch.setattr(TR, "Trainer", lambda c: tr)
    assert cli.main(["--resume", str(run), "--no-tensorboard"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: the update of iteration 3 left non-finite values in params")
    assert "nothing saved" in err[0] and "ckpt_00000002" in err[0]
    assert [p.name for p in C.complete_checkpoints(run)] == ["ckpt_00000001", "ckpt_00000002"]
    for ck in C.complete_checkpoints(run):
        assert C.nonfinite_fields(C.restore_checkpoint(ck, tr.abstract_state())) == []
    assert C.nonfinite_fields(A.restore_artifact(run, tr)) == []


@pytest.mark.slow  # the CLI in a subprocess: its own build and trace (the compiles come from the cache)
def test_sigint_finishes_the_iteration_saves_and_resumes(tiny, tmp_path, monkeypatch, capsys):
    """The CLI in a subprocess (it inherits the session's compilation cache, so after the tests
    above it loads the session trainer's programs; run alone, it compiles them, ~3 min on 2 cores):
    SIGINT after iteration 1 is logged -> status 130, a resumable checkpoint + artifact. The resume
    to the end runs the CLI in-process on the session's compiled trainer (same shapes); metrics.csv
    ends as 1..N."""
    cfg, tr = tiny
    n = 40
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "src"), str(REPO), os.environ.get("PYTHONPATH", "")]),
               PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "experiments.train", "moe", "--preset", "smoke", "--num-envs", "4",
           "--iterations", str(n), "--out", str(run), "--no-tensorboard", *_motion_args(),
           "--set", *TINY[1:], "clip_frames=300"]
    with open(tmp_path / "stderr.txt", "w") as errf:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=errf, text=True)
        lines = []
        try:
            for line in proc.stdout:
                lines.append(line)
                if line.startswith(f"it {1:>{len(str(n))}}/{n}"):
                    proc.send_signal(signal.SIGINT)
                    break
            lines += proc.stdout.readlines()
            rc = proc.wait(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
    out, err = "".join(lines), (tmp_path / "stderr.txt").read_text()
    assert rc == 130, out + err
    assert "SIGINT: finishing this iteration" in err and "Traceback" not in err
    ckpts = C.complete_checkpoints(run)
    assert len(ckpts) == 1
    k = int(ckpts[0].name.split("_")[1])
    assert 1 <= k < n, out
    assert f"stopped by SIGINT at iteration {k}" in out and f"--resume {run}" in out
    assert json.loads((run / "artifact" / "manifest.json").read_text())["iteration"] == k
    assert [int(r.split(",")[0]) for r in (run / "metrics.csv").read_text().splitlines()[1:]] == list(range(1, k + 1))

    saved = C.checkpoint_config(run)
    assert dataclasses.replace(saved, iterations=cfg.iterations) == cfg  # the session trainer fits
    monkeypatch.setattr(TR, "Trainer", lambda c: tr)
    capsys.readouterr()
    assert cli.main(["--resume", str(run), "--no-tensorboard"]) == 0
    assert f"resumed from {ckpts[0]} at iteration {k}" in capsys.readouterr().out
    its = [int(r.split(",")[0]) for r in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert its == list(range(1, n + 1))
    assert C.resolve_checkpoint(run).name == f"ckpt_{n:08d}"


def test_published_policy_folder(tiny, tmp_path):
    """A run -> `publish_policy` -> the repo's policy-folder layout (every file <= 16 MiB): the
    ONNX the evaluator finds in the folder is the artifact's actor, and the folder resumes."""
    pytest.importorskip("onnxruntime")
    from experiments import publish_policy
    from stablemimic_jax.evaluation import runner as ev
    from stablemimic_jax.runs.checkpoint import resume_source

    cfg, tr = tiny
    run = tmp_path / "run"
    T.train(dataclasses.replace(cfg, iterations=1), run, trainer=tr, tensorboard=False)
    pol = tmp_path / "policies" / "moe_test"
    assert publish_policy.main([str(run), "--out", str(pol), "--device", "CPU"]) == 0
    assert sorted(p.name for p in pol.iterdir()) == ["README.md", "artifact", "chunks.json", "config.json",
                                                     "metrics.csv", "policy.json", "policy.onnx"]
    assert all(f.stat().st_size <= 16 * 2**20 for f in pol.rglob("*") if f.is_file())
    assert "| iterations | 1 " in (pol / "README.md").read_text()
    assert resume_source(pol).kind == "artifact" and resume_source(pol).iteration == 1
    onnx = ev.load_policy(pol)
    kind, params, norm, tau = C.load_checkpoint_params(pol)
    jp = ev.JaxPolicy(kind, params, norm, gate_tau=tau, obs_clip=cfg.ppo.obs_clip, action_clip=cfg.env.action_clip)
    obs = np.random.default_rng(0).normal(size=(3, 4, 221)).astype(np.float32)
    obs[:, :, 64:128] = 0.0
    obs = obs.reshape(3, 884)
    np.testing.assert_allclose(onnx(obs)[0], jp(obs)[0], atol=1e-4, rtol=1e-5)
    # republishing swaps the folder whole and drops the stale eval/ tables
    (pol / "eval").mkdir()
    assert publish_policy.main([str(run), "--out", str(pol), "--device", "CPU"]) == 0
    assert not (pol / "eval").exists() and (pol / "policy.onnx").is_file()
    assert publish_policy.main([str(tmp_path / "nothing"), "--out", str(pol)]) == 2


def test_published_readme_names_the_command_that_made_the_run():
    """`publish_policy.made_by`: preset, learner and every field off the preset's defaults as
    ``--set``; those overrides rebuild the run's config exactly."""
    from experiments.publish_policy import made_by
    sets = ["ppo.reference_skip=true", "wm.policy_lr=0.0012", "env.reset.getup_start_last_s=1.5",
            "wm.model_error_floors=0.003,0.005,0.003,0.02,0.05,0.05", "checkpoint_every=0"]
    d = Cfg.config_to_dict(Cfg.make_config("tracking_only", overrides=sets))
    d["learner"] = "wm"
    line = made_by(d)
    assert line.startswith("python -m experiments.train tracking_only --learner wm ")
    got = line.split("--set ", 1)[1].split()
    assert sorted(got) == sorted(sets)
    rebuilt = Cfg.config_to_dict(Cfg.make_config("tracking_only", overrides=got))
    drop = lambda x: {k: v for k, v in x.items() if k not in ("run_id", "learner")}
    assert drop(rebuilt) == drop(d)
    assert "--set" not in made_by(Cfg.config_to_dict(Cfg.make_config("moe")))


# ---------------------------------------------------------------------------------- chunks
def test_artifact_keeps_the_assist_levels_only_with_the_curriculum_on(tiny, tmp_path):
    """The envs' assist-curriculum levels (`G1Env._assist_level`) outlive an artifact resume, which
    re-resets the env states (level 1): the artifact keeps them when ``env.regime.assist_weight``
    > 0, and holds no env-state leaf otherwise."""
    cfg, tr = tiny
    ts = tr.init(warmup=False)
    levels = jnp.linspace(0.1, 0.9, ts.env_state.assist.shape[0])
    ts = ts.replace(env_state=ts.env_state.replace(assist=levels))
    on = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, regime=dataclasses.replace(
        cfg.env.regime, assist_weight=0.5)))
    for c, name, want in ((on, "on", levels), (cfg, "off", None)):
        art = A.save_artifact(tmp_path / name, ts, c)
        paths = [r["path"] for r in json.loads((art / "manifest.json").read_text())["leaves"]]
        assert (A.ASSIST_LEAF in paths) == (want is not None)
        assert not [q for q in paths if q.startswith(".env_state") and q != A.ASSIST_LEAF]
        got = np.asarray(A.restore_artifact(art, tr).env_state.assist)
        fresh = np.asarray(tr.init(warmup=False).env_state.assist)
        np.testing.assert_allclose(got, np.asarray(want) if want is not None else fresh, rtol=1e-6)


def test_artifact_clock_writes_between_checkpoints(tiny, tmp_path, capsys):
    """--artifact-minutes: the compact artifact follows the clock, not only the checkpoints."""
    cfg, tr = tiny
    run = tmp_path / "run"
    T.train(dataclasses.replace(cfg, iterations=2), run, trainer=tr, tensorboard=False, artifact_minutes=1e-9)
    out = capsys.readouterr().out
    assert re.search(r"^artifact at iteration 1 \(.*\): written in [\d.]+s$", out, re.M), out
    assert C.complete_checkpoints(run)[-1].name == "ckpt_00000002"  # checkpoint_every=0: only the end
    assert [p.name for p in C.complete_checkpoints(run)] == ["ckpt_00000002"]
    assert json.loads((run / "artifact" / "manifest.json").read_text())["iteration"] == 2
    # without the clock, no artifact between checkpoints
    T.train(dataclasses.replace(cfg, iterations=2), tmp_path / "run2", trainer=tr, tensorboard=False)
    assert "artifact at iteration" not in capsys.readouterr().out


def test_chunk_start_poll_collect_then_resume_bit_identical(tiny, tmp_path, capsys, monkeypatch):
    """The chunk runner: a detached `train` from frozen code, polled, collected into <= 8 files of
    <= 16 MiB; the collected folder resumes exactly like the run's own artifact. The chunk's
    `<home>/jax_cache` is the session's compilation cache (conftest), so its `train` loads the
    session trainer's programs instead of compiling them, and the test checks that it does."""
    from experiments import chunk

    cfg, tr = tiny
    home = tmp_path / "home"
    # the session trainer's programs in the cache first (already compiled by the tests above)
    tr.update(*tr.rollout(tr.init()))
    home.mkdir()
    (home / "jax_cache").symlink_to(os.environ["JAX_COMPILATION_CACHE_DIR"], target_is_directory=True)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")  # the chunk finds it only through its --compile-cache
    monkeypatch.setenv("JAX_LOG_COMPILES", "1")  # jax then logs every persistent-cache hit
    run = home / "runs" / "tiny"
    args = ["moe", "--preset", "smoke", "--iterations", "2", "--out", str(run), "--no-tensorboard",
            "--set", *TINY, "clip_frames=300", "checkpoint_every=0", *_motion_args()]
    job = chunk.start(home, minutes=30, artifact_minutes=2, train_args=args)
    assert Path(job["code"]).parent == home and (Path(job["code"]) / ".frozen").is_file()
    assert os.getsid(job["pid"]) != os.getsid(0)  # its own process session: detached from ours
    with pytest.raises(chunk.ChunkError, match="already running"):
        chunk.start(home, minutes=30, artifact_minutes=2, train_args=args)
    assert chunk.poll(home, 900) == 0
    out = capsys.readouterr().out
    assert "chunk finished (exit 0)" in out and "last progress: it 2/2" in out, out
    assert "newest artifact: iteration 2" in out
    log = (home / "train_log.txt").read_text()
    assert "--compile-cache" in log and "saved " in log
    # the chunk's `train` loaded the rollout and the update from <home>/jax_cache
    hits = set(re.findall(r"Persistent compilation cache hit for '([^']+)'", log))
    assert {"jit__rollout_fn", "jit__update_fn"} <= hits, sorted(hits)

    dest = tmp_path / "collected"
    files = chunk.collect(home, dest)
    names = sorted(str(p.relative_to(dest)) for p in files)
    assert len(files) <= 8 and all(p.stat().st_size <= 16 * 2**20 for p in files)
    assert {"artifact/manifest.json", "metrics.csv", "config.json", "train_log_tail.txt", "chunk.json"} <= set(names)
    info = json.loads((dest / "chunk.json").read_text())
    assert (info["iteration_from"], info["iteration_to"]) == (0, 2) and info["env_steps_to"] == 3 * 16

    # resume from the collected folder == resume from the original run's artifact, bit for bit
    assert C.resume_source(dest).kind == "artifact" and C.resume_source(dest).iteration == 2
    a, b = A.restore_artifact(run / "artifact", tr), A.restore_artifact(dest, tr)
    ts_a, m_a = tr.update(*tr.rollout(a))
    ts_b, m_b = tr.update(*tr.rollout(b))
    _assert_equal_trees(ts_a, ts_b)
    _assert_equal_trees(m_a, m_b)
    # and through the CLI's config path into a fresh run folder
    parsed = cli._parser().parse_args(["--resume", str(dest), "--iterations", "3", "--out", str(tmp_path / "fresh")])
    resumed = cli.build_config(parsed)
    assert resumed.ppo == cfg.ppo and resumed.iterations == 3
    done = T.train(dataclasses.replace(cfg, iterations=3), tmp_path / "fresh", resume=dest, trainer=tr,
                   tensorboard=False)
    _assert_equal_trees(_stored(done), _stored(ts_b))


def test_chunk_continues_the_newest_readable_source(tiny, tmp_path, monkeypatch):
    """Without train args a chunk continues the newest of this machine's run, the policy folder and
    ../shared/runs (whose config the code must read); with none, a fresh run on the 14 clips."""
    from experiments import chunk

    cfg, tr = tiny
    run = tmp_path / "run"
    T.train(dataclasses.replace(cfg, iterations=1), run, trainer=tr, tensorboard=False)
    policy, shared, home = tmp_path / "policies" / "moe_lafan", tmp_path / "shared_runs", tmp_path / "home"
    shutil.copytree(run / "artifact", policy / "artifact")

    def copy_with(dst: Path, iteration: int, **cfg_edit):
        shutil.copytree(run / "artifact", dst / "artifact")
        man = json.loads((dst / "artifact" / "manifest.json").read_text())
        man["iteration"] = iteration
        man["config"].update(cfg_edit)
        (dst / "artifact" / "manifest.json").write_text(json.dumps(man))

    copy_with(shared / "newer", 7)
    copy_with(shared / "newest_but_foreign", 9, no_such_field=1)  # not this code's config
    found = chunk.resume_candidates(home, policy, shared)
    assert [(it, p.name) for it, p in found] == [(7, "newer"), (1, "moe_lafan")]
    monkeypatch.setattr(chunk, "POLICY_DIR", policy)
    monkeypatch.setattr(chunk, "SHARED_RUNS", shared)
    assert chunk.default_train_args(home) == ["--resume", str((shared / "newer").resolve()),
                                              "--out", str(home / "runs" / "moe_lafan")]
    # an explicit source names the run folder; that folder itself (a second chunk) resumes in place
    assert chunk.default_train_args(home, policy) == ["--resume", str(policy.resolve()),
                                                      "--out", str(home / "runs" / "moe_lafan")]
    assert chunk.default_train_args(home, shared / "newer" / "artifact")[-1] == str(home / "runs" / "newer")
    (home / "runs" / "newer").mkdir(parents=True)
    assert chunk.default_train_args(home, home / "runs" / "newer") == ["--resume", str(home / "runs" / "newer")]
    monkeypatch.setattr(chunk, "SHARED_RUNS", tmp_path / "none")
    monkeypatch.setattr(chunk, "POLICY_DIR", tmp_path / "none")
    if LAFAN.is_dir():
        monkeypatch.setenv("STABLEMIMIC_LAFAN_DIR", str(LAFAN))
        fresh = chunk.default_train_args(home)
        assert fresh[0] == "moe" and len(fresh[fresh.index("--motions") + 1:fresh.index("--getup-motions")]) == 8
    monkeypatch.setenv("STABLEMIMIC_LAFAN_DIR", str(tmp_path / "nothing"))
    with pytest.raises(chunk.ChunkError, match="expected the 8 dance and 6 get-up"):
        chunk.default_train_args(home)


def test_publish_merges_chunks_into_one_curve(tiny, tmp_path):
    """Two chunks of one run published in turn: one continuous metrics.csv, one chunk row each, the
    newest artifact only; a chunk from iteration 0 starts the table again."""
    pytest.importorskip("onnx")
    from experiments import publish_policy

    cfg, tr = tiny
    run = tmp_path / "run"
    T.train(dataclasses.replace(cfg, iterations=1), run, trainer=tr, tensorboard=False)

    def as_chunk(src_run: Path, dst: Path, frm: int, to: int, device: str) -> Path:
        shutil.copytree(src_run / "artifact", dst / "artifact")
        shutil.copy(src_run / "metrics.csv", dst / "metrics.csv")
        (dst / "chunk.json").write_text(json.dumps({"date": "2026-12-17", "device": device, "wall_minutes": 1.5,
                                                    "iteration_from": frm, "iteration_to": to,
                                                    "env_steps_to": 0}))
        return dst

    pol = tmp_path / "policies" / "moe_lafan"
    assert publish_policy.main([str(as_chunk(run, tmp_path / "c1", 0, 1, "GPU-A")), "--out", str(pol)]) == 0
    run2 = tmp_path / "run2"
    T.train(dataclasses.replace(cfg, iterations=2), run2, resume=pol, trainer=tr, tensorboard=False)
    assert [r.split(",")[0] for r in (run2 / "metrics.csv").read_text().splitlines()[1:]] == ["2"]
    c2 = as_chunk(run2, tmp_path / "c2", 1, 2, "GPU-B")
    man = json.loads((c2 / "artifact" / "manifest.json").read_text())  # chunk 2 as a second stage
    assert man["config"]["ppo"]["normalizer_from"] == "all"
    man["config"]["ppo"]["normalizer_from"] = "command"
    (c2 / "artifact" / "manifest.json").write_text(json.dumps(man))
    # the first stage's config as written before the field existed: the resume gave it the default
    old = json.loads((pol / "config.json").read_text())
    del old["ppo"]["normalizer_from"]
    (pol / "config.json").write_text(json.dumps(old))
    assert publish_policy.main([str(c2), "--out", str(pol)]) == 0
    rows = (pol / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]
    assert rows[1] == (run / "metrics.csv").read_text().splitlines()[1]
    chunks = json.loads((pol / "chunks.json").read_text())
    assert [(c["iteration_from"], c["iteration_to"], c["device"]) for c in chunks] == [(0, 1, "GPU-A"), (1, 2, "GPU-B")]
    assert chunks[1]["env_steps_to"] == TR.env_steps_of(C.restore_checkpoint(run2, tr.abstract_state()))
    readme = (pol / "README.md").read_text()
    assert "| 1 | 2026-12-17 | GPU-A | 1.5 | 0 -> 1 |" in readme and "| 2 | 2026-12-17 | GPU-B | 1.5 | 1 -> 2 |" in readme
    # the stage's changed setting: in its chunk row, and as its own resume line under the first chunk's command
    assert "changed" not in chunks[0] and chunks[1]["changed"] == {"ppo.normalizer_from": ["all", "command"]}
    made = readme[readme.index("# made by"):readme.index("# continue")]
    first_cmd, resumed = made.split("# chunk 2 (from iteration 1) resumed with:")
    assert "normalizer_from" not in first_cmd and "--set ppo.normalizer_from=command" in resumed, made
    assert json.loads((pol / "artifact" / "manifest.json").read_text())["iteration"] == 2
    assert len([p for p in pol.iterdir() if p.name.startswith("artifact")]) == 1
    # a new run (from iteration 0) replaces the curve and the table
    assert publish_policy.main([str(as_chunk(run, tmp_path / "c3", 0, 1, "GPU-C")), "--out", str(pol)]) == 0
    assert [c["device"] for c in json.loads((pol / "chunks.json").read_text())] == ["GPU-C"]
    assert [r.split(",")[0] for r in (pol / "metrics.csv").read_text().splitlines()[1:]] == ["1"]


def _csv_rows(run: Path) -> list[dict]:
    import csv
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_nonfinite_stop_names_the_setting_and_resume_with_set_fixes_it(tiny, tmp_path, monkeypatch, capsys):
    """Issue 21.5: a real update with ``ppo.entropy_coef=1e30`` (only this update is compiled; the
    session trainer rolls out) stops the run naming ppo.entropy_coef, not the learning rate, and
    gives the ``--resume ... --set`` command; that command runs with the new value, and
    metrics.csv has the skipped iteration's row (guard flag 1), no gap."""
    cfg, tr = tiny
    bad_cfg = Cfg.apply_overrides(dataclasses.replace(cfg, iterations=3, checkpoint_every=1, max_nonfinite=1),
                                  ["ppo.entropy_coef=1e30"])
    bad = TR.Trainer(bad_cfg)
    real = tr.update
    calls = []

    def first_good_then_bad(ts, traj):
        calls.append(1)
        return (real if len(calls) == 1 else bad.update)(ts, traj)
    monkeypatch.setattr(tr, "update", _Patched(real, first_good_then_bad))
    run = tmp_path / "run"
    with pytest.raises(RC.TrainingError) as e:
        T.train(bad_cfg, run, trainer=tr, tensorboard=False)
    msg = str(e.value)
    assert "\n" not in msg and "likely cause: ppo.entropy_coef=1e+30" in msg, msg
    assert f"--resume {run} --set ppo.entropy_coef=0.05" in msg and "lower ppo.learning_rate" not in msg, msg
    rows = _csv_rows(run)
    assert [(r["iteration"], r[RC.GUARD_METRIC]) for r in rows] == [("1", "0"), ("2", "1")]
    assert not any(k.startswith(RC.DIAG_PREFIX) for k in rows[0])
    assert C.resume_source(run).iteration == 2  # the skipped update left the state as it was: saved

    # the advised command: --set overrides the resumed config, in the trainer and in config.json
    monkeypatch.setattr(tr, "update", real)
    seen = []
    monkeypatch.setattr(TR, "Trainer", lambda c: seen.append(c) or tr)
    assert cli.main(["--resume", str(run), "--no-tensorboard", "--set", "ppo.entropy_coef=0.05"]) == 0
    assert seen[0].ppo.entropy_coef == 0.05 and seen[0].iterations == 3
    assert json.loads((run / "config.json").read_text())["ppo"]["entropy_coef"] == 0.05
    assert C.checkpoint_config(run).ppo.entropy_coef == 0.05
    rows = _csv_rows(run)
    assert [(r["iteration"], r[RC.GUARD_METRIC]) for r in rows] == [("1", "0"), ("2", "1"), ("3", "0")]


def test_likely_cause_reads_the_first_minibatch():
    """Issue 21.5: which setting the non-finite advice names, from the first minibatch's terms."""
    cfg = Cfg.make_config("moe", "smoke")
    base = {"loss": 1.0, "surrogate": 0.1, "value": 2.0, "entropy": 20.0, "gate_ce": 0.7, "gate_consistency": 0.01,
            "expert_alignment": 0.3, "grad_norm_actor": 3.0, "grad_norm_critic": 40.0}
    diag = lambda **kw: {RC.DIAG_PREFIX + k: v for k, v in {**base, **kw}.items()}  # noqa: E731
    inf, nan = float("inf"), float("nan")
    big_gate = Cfg.apply_overrides(cfg, ["ppo.gate_ce_coef=1e9"])
    assert RC.likely_cause(big_gate, diag(grad_norm_actor=inf))[0] == "ppo.gate_ce_coef"
    assert RC.likely_cause(Cfg.apply_overrides(cfg, ["ppo.value_coef=1e38"]), diag(value=1e3))[0] == "ppo.value_coef"
    assert RC.likely_cause(cfg, diag(grad_norm_critic=inf))[0] == "ppo.value_coef"
    assert RC.likely_cause(cfg, diag())[0] == "ppo.learning_rate"  # a finite first step: the step size
    assert RC.likely_cause(cfg, diag(value=nan))[0] == "ppo.learning_rate"  # from the data: no setting found
    assert RC.likely_cause(cfg, {})[0] == "ppo.learning_rate"
    adv = RC.nonfinite_advice(big_gate, diag(grad_norm_actor=inf), "runs/x")
    assert adv.startswith("likely cause: ppo.gate_ce_coef=1e+09") and adv.endswith("--resume runs/x --set ppo.gate_ce_coef=0.1")
    assert RC.nonfinite_advice(cfg, diag(), "r").endswith("--set ppo.learning_rate=0.0001")  # the preset's: a tenth


def _run_ids(run: Path) -> set:
    """The run ids a run folder records: config.json, every checkpoint sidecar, the manifest."""
    ids = {json.loads((run / "config.json").read_text())["run_id"]}
    ids |= {json.loads(ck.with_suffix(".json").read_text())["run_id"] for ck in C.complete_checkpoints(run)}
    ids.add(json.loads((run / "artifact" / "manifest.json").read_text())["run_id"])
    return ids


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_resume_never_merges_two_runs(tiny, tmp_path, monkeypatch, capsys):
    """Issue 21.1: ``--resume A/artifact --out B`` where B holds run B is one ``error:`` line and
    leaves B as it was; the run's own folder, an empty folder, or one holding the same run id
    are fine. Every run has one id, in config.json, the checkpoints and the manifest."""
    cfg, tr = tiny
    a, b, c = tmp_path / "A", tmp_path / "B", tmp_path / "C"
    T.train(cfg, a, trainer=tr, tensorboard=False)
    T.train(cfg, b, trainer=tr, tensorboard=False)
    (ida,), (idb,) = _run_ids(a), _run_ids(b)
    assert ida != idb and re.fullmatch(r"\d{8}T\d{6}Z-[0-9a-f]{8}", ida)
    assert Cfg.config_from_dict(json.loads((a / "config.json").read_text())) == cfg  # the id is not a setting

    monkeypatch.setattr(TR, "Trainer", lambda c_: tr)
    before = _snapshot(b)
    capsys.readouterr()
    assert cli.main(["--resume", str(a / "artifact"), "--out", str(b), "--iterations", "2", "--no-tensorboard"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: --out {b} holds another run (run {idb}"), err
    assert f"({'run ' + ida})" in err and f"--out: {a}" in err
    assert _snapshot(b) == before
    with pytest.raises(T.ResumeError, match="holds another run"):
        T.train(dataclasses.replace(cfg, iterations=2), b, resume=a, trainer=tr, tensorboard=False)
    assert _snapshot(b) == before

    # an empty folder takes the run (its id), and then counts as holding the same run
    c.mkdir()
    assert cli.main(["--resume", str(a / "artifact"), "--out", str(c), "--iterations", "2", "--no-tensorboard"]) == 0
    assert _run_ids(c) == {ida}
    assert cli.main(["--resume", str(a), "--out", str(c), "--iterations", "3", "--no-tensorboard"]) == 0
    assert _run_ids(c) == {ida} and C.resume_source(c).iteration == 3
    # the run's own folder (the default --out) keeps its id
    assert cli.main(["--resume", str(a), "--iterations", "2", "--no-tensorboard"]) == 0
    assert _run_ids(a) == {ida} and C.resume_source(a).iteration == 2


def test_orbax_event_loops_close_with_no_task_left_pending(monkeypatch):
    """Issue 21.4: orbax runs each save / restore in a fresh event loop and, unpatched, closes
    it when the first read fails, with the other reads still pending; each of those later dies
    with a page of traceback ("Exception ignored in: <coroutine ...>"). Through
    ``checkpoint._orbax()`` the loop closes only when every task is done: nothing is left to
    die, and the first error is what is raised."""
    import asyncio
    import gc

    C._orbax()
    from orbax.checkpoint._src import asyncio_utils

    ignored = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: ignored.append(u))
    done = []

    async def read(k):  # like orbax's _read_array_index_and_device_put: re-raises on close
        try:
            await asyncio.sleep(0.05 * k)
            done.append(k)
        except BaseException as e:
            raise RuntimeError(f"read {k} interrupted") from e

    async def fail():
        raise OSError("damaged file")

    async def restore():
        await asyncio.gather(fail(), *(read(k) for k in range(1, 6)))

    with pytest.raises(OSError, match="damaged file"):
        asyncio_utils.run_sync(restore())
    gc.collect()
    assert ignored == [] and sorted(done) == [1, 2, 3, 4, 5]


def test_main_job_ends_on_a_summary_and_a_finished_resume_has_nothing_to_do(tiny, tmp_path, monkeypatch, capsys):
    """Issue 21 (smaller items): a run ends on a short summary (iterations, env steps, minutes,
    reward per step, where the run is, the next commands), not on its last ``saved`` line; a
    resume of a finished run without --iterations says so, builds nothing and writes nothing."""
    cfg, tr = tiny
    run = tmp_path / "run"
    capsys.readouterr()
    ts = T.train(cfg, run, trainer=tr, tensorboard=False)
    lines = capsys.readouterr().out.strip().splitlines()
    reward = float(_csv_rows(run)[-1]["rollout/reward"])
    i = next(k for k, ln in enumerate(lines) if ln.startswith("done: "))
    assert lines[i].startswith(f"done: iteration 1 of 1, {TR.env_steps_of(ts):,} env steps, ") and \
        f"reward per step {reward:+.4f}" in lines[i], lines[i]
    assert lines[i + 1] == f"run: {run} (latest checkpoint ckpt_00000001, artifact/)"
    assert lines[i + 2:] == ["next:", f"  python -m experiments.export {run} --out {run / 'policy.onnx'}",
                             f"  python -m experiments.evaluate --policy {run} --out {run / 'eval'} --protocol all",
                             f"  python -m experiments.render --policy {run} --out {run / 'rollout.mp4'}",
                             f"  python -m experiments.train --resume {run} --iterations 2"]
    assert lines[i - 1].startswith("saved ")

    def no_trainer(c):
        raise AssertionError("a trainer was built")
    monkeypatch.setattr(TR, "Trainer", no_trainer)
    before = _snapshot(run)
    assert cli.main(["--resume", str(run), "--no-tensorboard"]) == 0
    assert capsys.readouterr().out.strip() == "nothing to do: the run is at iteration 1 of 1 (continue it with " \
                                              "--iterations N > 1)"
    T.train(cfg, run, resume=run, trainer=tr, tensorboard=False)
    assert "nothing to do: the run is at iteration 1 of 1" in capsys.readouterr().out
    assert _snapshot(run) == before


def test_resume_adding_recovery_resets_notes_the_statistics_drift():
    """Stage 2 of the two-stage recipe: a note only when the recovery resets are new and the
    actor's statistics would take the get-up states."""
    stage1 = Cfg.make_config("moe", "smoke", ["env.reset.recovery_fraction=0"])
    stage2 = Cfg.apply_overrides(stage1, ["env.reset.recovery_fraction=0.5"])
    assert "ppo.normalizer_from=command" in cli.statistics_drift_note(stage1, stage2)
    assert cli.statistics_drift_note(stage1, Cfg.apply_overrides(stage2, ["ppo.normalizer_from=command"])) is None
    assert cli.statistics_drift_note(stage1, Cfg.apply_overrides(stage2, ["ppo.freeze=motion"])) is None
    assert cli.statistics_drift_note(stage2, stage2) is None
    assert cli.statistics_drift_note(stage1, stage1) is None


def test_freeze_is_refused_on_a_fresh_run():
    """``ppo.freeze`` holds a trained expert: a fresh run gets one error line, a resume may use it."""
    with pytest.raises(ValueError, match="give it with --resume"):
        cli.build_config(cli._parser().parse_args(["moe", "--preset", "smoke", "--set", "ppo.freeze=motion"]))


def test_chunk_makes_train_paths_absolute(tmp_path):
    """The chunk's `train` runs in its frozen code folder: the path options of the caller's train
    args (`--resume policies/x`, `--motions a.csv b.csv`, `--out=runs/y`) become absolute against the
    caller's folder, and nothing else changes (a preset, `--set` values, absolute paths)."""
    from experiments import chunk

    args = ["--resume", "policies/wm", "--out=runs/s2", "--motions", "a.csv", "d/b.csv", "--set",
            "ppo.normalizer_from=command", "env.reset.recovery_fraction=0.5", "--getup-motions", "/abs/g.csv",
            "--max-minutes", "3"]
    got = chunk.absolute_paths(args, tmp_path)
    assert got == ["--resume", str(tmp_path / "policies/wm"), f"--out={tmp_path / 'runs/s2'}", "--motions",
                   str(tmp_path / "a.csv"), str(tmp_path / "d/b.csv"), "--set", "ppo.normalizer_from=command",
                   "env.reset.recovery_fraction=0.5", "--getup-motions", "/abs/g.csv", "--max-minutes", "3"]
    assert chunk.absolute_paths(["moe", "--learner", "wm"], tmp_path) == ["moe", "--learner", "wm"]
