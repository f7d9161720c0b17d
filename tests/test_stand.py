"""The static-standing command (issue 19.6, the paper's extension): ``motions/stand.csv`` through
the motion library and the env of the ``stand`` preset. (The CSV itself: test_default_motions;
the preset: test_train; its evaluation: test_evaluate_cli.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stablemimic_jax import config as Cfg
from stablemimic_jax.paths import STAND_MOTION
from stablemimic_jax.robots import g1

BATCH = 8
STEPS = 25  # 0.5 s at 50 Hz, before the first domain-randomization push (>= 1 s)
# The preset with the reset perturbation table zeroed, so tracking resets start exactly on the
# reference (everything else, noise and domain randomization included, is the preset's).
EXACT_RESET = [f"env.reset.{k}=0" for k in ("pos_xy", "pos_z", "roll_pitch", "yaw", "lin_vel_xy", "lin_vel_z",
                                             "ang_vel_roll_pitch", "ang_vel_yaw")] + [
    "env.reset.joint_noise_enabled=false"]


def test_stand_clip_through_the_motion_library():
    """Loads as any command clip (30 -> 50 fps); its reference is constant: the default pose,
    still, upright."""
    from stablemimic_jax.motion import library as motion

    (m,) = motion.load_motions([STAND_MOTION])
    lib = motion.MotionLibrary.from_motions([m], body_names=g1.KEY_BODIES)
    assert lib.clip_names == ("stand",) and lib.fps == 50.0 and int(lib.lengths[0]) >= 21 * 50
    ref = lib.reference(jnp.arange(int(lib.lengths[0])))
    np.testing.assert_allclose(ref.joint_pos, np.broadcast_to(g1.DEFAULT_JOINT_POS, ref.joint_pos.shape), atol=1e-6)
    for a in (ref.pos, ref.quat):
        np.testing.assert_allclose(a, np.broadcast_to(a[0], a.shape), atol=1e-6)
    for a in (ref.joint_vel, ref.lin_vel, ref.ang_vel):
        np.testing.assert_allclose(a, 0.0, atol=1e-5)
    np.testing.assert_allclose(ref.quat[0, g1.KEY_BODIES.index("pelvis")], [1, 0, 0, 0], atol=1e-6)


@pytest.fixture(scope="module")
def stand_env():
    """The stand preset's env (smoke size, exact resets), jitted at batch BATCH, and its first
    states. One compile for this module."""
    from stablemimic_jax.envs.env import G1Env
    from stablemimic_jax.learning.common import load_libraries

    cfg = Cfg.make_config("stand", "smoke", EXACT_RESET)
    env = G1Env(*load_libraries(cfg), cfg.env)
    sampler = env.init_sampler()
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None)))
    # seed 1: both tracking and recovery resets in the batch (recovery_fraction 0.5)
    state = reset(jax.random.split(jax.random.PRNGKey(1), BATCH), sampler)
    states = [state]
    zero = jnp.zeros((BATCH, env.num_joints))
    for _ in range(STEPS):
        state = step(state, zero, sampler)
        states.append(state)
    return cfg, env, states


def test_env_resets_and_steps_on_the_stand_command(stand_env):
    cfg, env, states = stand_env
    s0 = states[0]
    assert env.cmd.clip_names == ("stand",) and cfg.env.reset.recovery_fraction == 0.5
    tracking = np.asarray(s0.regime) == 0
    assert tracking.any() and (~tracking).any(), np.asarray(s0.regime)
    for s in states[1:]:
        assert np.isfinite(np.asarray(s.reward)).all()
        assert np.isfinite(np.asarray(s.info["k_cmd"])).all() and np.isfinite(np.asarray(s.obs)).all()
    # a tracking reset stands on the reference: lowest geom on the floor (+ the 2 mm reset lift)
    low = jax.vmap(env._geom_lowest_z)(s0.data).min(axis=1)
    np.testing.assert_allclose(np.asarray(low)[tracking], cfg.env.reset.floor_margin, atol=0.005)


def test_default_pose_targets_track_the_stand_command(stand_env):
    """Action 0 (PD targets = the default pose = the reference) on a tracking reset: the command
    kernel starts at its maximum and stays near it over the first steps (the standing pose is
    reachable), and no episode ends in 0.5 s. PD alone does not balance: the robot sags ~2 cm
    under gravity and tips forward within ~1.5 s (plain MuJoCo, zero policy); holding the pose
    is the policy's job."""
    cfg, env, states = stand_env
    tracking = np.asarray(states[0].regime) == 0
    kmax = cfg.env.rewards.kernel.total_weight
    k = np.stack([np.asarray(s.info["k_cmd"]) for s in states[1:]])[:, tracking] / kmax
    assert k[0].min() > 0.98 and k[:5].min() > 0.9 and k.min() > 0.75, k.min(axis=1)
    assert not np.asarray([np.asarray(s.done)[tracking] for s in states[1:]]).any()
