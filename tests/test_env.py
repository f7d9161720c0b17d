"""Environment tests: kernel rewards, regimes, gate targets, observations, resets, sampler."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stablemimic_jax.robots import g1
from stablemimic_jax import math as M
from stablemimic_jax.config import KernelConfig, ResetConfig, RewardConfig
from stablemimic_jax.envs.env import (COMMAND_DIM, CRITIC_DIM, FRAME_DIM, GETUP_DIM, RECOVERY, TRACKING, TRANSITION,
                                 gate_target_of)
from stablemimic_jax.envs.kernels import (KERNEL_TERMS, POSE_TERMS, SIMILARITY_FAMILIES, kernel_errors, kernel_from_errors,
                                         pose_similarity, tracking_kernel)
from stablemimic_jax.learning.networks import gate_obs_from_actor_obs
from stablemimic_jax.envs.rewards import task_reward
from stablemimic_jax.envs.sampler import BinTable, bin_probabilities, last_frames, sample_frame, update_failures

from conftest import BATCH

KC = KernelConfig()
ANCHOR = g1.KEY_BODIES.index(g1.ANCHOR_BODY)


def _pose(seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(14, 3)).astype(np.float32) * 0.3 + np.array([0.0, 0.0, 0.8], np.float32)
    quat = rng.normal(size=(14, 4)).astype(np.float32)
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    return dict(pos=jnp.asarray(pos), quat=jnp.asarray(quat),
                lin_vel=jnp.asarray(rng.normal(size=(14, 3)), jnp.float32),
                ang_vel=jnp.asarray(rng.normal(size=(14, 3)), jnp.float32))


def _normalized(view, ref, height_only):
    return float(tracking_kernel(view, ref, KC, ANCHOR, height_only)[0]) / KC.total_weight


# ------------------------------------------------------------------ kernel rewards
@pytest.mark.parametrize("height_only", [False, True])
def test_kernel_is_one_at_zero_error(height_only):
    ref = _pose()
    assert _normalized(ref, ref, height_only) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("family", KERNEL_TERMS)
def test_kernel_decreases_in_each_error(family):
    zero = {n: jnp.zeros(()) for n in KERNEL_TERMS}
    values = []
    for e in (0.0, 0.05, 0.2, 1.0):
        k, terms = kernel_from_errors({**zero, family: jnp.asarray(e)}, KC)
        values.append(float(k))
        # every other family still contributes its full weight
        assert all(float(terms[n]) == 1.0 for n in KERNEL_TERMS if n != family)
    assert values[0] == pytest.approx(KC.total_weight)
    assert all(a > b for a, b in zip(values, values[1:])), values


def test_kernel_decreases_with_body_offset():
    ref = _pose()
    prev = 1.0
    for d in (0.01, 0.05, 0.2):
        view = dict(ref, pos=ref["pos"].at[3].add(jnp.array([d, 0.0, 0.0])))
        s = _normalized(view, ref, False)
        assert s < prev
        prev = s


def test_recovery_kernel_invariant_to_horizontal_translation():
    ref = _pose(1)
    shifted = dict(ref, pos=ref["pos"] + jnp.array([0.7, -1.3, 0.0]))
    assert _normalized(shifted, ref, True) == pytest.approx(1.0, abs=1e-5)
    # ... but the tracking (full root position) kernel does see it,
    assert _normalized(shifted, ref, False) < 0.95
    # and the recovery kernel still sees a height change.
    lifted = dict(ref, pos=ref["pos"] + jnp.array([0.0, 0.0, 0.2]))
    assert _normalized(lifted, ref, True) < 0.97


def test_pose_similarity_sees_a_motionless_robot_off_the_reference():
    """Robot and reference both still but in different poses: the full kernel keeps the two
    velocity families (0.4 of the weight), the pose similarity used for the recovery target error
    and the terminal similarity does not."""
    ref = _pose(3)
    still = lambda p: dict(p, lin_vel=jnp.zeros((14, 3)), ang_vel=jnp.zeros((14, 3)))
    lying = dict(_pose(4), pos=_pose(4)["pos"].at[:, 2].set(0.1))
    k, terms = tracking_kernel(still(lying), still(ref), KC, ANCHOR, True)
    assert float(k) / KC.total_weight >= 0.4
    assert float(pose_similarity(terms, KC)) < 0.25
    _, same = tracking_kernel(ref, ref, KC, ANCHOR, True)
    assert float(pose_similarity(same, KC)) == pytest.approx(1.0, abs=1e-5)


def test_posture_similarity_leaves_out_only_the_body_orientations():
    """``recovery_similarity="posture"``: the key bodies turned in place (positions and the anchor
    kept) lose the "pose" similarity its body-orientation share and nothing of the "posture" one."""
    ref = _pose(3)
    turn = M.quat_from_euler(jnp.full(14, 0.7), jnp.zeros(14), jnp.full(14, -0.5))
    a = ANCHOR
    quat = M.quat_mul(ref["quat"], turn).at[a].set(ref["quat"][a])
    _, terms = tracking_kernel(dict(ref, quat=quat), ref, KC, ANCHOR, True)
    assert float(pose_similarity(terms, KC, SIMILARITY_FAMILIES["posture"])) == pytest.approx(1.0, abs=1e-5)
    pose = float(pose_similarity(terms, KC, SIMILARITY_FAMILIES["pose"]))
    assert pose == pytest.approx((2.0 + float(terms["body_ori"])) / 3.0, abs=1e-5) and pose < 0.75
    assert SIMILARITY_FAMILIES["pose"] == POSE_TERMS  # the paper's pose similarity is the default reading


def test_default_standing_pose_ends_a_recovery_only_under_the_posture_reading(env_batch, libraries):
    """The G1 standing in its default pose against the last frame of each real fall-to-stand
    segment: the env's terminal similarity (`G1Env._terms`) reaches the 0.75 that ends a recovery
    under ``env.regime.recovery_similarity="posture"``, not under the literal "pose" (the subject's
    hand and foot orientations)."""
    import copy
    import dataclasses
    import mujoco
    from stablemimic_jax.config import EnvConfig, make_config

    env, get = env_batch.env, libraries[1]
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:3], d.qpos[3:7], d.qpos[7:] = [0, 0, g1.STAND_HEIGHT], [1, 0, 0, 0], g1.DEFAULT_JOINT_POS
    mujoco.mj_forward(m, d)
    kid = env.key_body_ids
    zero = jnp.zeros((len(kid), 3))
    ok = {}
    for reading in ("pose", "posture"):
        e = copy.copy(env)  # the session's env, its regime config's reading swapped
        e.cfg = dataclasses.replace(EnvConfig(), regime=dataclasses.replace(
            EnvConfig().regime, recovery_similarity=reading))
        ends = []
        for c in range(len(get.lengths)):
            last = get.reference(int(get.offsets[c] + get.lengths[c] - 1))
            yaw = M.quat_mul(M.yaw_quat(last["quat"][ANCHOR]), M.quat_conj(M.yaw_quat(jnp.asarray(d.xquat[kid[ANCHOR]]))))
            view = dict(pos=M.quat_rotate(yaw[None], jnp.asarray(d.xpos[kid])),
                        quat=M.quat_mul(yaw[None], jnp.asarray(d.xquat[kid])), lin_vel=zero, ang_vel=zero)
            kern = e._terms(dict(view=view, cmd=last, get=last, get_last=last))
            ends.append(float(kern["s_term"]) >= e.cfg.regime.terminal_similarity)
        ok[reading] = np.mean(ends)
    assert ok["posture"] >= 0.75 and ok["pose"] <= 0.25, ok
    with pytest.raises(ValueError, match="env.regime.recovery_similarity must be one of 'pose', 'posture'"):
        make_config("moe", overrides=["env.regime.recovery_similarity=body"])


def test_kernel_errors_zero_for_identical_pose():
    ref = _pose(2)
    errs = kernel_errors(ref, ref, ANCHOR, False)
    for n in KERNEL_TERMS:
        assert float(errs[n]) == pytest.approx(0.0, abs=1e-6), n


def test_command_reward_zero_during_recovery():
    rc = RewardConfig()
    for k_cmd in (0.0, 2.0, 5.0):
        r = task_reward(jnp.int32(RECOVERY), 0.0, jnp.asarray(k_cmd), jnp.asarray(3.0), rc)
        assert float(r) == pytest.approx(rc.lambda_get * 3.0)
    assert rc.lambda_get == pytest.approx(2.5 * rc.lambda_cmd)
    r_track = task_reward(jnp.int32(TRACKING), 1.0, jnp.asarray(4.0), jnp.asarray(3.0), rc)
    assert float(r_track) == pytest.approx(rc.lambda_cmd * 4.0)
    r_half = task_reward(jnp.int32(TRANSITION), 0.5, jnp.asarray(4.0), jnp.asarray(3.0), rc)
    assert float(r_half) == pytest.approx(0.5 * rc.lambda_trans * 4.0)


# ------------------------------------------------------------------ gate target
def test_gate_target_per_regime_and_through_transition():
    no = jnp.asarray(False)
    np.testing.assert_allclose(gate_target_of(jnp.int32(TRACKING), 1.0, no), [1.0, 0.0])
    np.testing.assert_allclose(gate_target_of(jnp.int32(RECOVERY), 0.0, no), [0.0, 1.0])
    alphas = np.linspace(0.0, 1.0, 7)
    ys = np.array([gate_target_of(jnp.int32(TRANSITION), a, no) for a in alphas])
    np.testing.assert_allclose(ys[:, 0], alphas, atol=1e-6)  # linear interpolation (0,1) -> (1,0)
    np.testing.assert_allclose(ys.sum(1), 1.0, atol=1e-6)
    # A recovered-like reset keeps the tracking target.
    np.testing.assert_allclose(gate_target_of(jnp.int32(RECOVERY), 0.0, jnp.asarray(True)), [1.0, 0.0])


# ------------------------------------------------------------------ sampler
def test_sampler_probabilities_sum_to_one_and_move_toward_failures():
    table = BinTable.build(np.array([0, 120]), np.array([120, 80]), 50)
    assert table.num_bins == 5  # 50+50+20 | 50+30
    fail = jnp.zeros(table.num_bins)
    p0 = bin_probabilities(fail, table, 0.5)
    assert float(jnp.sum(p0)) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(p0, np.asarray(table.length) / 200.0, atol=1e-6)  # uniform over frames
    bins = jnp.array([1, 1, 1, 3])
    fail = update_failures(fail, bins, jnp.ones(4, bool), jnp.array([True, True, True, False]), 0.5)
    p1 = bin_probabilities(fail, table, 0.5)
    assert float(jnp.sum(p1)) == pytest.approx(1.0, abs=1e-6)
    assert float(p1[1]) > float(p0[1])
    assert all(float(p1[b]) < float(p0[b]) for b in (0, 2, 3, 4))
    assert float(p1[1]) <= 0.5 + float(p0[1]) * 0.5 + 1e-6  # half stays uniform
    frames, b = jax.vmap(lambda k: sample_frame(k, p1, table))(jax.random.split(jax.random.PRNGKey(0), 4000))
    assert np.mean(np.asarray(b) == 1) > 0.5
    s, n = np.asarray(table.start)[np.asarray(b)], np.asarray(table.length)[np.asarray(b)]
    assert np.all((np.asarray(frames) >= s) & (np.asarray(frames) < s + n))


def test_start_window_draws_only_the_last_frames_of_each_clip():
    offsets, lengths = np.array([0, 120]), np.array([120, 80])
    table = BinTable.build(offsets, lengths, 50)  # 50+50+20 | 50+30
    win = last_frames(table, offsets, lengths, 60)  # clip 0: frames 60-119, clip 1: 140-199
    np.testing.assert_array_equal(win.length, [0, 40, 20, 30, 30])
    np.testing.assert_array_equal(win.frame_bin, table.frame_bin)  # failures still go to the full bins
    fail = jnp.zeros(table.num_bins).at[0].set(1.0)  # a failing bin outside the window stays undrawn
    p = bin_probabilities(fail, win, 0.5)
    assert float(jnp.sum(p)) == pytest.approx(1.0, abs=1e-6) and float(p[0]) == 0.0
    frames, _ = jax.vmap(lambda k: sample_frame(k, p, win))(jax.random.split(jax.random.PRNGKey(1), 4000))
    f = np.asarray(frames)
    assert np.all(((f >= 60) & (f < 120)) | ((f >= 140) & (f < 200)))
    hist = np.bincount(np.where(f < 120, f - 60, f - 80), minlength=120)  # every window frame is drawn
    assert np.all(hist > 0)
    assert float(jnp.mean(last_frames(table, offsets, lengths, 10_000).length == table.length)) == 1.0
    from stablemimic_jax.config import make_config
    with pytest.raises(ValueError, match="env.reset.getup_start_last_s must be >= 0"):
        make_config("moe", overrides=["env.reset.getup_start_last_s=-1"])


# ------------------------------------------------------------------ the compiled env
def test_randomized_model_carries_the_sampled_physics(env_batch):
    env = env_batch.env
    rand = env._sample_randomization(jax.random.PRNGKey(4))
    m = env.model_for(rand)
    # every contact (robot geom vs floor uses the larger friction) sees the sampled coefficient
    np.testing.assert_allclose(m.geom_friction[:, 0], float(rand.friction))
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], env.mjx_model.actuator_gainprm[:, 0] * rand.kp_scale, rtol=1e-6)
    np.testing.assert_allclose(-m.actuator_biasprm[:, 2], -env.mjx_model.actuator_biasprm[:, 2] * rand.kd_scale, rtol=1e-6)
    np.testing.assert_allclose(m.body_mass, env.mjx_model.body_mass * rand.mass_scale, rtol=1e-6)
    assert float(jnp.max(jnp.abs(m.body_ipos[env.torso_body] - env.mjx_model.body_ipos[env.torso_body]))) > 0
    lo, hi = env.cfg.randomization.friction
    assert lo <= float(rand.friction) <= hi


def test_recovery_reset_places_the_command_at_the_robot_anchor(env_batch, libraries):
    s0 = env_batch.state0
    cmd, _ = libraries
    env = env_batch.env
    rec = np.flatnonzero(np.asarray(s0.regime) == RECOVERY)
    assert rec.size > 0
    for i in rec:
        s = jax.tree.map(lambda x: x[i], s0)
        ref = env._cmd_ref(s.cmd_clip, s.cmd_frame, s.align_xy)
        np.testing.assert_allclose(ref["pos"][ANCHOR, :2], s.data.xpos[env.torso_body, :2], atol=1e-5)

def test_observation_sizes(env_batch):
    s = env_batch.state0
    assert s.obs.shape == (BATCH, 884)
    assert gate_obs_from_actor_obs(s.obs).shape == (BATCH, 372)
    assert s.critic_obs.shape == (BATCH, CRITIC_DIM) == (BATCH, 1428)


def test_getup_slots_exactly_zero_with_noise_on(env_batch):
    assert env_batch.env.cfg.noise.enabled
    s = env_batch.step(env_batch.state0, jnp.ones((BATCH, 29)) * 0.1, env_batch.sampler)
    frames = np.asarray(s.obs).reshape(BATCH, 4, FRAME_DIM)
    assert np.all(frames[:, :, COMMAND_DIM:COMMAND_DIM + GETUP_DIM] == 0.0)
    # the critic sees the get-up reference in the same slots
    crit = np.asarray(s.critic_obs)[:, :4 * FRAME_DIM].reshape(BATCH, 4, FRAME_DIM)
    assert np.any(crit[:, :, COMMAND_DIM:COMMAND_DIM + GETUP_DIM] != 0.0)


def test_gate_obs_unchanged_when_only_the_command_changes(env_batch):
    env = env_batch.env
    s = jax.tree.map(lambda x: x[0], env_batch.state0)
    other = s.replace(cmd_frame=s.cmd_frame + 37)
    key = jax.random.PRNGKey(3)
    a, _, _ = env._observe(s, key)
    b, _, _ = env._observe(other, key)
    assert not np.allclose(a[:COMMAND_DIM], b[:COMMAND_DIM])
    np.testing.assert_array_equal(a[COMMAND_DIM:], b[COMMAND_DIM:])


def test_reset_perturbations_inside_ranges(env_batch, libraries):
    env = env_batch.env
    rr = ResetConfig()
    keys = jax.random.split(jax.random.PRNGKey(11), 64)
    states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, env_batch.sampler)
    cmd, get = libraries
    is_rec = np.asarray(states.regime) == RECOVERY
    assert 0 < is_rec.sum() < 64
    for i in range(64):
        s = jax.tree.map(lambda x: x[i], states)
        lib, clip, fr = (get, s.get_clip, s.get_frame) if is_rec[i] else (cmd, s.cmd_clip, s.cmd_frame)
        f = lib.frame(clip, fr)
        qpos, qvel = np.asarray(s.data.qpos), np.asarray(s.data.qvel)
        root = np.asarray(f.body_pos_w[lib.root_id])
        assert np.all(np.abs(qpos[:2] - root[:2]) <= rr.pos_xy + 1e-5)
        assert qpos[2] >= root[2] - rr.pos_z - 1e-5  # may only be lifted out of the floor
        dq = M.quat_mul(jnp.asarray(qpos[3:7]), M.quat_conj(f.body_quat_w[lib.root_id]))
        assert float(M.quat_error_angle(jnp.asarray(qpos[3:7]), f.body_quat_w[lib.root_id])) <= (
            np.sqrt(2 * rr.roll_pitch**2 + rr.yaw**2) + 1e-4), dq
        assert np.all(np.abs(qpos[7:] - np.asarray(f.joint_pos)) <= rr.joint_noise + 1e-5)
        dv = qvel[:3] - np.asarray(f.body_lin_vel_w[lib.root_id])
        assert np.all(np.abs(dv) <= np.array([rr.lin_vel_xy, rr.lin_vel_xy, rr.lin_vel_z]) + 1e-5)
        # a reset never starts inside the floor
        assert float(jnp.min(env._geom_lowest_z(s.data))) >= rr.floor_margin - 1e-4


def test_start_window_puts_every_get_up_reset_in_its_segments_last_seconds(env_batch):
    """``env.reset.getup_start_last_s``: every recovery reset starts within the last that many
    seconds of its fall-to-stand segment (the reference ends there), tracking resets unchanged."""
    import copy
    import dataclasses
    from stablemimic_jax.config import EnvConfig

    env = env_batch.env
    rr = dataclasses.replace(EnvConfig().reset, getup_start_last_s=0.5, recovery_fraction=1.0)
    on = copy.copy(env)
    on.cfg = dataclasses.replace(EnvConfig(), reset=rr)
    on.get_start_bins = last_frames(env.get_bins, env.get.offsets, env.get.lengths, 25)
    s = jax.jit(jax.vmap(on.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(3), 64), env_batch.sampler)
    left = np.asarray(env.get.lengths)[np.asarray(s.get_clip)] - np.asarray(s.get_frame)
    assert np.all(np.asarray(s.regime) == RECOVERY)
    assert np.all((left >= 1) & (left <= 25)), left
    assert len(set(np.asarray(s.get_clip).tolist())) > 1  # still every segment
    s0 = env_batch.state0  # the whole segments without the window
    rec = np.asarray(s0.regime) == RECOVERY
    assert np.max((np.asarray(env.get.lengths)[np.asarray(s0.get_clip)] - np.asarray(s0.get_frame))[rec]) > 25


def test_assist_curriculum_lifts_the_torso_and_its_level_outlives_the_episode(env_batch):
    """``env.regime.assist_weight`` (HoST's pulling force): a down-start recovery step gets an
    upward torso force of level x assist_weight x the robot's weight. Robots 1 m in the air (no
    contact) see their centre of mass accelerate upward by that share of g against the same step.
    The level outlives an episode's end (the reset keeps it); a down-start success lowers it by
    ``assist_step``, a time-out raises it, a recovered-like start leaves it; off, it is 0."""
    import copy
    import dataclasses
    from types import SimpleNamespace
    from stablemimic_jax.config import EnvConfig, make_config

    env = env_batch.env
    rg = dataclasses.replace(EnvConfig().regime, assist_weight=0.5, assist_step=0.05)
    on = copy.copy(env)  # the session's env with the curriculum on
    on.cfg = dataclasses.replace(EnvConfig(), regime=rg)
    s0 = env_batch.state0
    assert np.all(np.asarray(s0.assist) == 0.0)  # off: level 0, no force
    # (every leaf keeps the dtype and weak type of state0's: the session's compiled step is reused)
    s = s0.replace(data=s0.data.replace(qpos=s0.data.qpos.at[:, 2].add(1.0), qvel=jnp.zeros_like(s0.data.qvel)),
                   regime=jnp.full_like(s0.regime, RECOVERY), recovered_like=jnp.zeros_like(s0.recovered_like),
                   steps=jnp.zeros_like(s0.steps).at[2:].set(env.horizon - 1),  # envs 2, 3 end on this step
                   err_steps=jnp.zeros_like(s0.err_steps), assist=jnp.full_like(s0.assist, 0.5))
    zero = jnp.zeros((BATCH, 29))
    out_on = jax.jit(jax.vmap(on.step, in_axes=(0, 0, None)))(s, zero, env_batch.sampler)
    out_off = env_batch.step(s, zero, env_batch.sampler)
    np.testing.assert_allclose(np.asarray(out_on.info["assist_share"]), 0.25, rtol=1e-6)
    # no contact: the centre of mass rises by a h^2 (1 + 2 + ... + n) over the n semi-implicit substeps
    n, h = env.n_substeps, env.mj_model.opt.timestep
    dz = np.asarray(out_on.data.subtree_com[:2, 0, 2] - out_off.data.subtree_com[:2, 0, 2])
    np.testing.assert_allclose(dz, 0.25 * 9.81 * h * h * n * (n + 1) / 2, rtol=0.05)
    assert np.all(np.asarray(out_on.done)[2:] == 1) and np.all(np.asarray(out_on.done)[:2] == 0)
    np.testing.assert_allclose(np.asarray(out_on.assist), 0.5, rtol=1e-6)  # not the fresh reset's 1.0
    assert env_batch.step._cache_size() == 1
    # the level rule itself: success down, time-out up, clipped to [0, 1], recovered-like untouched
    st = SimpleNamespace(assist=jnp.array([0.5, 0.02, 0.99, 0.5]), recovered_like=jnp.array([False, False, False, True]))
    lvl = on._assist_level(st, jnp.array([True, True, False, True]), jnp.array([False, False, True, False]))
    np.testing.assert_allclose(np.asarray(lvl), [0.45, 0.0, 1.0, 0.5], rtol=1e-6)
    with pytest.raises(ValueError, match="env.regime.assist_weight must be in"):
        make_config("moe", overrides=["env.regime.assist_weight=-1"])


def test_random_steps_stay_finite_and_do_not_recompile(env_batch):
    s = env_batch.state0
    key = jax.random.PRNGKey(5)
    seen = set()
    for i in range(200):
        key, k = jax.random.split(key)
        s = env_batch.step(s, jax.random.normal(k, (BATCH, 29)), env_batch.sampler)
        seen.update(np.asarray(s.info["regime"]).tolist())
        # the pre-reset critic obs (time-out bootstrap) is the state's own obs unless it was reset
        live = np.asarray(s.done) == 0
        np.testing.assert_array_equal(np.asarray(s.info["final_critic_obs"])[live], np.asarray(s.critic_obs)[live])
        assert np.all(np.isfinite(np.asarray(s.obs))) and np.all(np.isfinite(np.asarray(s.critic_obs)))
        assert np.all(np.isfinite(np.asarray(s.reward)))
    assert env_batch.step._cache_size() == 1  # the second and later calls reuse one compile
    assert seen & {TRACKING, RECOVERY}


def test_a_diverged_physics_state_ends_its_episode_with_zero_reward(env_batch):
    """`terminations.diverged`: a finite state faster than DIVERGED_SPEED (here env 0's root
    moving at 1e5 m/s) ends its episode as ``nonfinite`` with every reward term exactly 0; the
    other envs step as before (the shared compiled step, no new compile)."""
    from stablemimic_jax.envs.terminations import DIVERGED_SPEED, diverged

    assert not bool(diverged(jnp.zeros(36), jnp.full(35, DIVERGED_SPEED)))
    assert bool(diverged(jnp.zeros(36), jnp.zeros(35).at[3].set(-1.01 * DIVERGED_SPEED)))
    assert bool(diverged(jnp.zeros(36).at[9].set(jnp.nan), jnp.zeros(35)))
    s0 = env_batch.state0
    s = s0.replace(data=s0.data.replace(qvel=s0.data.qvel.at[0, 0].set(1e5)))
    zero = jnp.zeros((BATCH, 29))
    ref, out = env_batch.step(s0, zero, env_batch.sampler), env_batch.step(s, zero, env_batch.sampler)
    term = {k: np.asarray(v) for k, v in out.info["termination"].items()}
    assert term["nonfinite"][0] and not term["nonfinite"][1:].any()
    assert np.asarray(out.done)[0] == 1 and float(out.reward[0]) == 0.0
    assert all(float(v[0]) == 0.0 for v in out.info["reward_terms"].values())
    np.testing.assert_array_equal(np.asarray(out.reward)[1:], np.asarray(ref.reward)[1:])
    assert env_batch.step._cache_size() == 1


# ------------------------------------------------------------------ a second robot
@pytest.mark.slow  # its own robot, env and compile
def test_toy_23dof_robot_spec_builds_an_env_that_steps():
    """A second RobotSpec (the G1 without its 6 wrist joints, removed from the MJCF with MjSpec)
    and motions with those joint columns dropped: the env, its layout and the networks follow."""
    from stablemimic_jax.learning import networks as N
    from stablemimic_jax.envs import obs
    from stablemimic_jax import paths
    from stablemimic_jax.robots import spec as robot
    from stablemimic_jax.config import EnvConfig
    from stablemimic_jax.envs.env import G1Env
    from stablemimic_jax.motion.library import MotionLibrary, load_motions

    keep = tuple(j for j in g1.JOINT_NAMES if "wrist" not in j)
    spec = robot.joint_subset(g1.SPEC, keep)
    assert spec.num_joints == 23 and spec.mj_model().nu == 23
    idx = [g1.JOINT_NAMES.index(j) for j in keep]
    sub = lambda m: {**m, "joint_pos": m["joint_pos"][:, idx], "joint_vel": m["joint_vel"][:, idx],
                     "joint_names": np.array(keep)}
    lib = lambda files: MotionLibrary.from_motions([sub(m) for m in load_motions(list(files))],
                                                   body_names=spec.key_bodies, robot=spec)
    env = G1Env(lib(paths.DEFAULT_MOTIONS), lib(paths.DEFAULT_GETUP_MOTIONS), EnvConfig(history=2), robot=spec)
    lay = env.layout
    assert lay == obs.make_layout(spec, 2)
    assert (lay.frame_size, lay.actor_size, lay.gate_size) == (52 + 52 + 75, 2 * 179, 2 * 75)
    assert lay.critic_size == 2 * 179 + 14 * 36 + 17 + 6 + 17
    s0 = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    s = s0
    for i in range(5):
        s = step(s, 0.1 * jax.random.normal(jax.random.PRNGKey(i), (23,)), None, s0)
        assert s.obs.shape == (lay.actor_size,) and s.critic_obs.shape == (lay.critic_size,)
        assert np.all(np.isfinite(np.asarray(s.obs))) and np.all(np.isfinite(np.asarray(s.critic_obs)))
        assert np.isfinite(float(s.reward))
    nets = N.make_networks("moe", layout=lay)
    mean, _, aux = nets.actor_apply(nets.init(jax.random.PRNGKey(0)), s.obs[None])
    assert mean.shape == (1, 23) and aux["gate_weights"].shape == (1, 2)
    assert nets.critic_apply(nets.init(jax.random.PRNGKey(0)), s.critic_obs[None]).shape == (1,)


def test_self_contacts_count_the_same_in_mjx_and_c_mujoco():
    """`physics.self_contact_count` (MJX, the env's self-collision term) and
    `physics.mj_self_contact_count` (C MuJoCo) agree on a pose with crossed legs and an arm in the
    torso, and count nothing on the default standing pose."""
    import mujoco
    from mujoco import mjx

    from stablemimic_jax.sim import physics as P

    m = g1.SPEC.mj_model()
    floor = m.geom("floor").id
    mx = P.put_model(m, "jax")
    fwd = jax.jit(mjx.forward)
    joints = list(g1.SPEC.joint_names)
    counts = []
    for pose in ({}, {"left_hip_roll_joint": -0.5, "right_hip_roll_joint": 0.5, "left_shoulder_roll_joint": -1.2}):
        d = mujoco.MjData(m)
        d.qpos[2], d.qpos[3] = 1.0, 1.0
        d.qpos[7:] = g1.SPEC.default_joint_pos
        for name, q in pose.items():
            d.qpos[7 + joints.index(name)] = q
        mujoco.mj_forward(m, d)
        n_mj = P.mj_self_contact_count(d, floor)
        n_mjx = float(P.self_contact_count(fwd(mx, mjx.put_data(m, d)), floor))
        assert n_mj == n_mjx, (pose, n_mj, n_mjx)
        counts.append(n_mj)
    assert counts[0] == 0 and counts[1] >= 2, counts


# ----------------------------------------------------------------------------- observation producers
def _inputs_with_action(env, s):
    x = env._obs_inputs(s)
    rng = np.random.default_rng(0)
    return {**x, "last_action": jnp.asarray(rng.normal(size=env.num_joints), jnp.float32)}


def test_each_observation_block_holds_what_its_name_says(env_batch):
    """The frame built from the layout's producers, block by block against an independent
    computation (tests/obs_semantics.py); the stored frames are these frames."""
    from obs_semantics import check_frame

    env = env_batch.env
    s = jax.tree.map(lambda x: x[0], env_batch.state0)
    x = _inputs_with_action(env, s)
    check_frame(env.layout, env.layout.frame_from(x), x)
    check_frame(env.layout, env.layout.frame_from(x, actor=True), x, actor=True)
    # the critic's newest history frame is this frame (the state's own last action)
    x0 = env._obs_inputs(s)
    np.testing.assert_allclose(np.asarray(s.critic_hist[-1]), np.asarray(env.layout.frame_from(x0)), atol=1e-6)
    # the critic extras in table order: key bodies, floor contact, randomization, regime and timers
    extras = np.asarray(s.critic_obs[env.layout.actor_size:])
    contact = np.asarray(env._geom_lowest_z(s.data) < 0.01, np.float32)
    k = env.layout.critic_size_of("key_bodies")
    np.testing.assert_array_equal(extras[k:k + len(contact)], contact)
    from stablemimic_jax.envs.regimes import REGIME_NAMES
    onehot = extras[-(len(REGIME_NAMES) + 4):-4]
    np.testing.assert_array_equal(onehot, np.eye(len(REGIME_NAMES))[int(s.regime)])


def test_swapping_two_equal_size_producers_is_caught(env_batch):
    """Two proprio blocks of the same size (joint vel, last action) with their producers swapped:
    the sizes all still add up, and the block check names the wrong block."""
    import dataclasses

    from obs_semantics import check_frame

    env = env_batch.env
    lay = env.layout
    by = {b.name: b for b in lay.blocks}
    a, b = by["joint_vel"], by["last_action"]
    assert a.size == b.size
    swap = {a.name: dataclasses.replace(a, produce=b.produce), b.name: dataclasses.replace(b, produce=a.produce)}
    swapped = dataclasses.replace(lay, blocks=tuple(swap.get(x.name, x) for x in lay.blocks))
    assert (swapped.actor_size, swapped.critic_size) == (lay.actor_size, lay.critic_size)
    s = jax.tree.map(lambda x: x[0], env_batch.state0)
    x = _inputs_with_action(env, s)
    with pytest.raises(AssertionError, match="block joint_vel"):
        check_frame(swapped, swapped.frame_from(x), x)


def test_a_producer_of_the_wrong_size_is_an_error(env_batch):
    import dataclasses

    env = env_batch.env
    lay = env.layout
    bad = tuple(dataclasses.replace(b, produce=lambda x: jnp.zeros(3)) if b.name == "joint_vel" else b
                for b in lay.blocks)
    s = jax.tree.map(lambda x: x[0], env_batch.state0)
    with pytest.raises(ValueError, match="'joint_vel': its producer gave shape"):
        dataclasses.replace(lay, blocks=bad).frame_from(env._obs_inputs(s))
