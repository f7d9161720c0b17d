"""The physics backend in one place: step (n substeps), forward kinematics and contacts, for MJX
(``impl="jax"`` or ``"warp"``, inside jit) and for C MuJoCo (the CPU evaluator and render).

MJX functions are pure (``data -> data``); the ``mj_*`` ones update a `mujoco.MjData` in place.
`positions_and_velocities` is what both use after the substeps, so the observation of a state is
computed from the same quantities (MuJoCo's mj_kinematics, mj_comPos, mj_comVel).
The env picks the MJX implementation from ``EnvConfig.physics_impl``.
"""

from __future__ import annotations

import contextlib
import io
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


def _import_mjx_quietly():
    """``mujoco.mjx`` prints "Failed to import warp" / "... mujoco_warp" on stdout at import on a
    machine without NVIDIA Warp. That is only news for ``physics_impl="warp"``: the lines are
    kept (``WARP_IMPORT_MESSAGE``) and shown by ``put_model(impl="warp")``."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as m
    return m, buf.getvalue().strip()


mjx, WARP_IMPORT_MESSAGE = _import_mjx_quietly()  # env.py / randomization.py import mjx from here

IMPLS = ("jax", "warp")


class Contacts(NamedTuple):
    """Candidate contacts of one state: geom pairs (n, 2), signed distance (n,) (negative:
    penetration) and whether each row is a live contact (n,) bool."""

    geom: jax.Array
    dist: jax.Array
    valid: jax.Array


# ====================================================================== MJX
def put_model(mj_model: mujoco.MjModel, impl: str = "jax") -> mjx.Model:
    if impl not in IMPLS:
        raise ValueError(f"physics impl must be one of {IMPLS}, got {impl!r}")
    if impl == "warp" and WARP_IMPORT_MESSAGE:
        from mujoco.mjx import warp as mjx_warp
        if not mjx_warp.WARP_INSTALLED:
            raise ValueError("env.physics_impl=warp needs NVIDIA Warp, which did not import here ("
                             + "; ".join(WARP_IMPORT_MESSAGE.splitlines()) + ")")
    return mjx.put_model(mj_model, impl=impl)


def make_data(model: mjx.Model) -> mjx.Data:
    return mjx.make_data(model)


def step(model: mjx.Model, data: mjx.Data, n_substeps: int) -> mjx.Data:
    """``n_substeps`` physics steps (one lax.scan)."""
    def substep(d, _):
        return mjx.step(model, d), None

    data, _ = jax.lax.scan(substep, data, None, length=n_substeps)
    return data


def kinematics(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Body and geom poses of the current qpos (mj_kinematics)."""
    return mjx.kinematics(model, data)


def com(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Subtree centres of mass and body velocities (mj_comPos, mj_comVel) of the current state."""
    return mjx.com_vel(model, mjx.com_pos(model, data))


def positions_and_velocities(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Body poses and velocities of the current (qpos, qvel): mj_kinematics, mj_comPos, mj_comVel.
    Called after the substeps so observations describe the successor state."""
    return com(model, kinematics(model, data))


def contacts(data: mjx.Data) -> Contacts:
    """The contacts found by the last collision pass of ``data`` (MJX jax or warp)."""
    impl = data._impl
    if hasattr(impl, "contact"):  # jax: a fixed-size table, every row a candidate
        c = impl.contact
        return Contacts(c.geom, c.dist, jnp.ones(c.dist.shape, bool))
    geom, dist = impl.contact__geom, impl.contact__dist  # warp
    n = getattr(impl, "nacon", None)
    valid = jnp.ones(dist.shape, bool) if n is None else jnp.arange(dist.shape[0]) < jnp.reshape(n, (-1,))[0]
    return Contacts(geom, dist, valid)


def self_contact_count(data: mjx.Data, floor_geom: int) -> jax.Array:
    """Touching (penetrating) contact pairs that do not involve the floor."""
    c = contacts(data)
    is_self = (c.geom[:, 0] != floor_geom) & (c.geom[:, 1] != floor_geom) & c.valid
    return jnp.sum((is_self & (c.dist < 0.0)).astype(jnp.float32))


# ====================================================================== C MuJoCo (in place)
def mj_step(model: mujoco.MjModel, data: mujoco.MjData, n_substeps: int = 1) -> None:
    mujoco.mj_step(model, data, nstep=n_substeps)


def mj_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    mujoco.mj_kinematics(model, data)


def mj_positions_and_velocities(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """As `positions_and_velocities`, in place on a `mujoco.MjData`."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_comVel(model, data)


def mj_contacts(data: mujoco.MjData) -> Contacts:
    c = data.contact
    n = data.ncon
    return Contacts(np.asarray(c.geom[:n]), np.asarray(c.dist[:n]), np.ones(n, bool))


def mj_self_contact_count(data: mujoco.MjData, floor_geom: int) -> float:
    c = mj_contacts(data)
    is_self = (c.geom[:, 0] != floor_geom) & (c.geom[:, 1] != floor_geom)
    return float(np.sum(is_self & (c.dist < 0.0)))
