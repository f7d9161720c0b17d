"""A second, small robot (tests/toy_robot/) through every robot-specific part: the motion
pipeline (CSV layout -> 50 Hz FK motion, get-up signals), the env (reset, step), the evaluator
(a closed-loop rollout in plain MuJoCo) and a checkpoint round trip whose config names the robot."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toy_robot import toy_csv, toy_spec


@pytest.fixture(scope="module")
def toy():
    return toy_spec()


@pytest.fixture(scope="module")
def toy_motion(toy):
    from stablemimic_jax.motion.convert import convert

    return convert(toy_csv(), name="toy_swing", robot=toy)


def test_motion_pipeline_follows_the_spec(toy, toy_motion):
    from stablemimic_jax.motion import io as MIO
    from stablemimic_jax.motion.getup_segments import _segment_signals
    from stablemimic_jax.motion.library import MotionLibrary

    m = toy_motion
    assert MIO.csv_columns(toy) == 9 and m["joint_pos"].shape[1] == 2
    assert tuple(m["joint_names"]) == toy.joint_names and tuple(m["body_names"]) == MIO.model_body_names(toy)
    assert float(m["fps"][0]) == 50.0 and len(m["joint_pos"]) == 66  # (40 - 1) / 30 s at 50 Hz
    np.testing.assert_allclose(m["body_pos_w"][:, 0, 2], 0.45, atol=1e-6)  # the base, as the CSV says
    with pytest.raises(MIO.MotionFormatError, match=r"shape \(T, 9\)"):
        MIO.check_frames(np.zeros((5, 36)), "g1-sized", toy)
    sig = _segment_signals(MIO.validate_motion(m, "toy", "toy", robot=toy), toy)
    np.testing.assert_allclose(sig["height"], 0.45, atol=1e-6)
    lib = MotionLibrary.from_motions([m], body_names=toy.key_bodies, robot=toy)
    assert lib.joint_pos.shape == (66, 2)


def test_env_steps_the_toy_robot(toy, toy_motion):
    from stablemimic_jax.config import EnvConfig
    from stablemimic_jax.envs.env import G1Env
    from stablemimic_jax.motion.library import MotionLibrary

    lib = MotionLibrary.from_motions([toy_motion], body_names=toy.key_bodies, robot=toy)
    env = G1Env(lib, lib, EnvConfig(robot="toy3"))  # the robot from the config's name
    assert env.robot is toy
    lay = env.layout
    assert lay.frame_size == 2 * (2 + 2 + 6) + 3 + 3 + 3 * 2  # command, get-up, proprio
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    s = jax.jit(env.step)(s, jnp.zeros(2))
    assert s.obs.shape == (lay.actor_size,) and s.critic_obs.shape == (lay.critic_size,)
    assert np.all(np.isfinite(np.asarray(s.critic_obs)))
    assert set(s.info["termination"]) >= {"tracking_anchor_height", "tracking_ee_height"}


def test_evaluator_runs_the_toy_robot(toy, toy_motion):
    from stablemimic_jax.evaluation import runner as ev

    ref = ev.Reference.from_motion(toy_motion, toy)
    runner = ev.Runner(ev.ZeroPolicy(toy), [ref], robot=toy)
    rec = runner.rollout(ref, 0, 3)
    assert rec["key_pos"].shape == (4, 3, 3) and rec["joint_pos"].shape[-1] == 2
    np.testing.assert_allclose(rec["key_pos"][0, 0], toy_motion["body_pos_w"][0, 0], atol=2e-3)  # starts on the ref


def test_checkpoint_round_trip_names_the_robot(toy, toy_motion, tmp_path):
    from stablemimic_jax.config import config_from_dict, config_to_dict, make_config
    from stablemimic_jax.learning.ppo import Trainer
    from stablemimic_jax.motion.library import MotionLibrary
    from stablemimic_jax.runs.checkpoint import checkpoint_config, load_checkpoint_params, save_checkpoint

    cfg = make_config("moe", "smoke")
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, robot="toy3"),
                              ppo=dataclasses.replace(cfg.ppo, num_envs=2, minibatches=1, rollout_steps=2))
    assert config_from_dict(config_to_dict(cfg)) == cfg
    lib = MotionLibrary.from_motions([toy_motion], body_names=toy.key_bodies, robot=toy)
    tr = Trainer(cfg, lib, lib)  # the robot from the config's name
    assert tr.env.robot is toy
    ts = tr.init(0, warmup=False)
    save_checkpoint(tmp_path, ts, cfg)
    assert checkpoint_config(tmp_path).env.robot == "toy3"
    kind, params, norm, _ = load_checkpoint_params(tmp_path)  # shapes from the toy's layout
    assert kind == "moe"
    for a, b in zip(jax.tree.leaves(params["actor"]), jax.tree.leaves(ts.params["actor"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert norm["actor"].mean.shape == (tr.env.layout.actor_size,)
