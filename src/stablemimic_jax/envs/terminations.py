"""The tracking terminations as a table of named terms (mjlab's ``DoneTerm``, like `rewards`).

A term is a name, an error function of the step's successor state against the live command,
and the threshold its error must not pass (``env.regime.<threshold>`` in the config). A tracking
episode ends when any term's error passes its threshold; each term's count per rollout is logged
as ``term/<name>`` (with the regime-level ends ``recovery_timeout``, ``recovery_success``,
``time_out``, ``nonfinite``: `TERMINATION_CAUSES`; ``nonfinite`` is `diverged`). Adding a
termination is one entry in `termination_terms` and one threshold field in `config.RegimeConfig`.

BeyondMimic's three, in the tracking regime only:
  tracking_anchor_height  |z_ref - z_robot| of the anchor body                     > 0.25 m
  tracking_anchor_ori     |g_z(ref) - g_z(robot)| of the anchor's projected gravity > 0.8
  tracking_ee_height      |z_ref - z_robot| of each end-effector (reference placed
                          relative to the robot's anchor, `kernels.relative_ref_positions`) > 0.25 m
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from stablemimic_jax import math as M
from stablemimic_jax.config import RegimeConfig
from stablemimic_jax.envs.kernels import relative_ref_positions


class TerminationContext(NamedTuple):
    """What a term may read (one env, successor state of the step)."""

    view: dict               # `features.robot_view` of the successor state
    cmd: dict                # the live command's reference frame (key bodies)
    anchor: int              # key index of the anchor body
    ee_keys: tuple           # key indices of the end-effectors


@dataclass(frozen=True)
class DoneTerm:
    name: str
    error: Callable[[TerminationContext], jax.Array]  # () or (n,) error; the term fires where any > threshold
    threshold: float


def anchor_height_error(c: TerminationContext):
    a = c.anchor
    return jnp.abs(c.cmd["pos"][a, 2] - c.view["pos"][a, 2])


def anchor_gravity_error(c: TerminationContext):
    a = c.anchor
    return jnp.abs(M.projected_gravity(c.cmd["quat"][a])[2] - M.projected_gravity(c.view["quat"][a])[2])


def ee_height_error(c: TerminationContext):
    rel_ref = relative_ref_positions(c.view, c.cmd, c.anchor)
    ee = jnp.asarray(c.ee_keys)
    return jnp.abs(rel_ref[ee, 2] - c.view["pos"][ee, 2])


def termination_terms(rg: RegimeConfig) -> tuple[DoneTerm, ...]:
    """The tracking termination table (order = logging order)."""
    return (
        DoneTerm("tracking_anchor_height", anchor_height_error, rg.anchor_height_error),
        DoneTerm("tracking_anchor_ori", anchor_gravity_error, rg.anchor_gravity_error),
        DoneTerm("tracking_ee_height", ee_height_error, rg.ee_height_error),
    )


TRACKING_TERMS = tuple(t.name for t in termination_terms(RegimeConfig()))

# A physics state that is non-finite, or whose speeds passed DIVERGED_SPEED (rad/s and m/s: far
# beyond the G1's 20-37 rad/s joint limits and any fall), ends its episode in any regime as
# ``nonfinite``, with every reward term zeroed. A finite but diverged state scores without bound:
# on an H200 run one env at iteration 506 gave a mean reward of -3.6e9 per step (joint_limit of a
# joint at ~1e7 rad) and a value loss of 5.7e24, and the tracking episodes never got back their
# length (17.7 -> 13 steps).
DIVERGED_SPEED = 1e3


def diverged(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """() bool: the physics state is non-finite or faster than ``DIVERGED_SPEED`` somewhere."""
    return (~jnp.all(jnp.isfinite(qpos)) | ~jnp.all(jnp.isfinite(qvel))
            | (jnp.max(jnp.abs(qvel)) > DIVERGED_SPEED))
# Every way an episode ends, as counted per rollout (`term/<cause>`): the table's tracking terms,
# then the regime-level ends decided by `G1Env._regimes`.
TERMINATION_CAUSES = TRACKING_TERMS + ("recovery_timeout", "recovery_success", "time_out", "nonfinite")


def evaluate(ctx: TerminationContext, rg: RegimeConfig) -> dict[str, jax.Array]:
    """``{name: () bool}``: whether each term's error passes its threshold this step."""
    return {t.name: jnp.any(t.error(ctx) > t.threshold) for t in termination_terms(rg)}


def soft_survival(ctx: TerminationContext, rg: RegimeConfig, temperature: float) -> jax.Array:
    """() in (0, 1): the tracking terminations as sigmoids around their thresholds, the survival
    weight of a world-model rollout (`learning.wm`): the product over the table's terms (and
    over a term's elements, e.g. each end-effector) of ``sigmoid((threshold - error) /
    (temperature * threshold))``: 0.5 at the threshold, ~1 well inside it. Differentiable,
    where `evaluate`'s hard ends are not; the caller applies it in the tracking regime only."""
    out = jnp.ones(())
    for t in termination_terms(rg):
        err = jnp.atleast_1d(t.error(ctx))
        out = out * jnp.prod(jax.nn.sigmoid((t.threshold - err) / (temperature * t.threshold)))
    return out
