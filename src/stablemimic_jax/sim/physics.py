"""The physics backend in one place: step (n substeps), forward kinematics and contacts, for MJX
(``impl="jax"`` or ``"warp"``, inside jit) and for C MuJoCo (the CPU evaluator and render).

MJX functions are pure (``data -> data``); the ``mj_*`` ones update a `mujoco.MjData` in place.
`positions_and_velocities` is what both use after the substeps, so the observation of a state is
computed from the same quantities (MuJoCo's mj_kinematics, mj_comPos, mj_comVel).
The env picks the MJX implementation from ``EnvConfig.physics_impl``.

Warp (``impl="warp"``, MJX's vendored MuJoCo Warp, warp-lang 1.18.0; docs/warp_backend.md):
  * budgets: contacts are one table for all worlds (``naconmax``, the env's
    ``warp_contacts_per_env`` x its env count), constraint rows are per world (``njmax``);
    `warp_budget` sizes both. Going over is flagged per world in ``data._impl.overflow``;
    `step` clears the flags before the substeps and `overflow` reads this step's budget bits,
    which the env puts into ``info["physics_overflow"]`` and the trainer logs (never silent).
  * the contact table is not per env under vmap (``contact__*`` hold every world's contacts);
    `self_contact_count` reads each world's own contacts through its constraint rows.
  * merging two states (auto-reset) must use `where` (MJX's ``Data.where``), not a tree map.
  * ``mjx.com_vel`` is JAX-only; `com` computes cvel from ``cdof`` and ``qvel`` (mj_comVel's sum).
  * all randomized model fields (geom_friction, actuator_gainprm / biasprm, body_ipos,
    body_mass, body_inertia) are per-world fields in MuJoCo Warp, so a vmapped per-env model
    batches as under jax.
"""

from __future__ import annotations

import contextlib
import io
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax.config import CHOICES, check_choice, choice_error


def _import_mjx_quietly():
    """``mujoco.mjx`` prints "Failed to import warp" / "... mujoco_warp" on stdout at import on a
    machine without NVIDIA Warp. That is only news for ``physics_impl="warp"``: the lines are
    kept (``WARP_IMPORT_MESSAGE``) and named by ``impl_unavailable("warp")``."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as m
    return m, buf.getvalue().strip()


mjx, WARP_IMPORT_MESSAGE = _import_mjx_quietly()  # env.py / randomization.py import mjx from here

IMPLS = CHOICES["env.physics_impl"]
# Warp on its CPU device is allowed only when this is "1" (MJX supports it; for debugging, slow).
WARP_CPU_ENV = "STABLEMIMIC_WARP_CPU"

# MuJoCo Warp's overflow bitmask (mujoco_warp/_src/types.py OverflowType; tests check these
# against it where warp is installed). Budget bits: state past a buffer is dropped, so they are
# counted as errors. ITERATIONS (1 << 9) and LS_ITERATIONS (1 << 10) only say the solver used all
# its (deliberately few: scene.xml) iterations, which the jax backend also does silently.
OVERFLOW_BITS = {"nefc": 1 << 0, "njmax_nnz": 1 << 1, "broadphase": 1 << 2, "narrowphase": 1 << 3,
                 "ccd": 1 << 4, "hfield": 1 << 5, "contact_match": 1 << 6, "nvmax": 1 << 7,
                 "epa_horizon": 1 << 8, "tactile": 1 << 11}
BUDGET_OVERFLOW_MASK = sum(OVERFLOW_BITS.values())


class Contacts(NamedTuple):
    """Candidate contacts of one state: geom pairs (n, 2), signed distance (n,) (negative:
    penetration) and whether each row is a live contact (n,) bool."""

    geom: jax.Array
    dist: jax.Array
    valid: jax.Array


class WarpBudget(NamedTuple):
    """MuJoCo Warp buffer sizes: ``naconmax`` contacts over all worlds, ``njmax`` constraint rows
    per world."""

    naconmax: int
    njmax: int


# ====================================================================== backend
def impl_unavailable(impl: str) -> str | None:
    """Why ``env.physics_impl=impl`` cannot run here (one line), or None when it can."""
    if impl not in IMPLS:
        return choice_error("env.physics_impl", impl) + " (MJX)"
    if impl == "jax":
        return None
    from mujoco.mjx import warp as mjxw  # the module MJX itself checks (WARP_INSTALLED)

    if not mjxw.WARP_INSTALLED:
        return ("env.physics_impl=warp needs warp-lang==1.18.0, which is not importable here "
                "(pip install -e '.[warp]'; offline: python tools/wheel_parts.py install PARTS_DIR; "
                "docs/warp_backend.md)" + (f"; MJX said: {'; '.join(WARP_IMPORT_MESSAGE.splitlines())}"
                                           if WARP_IMPORT_MESSAGE else ""))
    try:
        cuda = jax.devices("cuda")
    except RuntimeError:
        cuda = []
    if not cuda and os.environ.get(WARP_CPU_ENV) != "1":
        return (f"env.physics_impl=warp needs a CUDA device; jax sees only "
                f"{', '.join(sorted({d.platform for d in jax.devices()}))} "
                f"(set {WARP_CPU_ENV}=1 to run Warp's CPU device: debugging only, slow)")
    return None


def check_impl(impl: str) -> None:
    """ValueError with the one-line reason unless ``impl`` can run here."""
    reason = impl_unavailable(impl)
    if reason is not None:
        raise ValueError(reason)


def warp_budget(mj_model: mujoco.MjModel, num_envs: int, contacts_per_env: int, njmax: int = 0) -> WarpBudget:
    """Budgets for ``num_envs`` worlds: ``contacts_per_env`` contacts each; ``njmax`` rows per world,
    0: room for that many contacts at the model's largest contact dimension (pyramidal cone:
    2 (condim - 1) rows, elliptic: condim, frictionless: 1) plus every joint limit, dof friction
    loss and equality row at once."""
    if num_envs < 1 or contacts_per_env < 1 or njmax < 0:
        raise ValueError(f"warp budget needs num_envs >= 1, contacts_per_env >= 1, njmax >= 0; got "
                         f"{num_envs}, {contacts_per_env}, {njmax}")
    if njmax == 0:
        condims = list(mj_model.geom_condim) + list(mj_model.pair_dim)
        dim = max(condims) if condims else 1
        elliptic = mj_model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
        rows = dim if elliptic or dim == 1 else 2 * (dim - 1)
        eq_rows = {mujoco.mjtEq.mjEQ_CONNECT: 3, mujoco.mjtEq.mjEQ_WELD: 6}
        neq = sum(eq_rows.get(int(t), 1) for t in mj_model.eq_type)
        njmax = (contacts_per_env * rows + int(np.sum(mj_model.jnt_limited))
                 + int(np.sum(mj_model.dof_frictionloss > 0)) + neq)
    return WarpBudget(naconmax=int(contacts_per_env * num_envs), njmax=int(njmax))


# ====================================================================== MJX
def put_model(mj_model: mujoco.MjModel, impl: str = "jax", graph_mode: str = "default") -> mjx.Model:
    """``graph_mode`` (warp only): "default" (MJX's choice) or a ``warp.JaxCallableGraphMode`` name."""
    check_impl(impl)
    check_choice("env.warp_graph_mode", graph_mode)
    if impl != "warp" or graph_mode == "default":
        model = mjx.put_model(mj_model, impl=impl)
    else:
        from mujoco.mjx import warp as mjxw

        model = mjx.put_model(mj_model, impl=impl, graph_mode=getattr(mjxw.types.GraphMode, graph_mode.upper()))
    if impl == "warp":
        # Print only budget overflows: the iteration-limit warning would fire on most steps.
        model = model.tree_replace({"opt._impl.warn_overflow": BUDGET_OVERFLOW_MASK})
    return model


def make_data(model: mjx.Model, mj_model: mujoco.MjModel | None = None,
              budget: WarpBudget | None = None) -> mjx.Data:
    """A fresh mjx.Data of ``model``; warp builds it from ``mj_model`` with ``budget``."""
    if model.impl != mjx.Impl.WARP:
        return mjx.make_data(model)
    if mj_model is None or budget is None:
        raise ValueError("make_data for impl='warp' needs the mujoco.MjModel and a WarpBudget")
    return mjx.make_data(mj_model, impl="warp", naconmax=budget.naconmax, njmax=budget.njmax)


def is_warp(data: mjx.Data) -> bool:
    return data.impl == mjx.Impl.WARP


def step(model: mjx.Model, data: mjx.Data, n_substeps: int) -> mjx.Data:
    """``n_substeps`` physics steps (one lax.scan). Warp: the overflow flags are cleared first,
    so `overflow` afterwards reports this call's substeps only."""
    if is_warp(data):
        data = data.tree_replace({"_impl.overflow": jnp.zeros_like(data._impl.overflow)})

    def substep(d, _):
        return mjx.step(model, d), None

    data, _ = jax.lax.scan(substep, data, None, length=n_substeps)
    return data


def overflow(data: mjx.Data) -> jax.Array:
    """This world's budget-overflow bits since the last `step` began (int32; always 0 for jax)."""
    if not is_warp(data):
        return jnp.zeros((), jnp.int32)
    return (data._impl.overflow & BUDGET_OVERFLOW_MASK).astype(jnp.int32)


def where(done: jax.Array, new: mjx.Data, old: mjx.Data) -> mjx.Data:
    """``new`` where ``done`` else ``old``. Warp's shared contact table stays ``old``'s (MJX's
    ``Data.where``; a tree map would give every env its own copy and break the next step)."""
    return old.where(done, new)


def kinematics(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Body and geom poses of the current qpos (mj_kinematics)."""
    return mjx.kinematics(model, data)


def com(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Subtree centres of mass and body velocities (mj_comPos, mj_comVel) of the current state."""
    data = mjx.com_pos(model, data)
    if not is_warp(data):
        return mjx.com_vel(model, data)
    # mjx.com_vel is JAX-only. mj_comVel's cvel is cvel[parent] + sum of the body's cdof * qvel,
    # i.e. the sum over every ancestor dof: MuJoCo Warp's own ancestor mask. (cdof_dot, the
    # other output of mj_comVel, is not used outside the physics step.)
    mask = model._impl.body_isdofancestor[:, : model.nv].astype(data.cdof.dtype)
    return data.replace(cvel=mask @ (data.cdof * data.qvel[:, None]))


def positions_and_velocities(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Body poses and velocities of the current (qpos, qvel): mj_kinematics, mj_comPos, mj_comVel.
    Called after the substeps so observations describe the successor state."""
    return com(model, kinematics(model, data))


_CONTACT_EFC = (mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS, mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL,
                mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC)


def contacts(data: mjx.Data) -> Contacts:
    """The contacts of this world found by the last collision pass of ``data`` (MJX jax or warp).

    jax: the per-env fixed-size table, every row a candidate. warp: the table holds every world's
    contacts, so under vmap a world cannot pick its own rows by ``contact__worldid``; its
    constraint rows name them instead (``efc__id`` = contact index, one row block per contact,
    first row = ``contact__efc_address[:, 0]``). A contact gets rows only when active
    (dist < margin - gap), which every penetrating contact is.
    """
    impl = data._impl
    if hasattr(impl, "contact"):
        c = impl.contact
        return Contacts(c.geom, c.dist, jnp.ones(c.dist.shape, bool))
    rows = jnp.arange(impl.efc__id.shape[-1])
    nefc = jnp.minimum(impl.nefc, impl.efc__id.shape[-1])
    con = jnp.clip(impl.efc__id, 0, impl.contact__geom.shape[0] - 1)
    is_contact = jnp.isin(impl.efc__type, jnp.asarray([int(t) for t in _CONTACT_EFC]))
    first = impl.contact__efc_address[con, 0] == rows
    valid = (rows < nefc) & is_contact & first
    return Contacts(impl.contact__geom[con], impl.contact__dist[con], valid)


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
