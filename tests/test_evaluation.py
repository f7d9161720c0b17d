"""Evaluation: metrics on synthetic trajectories, the disturbance set, the plain-MuJoCo runner
(fall detection, observation parity with the MJX env functions) and ONNX export parity."""

from __future__ import annotations

import numpy as np
import pytest

from stablemimic_jax import evaluation as ev
from stablemimic_jax import g1


def _yaw_quat(yaw):
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)


def _qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


@pytest.fixture(scope="module")
def traj():
    """A synthetic reference: 14 bodies wandering around a pelvis that turns and tilts."""
    rng = np.random.default_rng(0)
    T = 40
    pos = rng.normal(size=(T, 14, 3)).cumsum(0) * 0.01 + rng.normal(size=(1, 14, 3)) * 0.3
    q = rng.normal(size=(T, 4)) * 0.1 + np.array([1.0, 0, 0, 0])
    q = _qmul(_yaw_quat(np.linspace(0, 3, T)), q / np.linalg.norm(q, axis=-1, keepdims=True))
    return pos, q


def test_metrics_zero_for_identical(traj):
    pos, q = traj
    assert np.allclose(ev.mpbpe(pos, q, pos, q), 0.0)
    assert np.allclose(ev.accel_error(pos, q, pos, q)[1:-1], 0.0)
    j = np.random.default_rng(1).normal(size=(40, 29))
    assert np.allclose(ev.mjae(j, j), 0.0) and np.allclose(ev.mjave(j, j), 0.0)


def test_mpbpe_one_cm_offset_is_10mm(traj):
    pos, q = traj
    d = np.random.default_rng(2).normal(size=pos.shape)
    d = 0.01 * d / np.linalg.norm(d, axis=-1, keepdims=True)
    d[:, ev.ROOT] = 0.0  # every body but the pelvis (the origin of both frames) moves 1 cm
    assert np.allclose(ev.mpbpe(pos + d, q, pos, q), 10.0)


def test_mpbpe_invariant_to_global_yaw_and_translation(traj):
    pos, q = traj
    rng = np.random.default_rng(3)
    robot = pos + rng.normal(size=pos.shape) * 0.02
    rq = q
    base = ev.mpbpe(robot, rq, pos, q)
    acc = ev.accel_error(robot, rq, pos, q)
    assert base.mean() > 5.0
    yaw = 1.1
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    moved = robot @ R.T + np.array([3.0, -2.0, 0.4])
    mq = _qmul(_yaw_quat(np.array(yaw)), rq)
    assert np.allclose(ev.mpbpe(moved, mq, pos, q), base, atol=1e-9)
    assert np.allclose(ev.accel_error(moved, mq, pos, q)[1:-1], acc[1:-1], atol=1e-9)


def test_joint_offset_gives_mjae_10():
    j = np.random.default_rng(4).normal(size=(30, 29))
    assert np.allclose(ev.mjae(j + 0.01, j), 10.0)
    assert np.allclose(ev.mjave(j - 0.01, j), 10.0)


def test_fall_criterion():
    up = np.array([[1.0, 0, 0, 0]])
    tilt61 = np.array([[np.cos(np.radians(30.5)), np.sin(np.radians(30.5)), 0, 0]])
    assert not ev.fallen(np.array([[0, 0, 0.7]]), up)[0]
    assert ev.fallen(np.array([[0, 0, 0.49]]), up)[0]
    assert ev.fallen(np.array([[0, 0, 0.7]]), tilt61)[0]


# ----------------------------------------------------------------------------- disturbances

def test_disturbance_file_is_the_generator_output():
    d = ev.load_disturbances()
    assert d == ev.make_disturbances(d["seed"])
    assert ev.make_disturbances(d["seed"]) == ev.make_disturbances(d["seed"])
    trials = d["trials"]
    assert len(trials) == 100
    for direction in ev.DIRECTIONS:
        mags = np.array([t["magnitude_n"] for t in trials if t["direction"] == direction])
        assert len(mags) == 25
        assert np.all((mags >= 525.0) & (mags <= 575.0))
        assert sorted(np.floor((mags - 525.0) / 2.0).astype(int)) == list(range(25))  # one per stratum
    assert all(0 <= t["start_frame"] < ev.MAX_START_FRAME for t in trials)
    assert {t["duration_s"] if "duration_s" in t else d["duration_s"] for t in trials} == {0.2}


# ----------------------------------------------------------------------------- runner

@pytest.fixture(scope="module")
def stand_ref():
    """A 3 s synthetic command: default pose standing, shoulders swinging a little."""
    from stablemimic_jax import motion

    T = 90
    arr = np.zeros((T, 36))
    arr[:, 2] = g1.STAND_HEIGHT
    arr[:, 6] = 1.0
    arr[:, 7:] = g1.DEFAULT_JOINT_POS
    arr[:, 7 + 15] += 0.3 * np.sin(np.linspace(0, 6, T))
    m = motion.convert(arr, name="stand")
    return m, ev.Reference.from_motion(m)


def test_zero_policy_pushed_falls_and_fall_is_detected(stand_ref):
    _, ref = stand_ref
    runner = ev.Runner(ev.ZeroPolicy(), [ref])
    onset_s = 0.5
    trial = {"id": 0, "direction": "-x", "direction_heading_frame": [-1.0, 0.0], "magnitude_n": 550.0,
             "clip": "stand", "start_frame": 0}
    out = runner.recovery_trial(trial, horizon_s=3.5, onset_s=onset_s)
    s, tr = out["summary"], out["trajectory"]
    onset = int(round(onset_s / ev.DT))
    assert s["fell"] and not s["fell_before_push"] and not s["success"]
    assert onset < s["fall_frame"] < onset + 50
    assert tr["root_pos"][-1, 0] < -0.3  # pushed backwards
    assert s["torque_p95"] > 0 and s["positive_energy_j"] > 0 and s["limb_speed_p95"] > 0.5
    assert s["pd_target_rate_p95"] == 0.0  # constant targets
    assert tr["robot_key_pos"].shape == (onset + 175 + 1, 14, 3)


def test_tracking_clip_runs_and_excludes_init(stand_ref):
    _, ref = stand_ref
    out = ev.Runner(ev.ZeroPolicy(), [ref]).tracking_clip(0)
    pf = out["trajectory"]["per_frame_mpbpe"]
    assert len(pf) == ref.length and np.all(np.isnan(pf[:50])) and np.all(np.isfinite(pf[50:]))
    assert out["summary"]["evaluated_frames"] == ref.length - 50


def test_runner_observation_matches_env_functions(stand_ref):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from stablemimic_jax import env as E
    from stablemimic_jax import motion

    m, ref = stand_ref
    runner = ev.Runner(ev.ZeroPolicy(), [ref])
    runner.set_state(ref, 10)
    rng = np.random.default_rng(5)
    d = runner.data
    d.qvel[:] += rng.normal(size=d.qvel.shape) * 0.5
    d.qpos[7:] += rng.normal(size=29) * 0.05
    runner.update_kinematics()
    last = rng.normal(size=29).astype(np.float32)
    cmd = 17
    frame, _ = runner.frame(ref, cmd, last)

    mx = mjx.put_model(runner.model)
    dx = jax.jit(E.positions_and_velocities)(mx, mjx.put_data(runner.model, d))
    lib = motion.MotionLibrary.from_motions([m], body_names=g1.KEY_BODIES)
    kb = jnp.asarray(lib.key_body_ids)
    g = lib.offsets[0] + cmd
    cref = dict(joint_pos=lib.joint_pos[g], joint_vel=lib.joint_vel[g], pos=lib.body_pos_w[g][kb],
                quat=lib.body_quat_w[g][kb])  # as G1Env._ref / _cmd_ref (align 0)
    key_ids = np.array([runner.model.body(n).id for n in g1.KEY_BODIES])
    view = E.robot_view(dx.qpos, dx.qvel, dx.xpos, dx.xquat, dx.cvel, dx.subtree_com, key_ids,
                        runner.model.body(g1.ROOT_BODY).id)
    anchor = g1.KEY_BODIES.index(g1.ANCHOR_BODY)
    want = jnp.concatenate([E.command_features(cref, view, anchor), jnp.zeros(E.GETUP_DIM),
                            E.proprio_features(view, jnp.asarray(last), jnp.asarray(g1.DEFAULT_JOINT_POS))])
    np.testing.assert_allclose(frame, np.asarray(want), atol=2e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- ONNX

@pytest.mark.parametrize("kind", ["moe", "mlp"])
def test_onnx_matches_jax_actor(kind, tmp_path):
    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics

    from stablemimic_jax import export
    from stablemimic_jax import networks as N

    tau = 0.7 if kind == "moe" else 1.0
    nets = N.make_networks(kind, gate_tau=tau)
    params = nets.init(jax.random.PRNGKey(7))
    rng = np.random.default_rng(8)
    norm = N.init_normalizer_params()
    norm["actor"] = norm["actor"].replace(mean=jnp.asarray(rng.normal(size=N.ACTOR_OBS), jnp.float32),
                                          std=jnp.asarray(rng.uniform(0.3, 3.0, N.ACTOR_OBS), jnp.float32))
    onnx_path, meta = export.export(params, norm, tmp_path / "policy.onnx", gate_tau=tau)
    assert meta.exists()
    obs = rng.normal(size=(16, N.ACTOR_OBS)).astype(np.float32) * 2.0
    mean, _, aux = nets.actor_apply(params, running_statistics.normalize(jnp.asarray(obs), norm["actor"]))
    pol = ev.load_policy(onnx_path)
    assert pol.kind == kind
    got_mean, got_gate = pol(obs)
    np.testing.assert_allclose(got_mean, np.asarray(mean), atol=1e-5, rtol=0)
    if kind == "moe":
        np.testing.assert_allclose(got_gate, np.asarray(aux["gate_weights"]), atol=1e-5, rtol=0)
    else:
        assert got_gate is None
    jp = ev.JaxPolicy(kind, params, norm, gate_tau=tau)
    np.testing.assert_allclose(jp(obs)[0], got_mean, atol=1e-5, rtol=0)


def test_success_rule_on_synthetic_rollout(stand_ref):
    """Fallen over frames 10..29, back on the command from frame 30: success, recovery at 30."""
    _, ref = stand_ref
    n = ref.length
    kp = ref.key_pos.copy()
    kp[10:30] *= np.array([1.0, 1.0, 0.25])
    rq = ref.key_quat[:, ev.ROOT].astype(np.float64)
    rec = {"key_pos": kp, "root_pos": kp[:, ev.ROOT].astype(np.float64), "root_quat": rq,
           "key_lin_vel": np.ones((n, 14, 3), np.float32), "cmd_frame": np.arange(n),
           "joint_vel": np.zeros((n, 29)), "target": np.zeros((n - 1, 29)), "gate": np.full((n - 1, 2), 0.5),
           "tau": np.ones(((n - 1) * 4, 29)), "qdot": np.ones(((n - 1) * 4, 29))}
    s = ev.analyze_recovery(rec, ref, ev.Push(step=5, steps=10, direction=(1.0, 0.0), magnitude=550.0))
    assert s["fell"] and s["fall_frame"] == 10 and not s["fell_before_push"]
    assert s["success"] and s["recovery_frame"] == 30 and s["recovery_time_s"] == pytest.approx(0.4)
    assert s["limb_speed_p95"] == pytest.approx(np.sqrt(3.0), rel=1e-6)
    assert s["positive_energy_j"] == pytest.approx(min(150, n - 1 - 10) * 4 * 29 * 0.005)
    short = {k: v[: 10 + 40] if k not in ("target", "gate") else v[: 49] for k, v in rec.items()}
    short["tau"], short["qdot"] = rec["tau"][: 49 * 4], rec["qdot"][: 49 * 4]
    assert not ev.analyze_recovery(short, ref, ev.Push(5, 10, (1.0, 0.0), 550.0))["success"]
