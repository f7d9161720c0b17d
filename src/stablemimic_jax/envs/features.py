"""Robot view and observation features: pure functions shared by the env, the plain-MuJoCo
evaluator and the renderer (same code for MJX and MuJoCo state arrays).

  robot view          key-body world poses / velocities and the root / joint state (`robot_view`)
  actor blocks        command (ref joint pos / vel, ref anchor orientation 6D) and proprio
                      (ang vel, projected gravity, joint pos - default, joint vel, last action);
                      the layout is `obs.ObsLayout`
  critic body block   key bodies x 36 features in the robot anchor frame (`obs.KEY_BODY_FEATURES`)
  geom extent         robot collision geoms' radius / capsule half-length and their lowest point
                      (floor contact features, reset lift above the floor, evaluator falls)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax import math as M


def robot_geom_extent(m: mujoco.MjModel, floor_name: str = "floor"):
    """Robot collision geoms (all but the floor) with each one's radius and capsule half-length
    (0 for spheres): the inputs of `lowest_geom_z`."""
    floor = m.geom(floor_name).id
    geoms = np.array([g for g in range(m.ngeom) if g != floor])
    half = np.where(m.geom_type[geoms] == int(mujoco.mjtGeom.mjGEOM_CAPSULE), m.geom_size[geoms, 1], 0.0)
    return geoms, m.geom_size[geoms, 0].astype(np.float32), half.astype(np.float32)


def lowest_geom_z(center_z, zaxis_z, radius, half_length):
    """Lowest world z of spheres and capsules from their centre height and the z component of
    their axis (numpy or jnp arrays: shared by the env and the plain-MuJoCo evaluator)."""
    return center_z - radius - half_length * abs(zaxis_z)


def robot_view(qpos, qvel, xpos, xquat, cvel, subtree_com, key_body_ids, root_body) -> dict:
    """Key-body world poses and velocities from MuJoCo state arrays (MJX or plain MuJoCo)."""
    kb = jnp.asarray(key_body_ids)
    pos = xpos[kb]
    ang = cvel[kb, :3]
    lin_c = cvel[kb, 3:]
    # cvel is the spatial velocity at the root subtree's centre of mass; move it to body origins.
    offset = pos - subtree_com[root_body]
    lin = lin_c + jnp.cross(ang, offset)
    return dict(pos=pos, quat=xquat[kb], lin_vel=lin, ang_vel=ang, root_pos=qpos[:3], root_quat=qpos[3:7],
                root_lin_vel=qvel[:3], root_ang_vel_b=qvel[3:6], joint_pos=qpos[7:], joint_vel=qvel[6:])


def command_features(ref: dict, view: dict, anchor: int) -> jax.Array:
    """Command block (64 for the G1) = ref joint pos J, ref joint vel J, ref anchor orientation in the
    robot anchor frame (6D)."""
    rel = M.quat_mul(M.quat_conj(view["quat"][anchor]), ref["quat"][anchor])
    return jnp.concatenate([ref["joint_pos"], ref["joint_vel"], M.rot6d(rel)])


def proprio_features(view: dict, last_action, default_pos) -> jax.Array:
    """Proprio block (93 for the G1) = base ang vel 3, projected gravity 3, joint pos - default J,
    joint vel J, last action J."""
    return jnp.concatenate([view["root_ang_vel_b"], M.projected_gravity(view["root_quat"]),
                            view["joint_pos"] - default_pos, view["joint_vel"], last_action])


def critic_body_features(view: dict, cmd: dict, get: dict, anchor: int) -> jax.Array:
    """Key bodies x 36 features in the robot anchor frame (`obs.KEY_BODY_FEATURES`)."""
    qa = view["quat"][anchor]
    pa = view["pos"][anchor]
    to_a = lambda v: M.quat_rotate_inv(qa[None], v)
    ori = lambda q: M.rot6d(M.quat_mul(M.quat_conj(qa)[None], q))
    feats = [to_a(view["pos"] - pa), ori(view["quat"]), to_a(view["lin_vel"]), to_a(view["ang_vel"]),
             to_a(cmd["pos"] - pa), ori(cmd["quat"]), to_a(cmd["lin_vel"]),
             to_a(get["pos"] - pa), ori(get["quat"])]
    return jnp.concatenate(feats, axis=-1).reshape(-1)
