"""Evaluation: metrics on synthetic trajectories, the disturbance set, the plain-MuJoCo runner
(fall detection, observation parity with the MJX env functions) and ONNX export parity."""

from __future__ import annotations

import numpy as np
import pytest

from stablemimic_jax.evaluation import runner as ev
from stablemimic_jax.math import np_yaw_of
from stablemimic_jax.robots import g1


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


def test_mpbpe_one_cm_offset_is_13_14_cm_with_b14(traj):
    """The paper's MPBPE divides by B = 14 (the pelvis counts, with its zero error): 1 cm on the 13
    other bodies is 13/14 cm; the 13-body column gives 1 cm. Same for the acceleration error."""
    pos, q = traj
    d = np.random.default_rng(2).normal(size=pos.shape)
    d = 0.01 * d / np.linalg.norm(d, axis=-1, keepdims=True)
    d[:, ev.ROOT] = 0.0  # every body but the pelvis (the origin of both frames) moves 1 cm
    np.testing.assert_allclose(ev.mpbpe(pos + d, q, pos, q), 10.0 * 13 / 14, rtol=1e-12)
    np.testing.assert_allclose(ev.mpbpe(pos + d, q, pos, q, exclude_root=True), 10.0, rtol=1e-12)
    # the 13 non-pelvis bodies accelerate by 1 mm/frame^2 along each pelvis's heading x: 13/14 with B = 14
    T = len(pos)
    k = np.arange(T)[:, None, None]
    rel = ev.pelvis_relative(pos, q)
    acc = rel + np.array([1e-3, 0.0, 0.0]) * 0.5 * k ** 2 * (np.arange(14) != ev.ROOT)[None, :, None]
    yaw = np_yaw_of(q)[:, None]
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.stack([c * acc[..., 0] - s * acc[..., 1], s * acc[..., 0] + c * acc[..., 1], acc[..., 2]], -1)
    world += pos[:, ev.ROOT:ev.ROOT + 1]
    np.testing.assert_allclose(ev.accel_error(world, q, pos, q)[1:-1], 13 / 14, rtol=1e-9)
    np.testing.assert_allclose(ev.accel_error(world, q, pos, q, exclude_root=True)[1:-1], 1.0, rtol=1e-9)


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


def test_fall_criterion_follows_the_command_down():
    """A robot that follows its command into a crouch or a floor move (the command's own pelvis
    below 0.5 m or past 60 deg) has not fallen; one 0.25 m below the command's pelvis has, and a
    standing command keeps the absolute criterion."""
    up = np.array([1.0, 0, 0, 0])
    roll = np.array([np.cos(np.radians(65)), np.sin(np.radians(65)), 0, 0])   # 130 deg of tilt
    robot = np.array([[0, 0, 0.45], [0, 0, 0.30], [0, 0, 0.15], [0, 0, 0.45], [0, 0, 0.75]])
    rq = np.stack([up, roll, up, up, up])
    cmd = np.array([[0, 0, 0.46], [0, 0, 0.29], [0, 0, 0.45], [0, 0, 0.80], [0, 0, 0.80]])
    cq = np.stack([up, roll, up, up, up])
    assert ev.fallen(robot, rq).tolist() == [True, True, True, True, False]
    assert ev.fallen(robot, rq, cmd, cq).tolist() == [False, False, True, True, False]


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
    from stablemimic_jax.motion import library as motion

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

    from stablemimic_jax.envs import features as F
    from stablemimic_jax.sim import physics as P
    from stablemimic_jax.motion import library as motion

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
    dx = jax.jit(P.positions_and_velocities)(mx, mjx.put_data(runner.model, d))
    lib = motion.MotionLibrary.from_motions([m], body_names=g1.KEY_BODIES)
    kb = jnp.asarray(lib.key_body_ids)
    g = lib.offsets[0] + cmd
    cref = dict(joint_pos=lib.joint_pos[g], joint_vel=lib.joint_vel[g], pos=lib.body_pos_w[g][kb],
                quat=lib.body_quat_w[g][kb])  # as G1Env._ref / _cmd_ref (align 0)
    key_ids = np.array([runner.model.body(n).id for n in g1.KEY_BODIES])
    view = F.robot_view(dx.qpos, dx.qvel, dx.xpos, dx.xquat, dx.cvel, dx.subtree_com, key_ids,
                        runner.model.body(g1.ROOT_BODY).id)
    anchor = g1.KEY_BODIES.index(g1.ANCHOR_BODY)
    from obs_semantics import check_frame  # what each block must hold, independent of the producers

    inputs = dict(view=view, command=cref, anchor=anchor, last_action=last, default_joint_pos=g1.DEFAULT_JOINT_POS)
    check_frame(runner.layout, frame, inputs, actor=True)


# ----------------------------------------------------------------------------- ONNX

def _scaled_output(params, kind, factor):
    """Actor params with every output layer's kernel and bias scaled (actions beyond the clip)."""
    import jax

    a = jax.tree.map(lambda x: x, params)  # copy the containers
    nets = ("policy",) if kind == "mlp" else ("motion_expert", "recovery_expert")
    for n in nets:
        out = dict(a["actor"][n]["output"])
        out = {k: v * factor for k, v in out.items()}
        a["actor"][n] = {**a["actor"][n], "output": out}
    return a


@pytest.mark.parametrize("kind,skip", [("moe", False), ("mlp", False), ("moe", True), ("mlp", True), ("moe", "lead")])
def test_onnx_matches_jax_actor_with_clips(kind, skip, tmp_path):
    """ONNX (Clip after the normalization and after the blended mean) == the flax actor with the
    same clips == JaxPolicy; the inputs and outputs are chosen so that both clips bind. With the
    reference skip (``ppo.reference_skip``, and its lead ``ppo.reference_skip_lead``) the graph adds
    it as the actor does."""
    import json

    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics

    from stablemimic_jax.deploy import export
    from stablemimic_jax.learning import networks as N

    tau = 0.7 if kind == "moe" else 1.0
    obs_clip, action_clip = 4.0, 2.5
    from stablemimic_jax.robots import g1

    nets = N.make_networks(kind, gate_tau=tau, reference_skip=bool(skip), robot=g1.SPEC,
                           reference_skip_lead=0.02 if skip == "lead" else 0.0)
    params = _scaled_output(nets.init(jax.random.PRNGKey(7)), kind, 4000.0)  # policy heads start at gain 0.01
    assert N.has_reference_skip(params["actor"]) == bool(skip)
    assert N.has_reference_skip_lead(params["actor"]) == (skip == "lead")
    if skip == "lead":  # a velocity scale far from its init, so a graph without the lead term fails
        rs = params["actor"]["reference_skip"]
        params["actor"]["reference_skip"] = {**rs, "velocity_scale": rs["velocity_scale"] * 50.0}
    rng = np.random.default_rng(8)
    norm = N.init_normalizer_params()
    norm["actor"] = norm["actor"].replace(mean=jnp.asarray(rng.normal(size=N.ACTOR_OBS), jnp.float32),
                                          std=jnp.asarray(rng.uniform(0.3, 3.0, N.ACTOR_OBS), jnp.float32))
    onnx_path, meta = export.export(params, norm, tmp_path / "policy.onnx", gate_tau=tau, obs_clip=obs_clip,
                                    action_clip=action_clip)
    md = json.loads(meta.read_text())
    assert (md["obs_clip"], md["action_clip"]) == (obs_clip, action_clip)
    obs = rng.normal(size=(16, N.ACTOR_OBS)).astype(np.float32) * 3.0
    x = running_statistics.normalize(jnp.asarray(obs), norm["actor"])
    assert float(jnp.abs(x).max()) > 2 * obs_clip  # the observation clip binds
    raw, _, _ = nets.actor_apply(params, x)
    mean, _, aux = nets.actor_apply(params, jnp.clip(x, -obs_clip, obs_clip))
    mean = np.clip(np.asarray(mean), -action_clip, action_clip)
    assert np.mean(np.abs(np.asarray(raw)) > action_clip) > 0.1  # the action clip binds
    assert not np.allclose(np.asarray(raw), mean, atol=1e-3)
    pol = ev.load_policy(onnx_path)
    assert pol.kind == kind and (pol.obs_clip, pol.action_clip) == (obs_clip, action_clip)
    got_mean, got_gate = pol(obs)
    assert np.abs(got_mean).max() <= action_clip
    np.testing.assert_allclose(got_mean, mean, atol=1e-4, rtol=1e-6)
    if kind == "moe":
        np.testing.assert_allclose(got_gate, np.asarray(aux["gate_weights"]), atol=1e-5, rtol=0)
    else:
        assert got_gate is None
    jp = ev.JaxPolicy(kind, params, norm, gate_tau=tau, obs_clip=obs_clip, action_clip=action_clip)
    np.testing.assert_allclose(jp(obs)[0], got_mean, atol=1e-4, rtol=1e-6)


def _synthetic_rec(ref, n, fall=(10, 30), limb_speed=1.0, still=False):
    """A recorded rollout of ``n`` frames on ``ref`` (the command clamped at its last frame): on
    the command except fallen (pelvis at 1/4 height) over frames ``fall[0] .. fall[1]-1``; the
    whole robot glides along world x at ``limb_speed`` m/s (MPBPE is pelvis-relative: unchanged),
    the limbs' velocity records say so too; every torque and joint speed 1. ``still``: the pose
    of the command's first frame throughout (the limbs move only with the glide)."""
    cmd = np.zeros(n, np.int64) if still else np.minimum(np.arange(n), ref.length - 1)
    kp = ref.key_pos[cmd].astype(np.float64).copy()
    kp[fall[0]:fall[1]] *= np.array([1.0, 1.0, 0.25])
    kp[:, :, 0] += limb_speed * ev.DT * np.arange(n)[:, None]
    vel = np.zeros((n, 14, 3), np.float32)
    vel[:, list(ev.LIMBS), 0] = limb_speed
    return {"key_pos": kp.astype(np.float32), "root_pos": kp[:, ev.ROOT].astype(np.float64),
            "root_quat": ref.key_quat[cmd, ev.ROOT].astype(np.float64), "key_lin_vel": vel, "cmd_frame": cmd,
            "joint_vel": np.ones((n, 29)), "target": np.zeros((n - 1, 29)), "gate": np.full((n - 1, 2), 0.5),
            "tau": np.ones(((n - 1) * 4, 29)), "qdot": np.ones(((n - 1) * 4, 29)), "divergence": None}


PUSH = ev.Push(step=5, steps=10, direction=(1.0, 0.0), magnitude=550.0)


def test_success_rule_and_fixed_window_on_synthetic_rollout(stand_ref):
    """Fallen over frames 10..29, back on the command from frame 30: success, recovery at 30; the
    window metrics cover exactly the 3 s (150 steps, 600 substeps) after the fall frame."""
    _, ref = stand_ref
    n = 10 + 150 + 40  # longer than the window
    rec = _synthetic_rec(ref, n)
    s = ev.analyze_recovery(rec, ref, PUSH)
    assert s["fell"] and s["fall_frame"] == 10 and not s["fell_before_push"] and not s["diverged"]
    assert s["success"] and s["recovery_frame"] == 30 and s["recovery_time_s"] == pytest.approx(0.4)
    assert s["window_complete"]
    assert s["limb_speed_p95"] == pytest.approx(1.0, rel=1e-6)
    # path: the SUM of the four limbs' 3 s paths: 4 x 1 m/s x 3 s = 12 m (a still pose, fallen for good)
    still = ev.analyze_recovery(_synthetic_rec(ref, n, fall=(10, n), still=True), ref, PUSH)
    assert still["fall_frame"] == 10 and not still["success"]
    assert still["limb_path_length"] == pytest.approx(12.0, rel=1e-5)
    assert still["pelvis_displacement_m"] == pytest.approx(3.0, rel=1e-5)  # the glide over the window
    assert still["pelvis_displacement_to_recovery_m"] == pytest.approx(1.0 * (n - 1 - 10) * ev.DT, rel=1e-5)
    assert s["positive_energy_j"] == pytest.approx(150 * 4 * 29 * 0.005)  # exactly 3.0 s of substeps
    assert s["joint_speed_p95"] == 1.0 and s["torque_p95"] == 1.0 and s["pd_target_rate_p95"] == 0.0
    w = ev.recovery_window(rec, 10)
    assert w["limb_speed"].shape == (150, 4) and w["torque"].shape == (600, 29)
    assert w["pd_target_rate"].shape == (150, 29) and w["joint_speed"].shape == (150, 29)
    # the window is fixed: more rollout after it changes nothing
    longer = ev.analyze_recovery(_synthetic_rec(ref, n + 300), ref, PUSH)
    for k in ev.WINDOW_METRICS:
        assert longer[k] == pytest.approx(s[k]), k
    # a rollout ending one frame before the window does: no window metrics, success still judged
    short = ev.analyze_recovery(_synthetic_rec(ref, 10 + 150), ref, PUSH)
    assert short["success"] and short["window_complete"] is False
    assert all(short[k] is None for k in ev.WINDOW_METRICS)
    assert ev.recovery_window(_synthetic_rec(ref, 10 + 151), 10) is not None
    # no room for the 1 s success window after the fall
    assert not ev.analyze_recovery(_synthetic_rec(ref, 10 + 40), ref, PUSH)["success"]


def test_recovery_aggregate_all_trials_denominator_and_pooled_p95(stand_ref):
    """Success over all trials (diverged and never-fallen included); P95 over the pooled window
    samples of every trial with a complete window, not the mean of per-trial P95s."""
    _, ref = stand_ref
    n = 200
    trials, windows = [], []
    for speed in (1.0, 10.0):  # two falls with very different limb speeds
        rec = _synthetic_rec(ref, n, fall=(10, n), limb_speed=speed, still=True)
        trials.append(ev.analyze_recovery(rec, ref, PUSH))
        windows.append(ev.recovery_window(rec, trials[-1]["fall_frame"]))
    never = _synthetic_rec(ref, n, fall=(0, 0))  # never falls, stays on the command: success
    trials.append(ev.analyze_recovery(never, ref, PUSH))
    windows.append(None)
    bad = _synthetic_rec(ref, n)
    bad = {k: (v[:40] if k != "divergence" else {"frame": 40, "time_s": 0.8, "reason": "test"}) for k, v in bad.items()}
    trials.append(ev.analyze_recovery(bad, ref, PUSH))
    windows.append(None)
    assert trials[2]["success"] and not trials[2]["fell"]
    assert trials[3]["diverged"] and trials[3]["fell"] and not trials[3]["success"]
    assert trials[3]["fall_frame"] == 10 and trials[3]["limb_speed_p95"] is None
    row = ev.aggregate_recovery(trials, windows)
    assert row["n"] == 4 and row["success_rate"] == 25.0 and row["fell_rate"] == 75.0 and row["diverged"] == 1
    assert row["n_window"] == 2 and row["window_incomplete"] == 0
    pooled = np.percentile(np.concatenate([w["limb_speed"].ravel() for w in windows[:2]]), 95)
    assert row["limb_speed_p95"] == pytest.approx(pooled)
    assert row["limb_speed_p95"] != pytest.approx(np.mean([t["limb_speed_p95"] for t in trials[:2]]))
    assert row["limb_speed_p95"] == pytest.approx(10.0) and trials[0]["limb_speed_p95"] == pytest.approx(1.0)
    assert row["limb_path_length"] == pytest.approx(np.mean([12.0, 120.0]), rel=1e-5)
    assert row["recovery_time_s"] is None  # nobody fell and recovered


def test_evaluator_does_not_import_the_trainer():
    import subprocess
    import sys

    code = ("import sys, stablemimic_jax.evaluation.runner; "
            "print(any(m in sys.modules for m in ('stablemimic_jax.runs.train', 'stablemimic_jax.learning.ppo')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "False"


def test_push_world_force_in_the_torso_heading_frame():
    yaw = np.pi / 2  # torso facing +y: a forward (+x heading) push acts along world +y
    q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    np.testing.assert_allclose(ev.Push(0, 10, (1.0, 0.0), 550.0).world_force(q), [0.0, 550.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(ev.Push(0, 10, (0.0, 1.0), 500.0).world_force(q), [-500.0, 0.0, 0.0], atol=1e-9)
