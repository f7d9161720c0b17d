"""The reward as a table of named terms (mjlab's ``RewTerm(func, weight)``).

Every term is ``RewTerm(name, func, weight)``: ``func(ctx) -> ()`` is the raw per-step value of
the term on the successor state, ``weight`` its per-second rate. ``compute`` returns
``sum_i dt * weight_i * func_i(ctx)`` and the per-term contributions (already x dt), which the
env puts into ``info["reward_terms"]`` and the trainer logs per regime. Adding a term is one
entry in ``reward_terms`` (plus its weight in ``config.RewardConfig``).

The three task terms are the paper's successor-state Gaussian-kernel rewards; each is nonzero only
in its regime (the regime the action was taken in):

  tracking    lambda_cmd  * K_cmd            (TRACKING)
  recovery    lambda_get  * K_get            (RECOVERY; root height only, command term zero)
  transition  lambda_trans * alpha_t * K_cmd (TRANSITION, alpha_t 0 -> 1 over 1.5 s)

The regularizers are BeyondMimic's where the paper is silent (action rate, joint limits, self
contacts), plus mechanical power and a one-off recovery-success bonus.

Units: ``RewardConfig.weight_units = "per_second"`` (default; IsaacLab/BeyondMimic) multiplies by
the control dt; ``"per_step"`` is the literal reading (weights summed unscaled).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from stablemimic_jax.config import RewardConfig, check_choice
from stablemimic_jax.envs.regimes import RECOVERY, TRACKING, TRANSITION



class RewardContext(NamedTuple):
    """Everything a term may read (one env, successor state of the step)."""

    regime: jax.Array        # () int32 regime the action was taken in
    alpha: jax.Array         # () transition alpha_t of the step
    k_cmd: jax.Array         # () Gaussian-kernel similarity to the live command
    k_get: jax.Array         # () recovery kernel similarity to the hidden get-up reference
    action: jax.Array        # (29,) applied (clipped) action
    last_action: jax.Array   # (29,) previous action
    joint_pos: jax.Array     # (29,)
    soft_lo: jax.Array       # (29,) soft joint limits
    soft_hi: jax.Array
    self_contacts: jax.Array  # () touching self-collision pairs
    joint_power: jax.Array   # () sum |tau * qdot| (W)
    recovered: jax.Array     # () bool: terminal similarity reached this step


@dataclass(frozen=True)
class RewTerm:
    name: str
    func: Callable[[RewardContext], jax.Array]
    weight: float  # per second


# ---------------------------------------------------------------------------- term functions
def tracking_kernel(c: RewardContext):
    return jnp.where(c.regime == TRACKING, c.k_cmd, 0.0)


def recovery_kernel(c: RewardContext):
    return jnp.where(c.regime == RECOVERY, c.k_get, 0.0)


def transition_kernel(c: RewardContext):
    return jnp.where(c.regime == TRANSITION, c.alpha * c.k_cmd, 0.0)


def action_rate_l2(c: RewardContext):
    return jnp.sum(jnp.square(c.action - c.last_action))


def joint_pos_limits(c: RewardContext):
    q = c.joint_pos
    return jnp.sum(jnp.maximum(q - c.soft_hi, 0.0) + jnp.maximum(c.soft_lo - q, 0.0))


def self_collisions(c: RewardContext):
    return c.self_contacts


def joint_power(c: RewardContext):
    return c.joint_power


def recovery_success(c: RewardContext):
    return c.recovered.astype(jnp.float32)


def reward_terms(rc: RewardConfig) -> tuple[RewTerm, ...]:
    """The reward table (order = logging order)."""
    return (
        RewTerm("tracking", tracking_kernel, rc.lambda_cmd),
        RewTerm("recovery", recovery_kernel, rc.lambda_get),
        RewTerm("transition", transition_kernel, rc.lambda_trans),
        RewTerm("action_rate", action_rate_l2, rc.action_rate),
        RewTerm("joint_limit", joint_pos_limits, rc.joint_limit),
        RewTerm("self_collision", self_collisions, rc.self_collision),
        RewTerm("power", joint_power, rc.power),
        RewTerm("recovery_success", recovery_success, rc.success_bonus),
    )


TERM_NAMES = tuple(t.name for t in reward_terms(RewardConfig()))
TASK_TERMS = ("tracking", "recovery", "transition")


def step_scale(rc: RewardConfig, dt: float) -> float:
    """Multiplier from a term's weight to its per-step contribution."""
    check_choice("env.rewards.weight_units", rc.weight_units)
    return dt if rc.weight_units == "per_second" else 1.0


def compute(ctx: RewardContext, rc: RewardConfig, dt: float) -> tuple[jax.Array, dict[str, Any]]:
    """Total per-step reward and the per-term per-step contributions (weight x scale x value)."""
    scale = step_scale(rc, dt)
    terms = {t.name: (scale * t.weight) * t.func(ctx) for t in reward_terms(rc)}
    return sum(terms.values()), terms


def task_reward(regime, alpha, k_cmd, k_get, rc: RewardConfig):
    """Per-second task rate of the regime the action was taken in (the three task terms of the
    `rewards` table, unscaled by dt): tracking lambda_cmd K_cmd; recovery lambda_get K_get
    (command term zero); transition alpha_t lambda_trans K_cmd."""
    z = jnp.zeros(())  # the task terms read only the regime, alpha and kernels
    ctx = RewardContext(regime=regime, alpha=alpha, k_cmd=k_cmd, k_get=k_get, action=z, last_action=z,
                        joint_pos=z, soft_lo=z, soft_hi=z, self_contacts=jnp.zeros(()),
                        joint_power=jnp.zeros(()), recovered=jnp.zeros((), bool))
    return sum(t.weight * t.func(ctx) for t in reward_terms(rc) if t.name in TASK_TERMS)


def task_reward_per_step(regime, alpha, k_cmd, k_get, rc: RewardConfig, dt: float):
    """`task_reward` as the env adds it to a step's reward (x `step_scale`: dt for per-second weights)."""
    return step_scale(rc, dt) * task_reward(regime, alpha, k_cmd, k_get, rc)
