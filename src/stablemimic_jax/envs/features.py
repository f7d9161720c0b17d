"""Robot view and observation features: pure functions shared by the env, the plain-MuJoCo
evaluator and the renderer (same code for MJX and MuJoCo state arrays).

  robot view          key-body world poses / velocities and the root / joint state (`robot_view`)
  block producers     one function per observation block, named by the block in `obs.make_layout`
                      (the layout builds the frames and the critic extras from them): command /
                      get-up (`RefFeature`: ref joint pos / vel, ref anchor orientation 6D), proprio
                      (ang vel, projected gravity, joint pos - default, joint vel, last action),
                      critic extras (key bodies, floor contact, randomization, regime and timers)
  critic body block   key bodies x 36 features in the robot anchor frame (`obs.KEY_BODY_FEATURES`)
  geom extent         robot collision geoms' radius / capsule half-length and their lowest point
                      (floor contact features, reset lift above the floor, evaluator falls)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax import math as M
from stablemimic_jax.envs.regimes import REGIME_NAMES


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


# ====================================================================== block producers
# Each observation block of `obs.make_layout` names its producer: a function of the step's
# observation inputs ``x`` (a dict), returning the block's vector. The frame inputs (env and
# evaluator): ``view`` (`robot_view`), ``command`` and ``getup`` (reference frames: joint_pos,
# joint_vel, quat, pos, lin_vel per key body), ``anchor`` (key index), ``last_action``,
# ``default_joint_pos``. The critic extras (env only) also read ``geom_lowest_z``, ``rand``
# (`randomization.Randomization`), ``regime``, ``alpha``, ``recovery_error_timer``,
# ``getup_phase``, ``command_phase``.
FLOOR_CONTACT_M = 0.01  # a collision geom this close to the floor counts as touching it


@dataclasses.dataclass(frozen=True)
class RefFeature:
    """A reference block: ``feature`` of the reference ``source`` ("command" or "getup")."""

    source: str
    feature: str  # "joint_pos", "joint_vel" or "anchor_ori_6d" (in the robot anchor frame)

    def __call__(self, x: dict) -> jax.Array:
        ref = x[self.source]
        if self.feature == "anchor_ori_6d":
            a = x["anchor"]
            return M.rot6d(M.quat_mul(M.quat_conj(x["view"]["quat"][a]), ref["quat"][a]))
        return ref[self.feature]


def base_ang_vel(x: dict) -> jax.Array:
    return x["view"]["root_ang_vel_b"]


def projected_gravity(x: dict) -> jax.Array:
    return M.projected_gravity(x["view"]["root_quat"])


def joint_pos_rel(x: dict) -> jax.Array:
    return x["view"]["joint_pos"] - x["default_joint_pos"]


def joint_vel(x: dict) -> jax.Array:
    return x["view"]["joint_vel"]


def last_action(x: dict) -> jax.Array:
    return x["last_action"]


def key_bodies(x: dict) -> jax.Array:
    return critic_body_features(x["view"], x["command"], x["getup"], x["anchor"])


def floor_contact(x: dict) -> jax.Array:
    return (x["geom_lowest_z"] < FLOOR_CONTACT_M).astype(jnp.float32)


def randomization(x: dict) -> jax.Array:
    r = x["rand"]
    return jnp.concatenate([r.friction[None], jnp.mean(r.kp_scale)[None], jnp.mean(r.kd_scale)[None], r.torso_com])


def regime_and_timers(x: dict) -> jax.Array:
    """`obs.REGIME_AND_TIMER_FEATURES` = base lin vel (pelvis frame) 3, root height 1, command
    anchor pos in the anchor frame 3, get-up anchor pos in the anchor frame 3, regime one-hot,
    transition alpha 1, recovery error timer 1, get-up phase 1, command phase 1."""
    view, a = x["view"], x["anchor"]
    base_lin = M.quat_rotate_inv(view["root_quat"], view["root_lin_vel"])
    cmd_pos = M.quat_rotate_inv(view["quat"][a], x["command"]["pos"][a] - view["pos"][a])
    get_pos = M.quat_rotate_inv(view["quat"][a], x["getup"]["pos"][a] - view["pos"][a])
    onehot = jax.nn.one_hot(x["regime"], len(REGIME_NAMES))
    return jnp.concatenate([base_lin, view["root_pos"][2:3], cmd_pos, get_pos, onehot, x["alpha"][None],
                            x["recovery_error_timer"][None], x["getup_phase"][None],
                            x["command_phase"][None]]).astype(jnp.float32)
