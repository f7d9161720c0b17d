"""Per-env randomization: the reset-state perturbation table and domain randomization.

Reset perturbation (`perturbed_qpos_qvel`, ranges in `config.ResetConfig`): the start state of an
episode is a reference frame with its root pose / velocity and joints perturbed.

Domain randomization: per-env physical parameters, sampled at reset and applied to the nominal
mjx.Model on every step (ranges in `config.RandomizationConfig`).

  friction      floor-contact friction of every robot geom (and the floor's: a contact uses the
                larger friction of its two geoms)
  kp / kd       per-joint scales of the PD gains
  torso com     offset of the torso's centre of mass
  link masses   per-body mass (and inertia) scale, world body fixed
  joint offset  default-pose (encoder) offset seen by the actor

Pushes (random root velocity changes during tracking) are an in-step event: `env.G1Env._physics`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from stablemimic_jax import math as M
from stablemimic_jax.config import RandomizationConfig, ResetConfig
from stablemimic_jax.sim.physics import mjx  # imported quietly (see sim.physics._import_mjx_quietly)


@struct.dataclass
class Randomization:
    """Per-env physical randomization, applied to the nominal mjx.Model inside `step`."""

    friction: jax.Array      # () floor-contact friction coefficient of every robot geom
    kp_scale: jax.Array      # (J,)
    kd_scale: jax.Array      # (J,)
    torso_com: jax.Array     # (3,) offset of the torso's centre of mass
    mass_scale: jax.Array    # (nbody,)
    joint_offset: jax.Array  # (J,) default-pose (encoder) offset seen by the actor


def sample_randomization(rng, rc: RandomizationConfig, mj_model: mujoco.MjModel, robot_geoms, num_joints: int) -> Randomization:
    """One env's draw (`rc`: `config.RandomizationConfig`); nominal values when disabled."""
    nb, nj = mj_model.nbody, num_joints
    if not rc.enabled:
        return Randomization(jnp.asarray(mj_model.geom_friction[robot_geoms[0], 0]),
                             jnp.ones(nj), jnp.ones(nj), jnp.zeros(3), jnp.ones(nb), jnp.zeros(nj))
    k = jax.random.split(rng, 6)
    u = lambda key, lo, hi, shape=(): jax.random.uniform(key, shape, minval=lo, maxval=hi)
    com = jnp.asarray(rc.torso_com)
    return Randomization(
        friction=u(k[0], *rc.friction),
        kp_scale=u(k[1], *rc.kp_scale, (nj,)),
        kd_scale=u(k[2], *rc.kd_scale, (nj,)),
        torso_com=u(k[3], -com, com, (3,)),
        mass_scale=u(k[4], *rc.link_mass_scale, (nb,)).at[0].set(1.0),
        joint_offset=u(k[5], -rc.joint_offset, rc.joint_offset, (nj,)))


def randomized_model(m: mjx.Model, rand: Randomization, torso_body: int, enabled: bool = True) -> mjx.Model:
    """The per-env randomized model (vmapped over envs by the caller's vmap); `m` when disabled."""
    if not enabled:
        return m
    # A contact uses the larger friction of its two geoms: set the floor's too, so the sampled
    # coefficient is the one every robot-floor contact sees.
    fr = m.geom_friction.at[:, 0].set(rand.friction)
    gain = m.actuator_gainprm.at[:, 0].multiply(rand.kp_scale)
    bias = m.actuator_biasprm.at[:, 1].multiply(rand.kp_scale).at[:, 2].multiply(rand.kd_scale)
    ipos = m.body_ipos.at[torso_body].add(rand.torso_com)
    mass = m.body_mass * rand.mass_scale
    inertia = m.body_inertia * rand.mass_scale[:, None]
    # Subtree masses follow the scaled masses: MuJoCo Warp's (and C MuJoCo's) mj_comPos divides by
    # body_subtreemass, MJX jax sums body_mass itself; stale values moved warp's subtree_com by up
    # to 0.17 m. (body_invweight0 / dof_invweight0 / actuator_acc0 stay nominal on every backend,
    # as mj_setConst is not rerun per env.)
    subtree = jnp.asarray(_subtree_matrix(np.asarray(m.body_parentid)), mass.dtype)
    return m.replace(geom_friction=fr, actuator_gainprm=gain, actuator_biasprm=bias,
                     body_ipos=ipos, body_mass=mass, body_inertia=inertia, body_subtreemass=subtree @ mass)


def _subtree_matrix(parent: np.ndarray) -> np.ndarray:
    """(nbody, nbody) 0/1: row b marks the bodies of b's subtree (b included)."""
    n = len(parent)
    s = np.eye(n)
    for c in range(n - 1, 0, -1):  # MuJoCo orders parents before children
        s[parent[c]] += s[c]
    return s


def perturbed_qpos_qvel(rng, ref, rr: ResetConfig, root_key: int, joint_lo, joint_hi):
    """Recovery / tracking reset state from a reference frame (`motion.ReferenceFrame`), perturbed
    by the reset table `rr` (root pose / velocity, joint noise); joints clipped to their range."""
    k = jax.random.split(rng, 5)
    r0 = root_key
    u = lambda key, lim: jax.random.uniform(key, jnp.shape(lim), minval=-jnp.asarray(lim),
                                            maxval=jnp.asarray(lim))
    root_pos = ref["pos"][r0] + u(k[0], jnp.array([rr.pos_xy, rr.pos_xy, rr.pos_z]))
    d_rpy = u(k[1], jnp.array([rr.roll_pitch, rr.roll_pitch, rr.yaw]))
    root_quat = M.normalize(M.quat_mul(M.quat_from_euler(d_rpy[0], d_rpy[1], d_rpy[2]), ref["quat"][r0]))
    lin = ref["lin_vel"][r0] + u(k[2], jnp.array([rr.lin_vel_xy, rr.lin_vel_xy, rr.lin_vel_z]))
    ang_w = ref["ang_vel"][r0] + u(k[3], jnp.array([rr.ang_vel_roll_pitch, rr.ang_vel_roll_pitch,
                                                    rr.ang_vel_yaw]))
    nj = joint_lo.shape[0]
    noise = u(k[4], jnp.full(nj, rr.joint_noise)) if rr.joint_noise_enabled else jnp.zeros(nj)
    joints = jnp.clip(ref["joint_pos"] + noise, joint_lo, joint_hi)
    qpos = jnp.concatenate([root_pos, root_quat, joints])
    qvel = jnp.concatenate([lin, M.quat_rotate_inv(root_quat, ang_w), ref["joint_vel"]])
    return qpos, qvel
