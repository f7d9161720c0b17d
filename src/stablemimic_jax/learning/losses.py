"""StableMimic PPO losses: GAE, clipped surrogate/value (rsl_rl form), gate losses, adaptive lr.

All rollout arrays are time-major ``(T, B, ...)``. Minibatches for ``ppo_loss`` must be split
along the environment axis ``B`` (keeping whole ``T`` sequences) so that the gate temporal
consistency term sees consecutive steps.

Gate losses (the paper's terms as we read them; gate index 0 = motion expert, 1 = recovery):

* gate cross-entropy ``L_gate = -mean_samples c_i sum_k y_k log w_k`` with the soft regime target
  ``y`` (tracking ``(1, 0)``, recovery ``(0, 1)``, blended during a hand-over), computed from the
  (temperature-scaled) gate logits with ``log_softmax``; ``c_i`` is the paper's "transition 4.0"
  on transition samples and 1 elsewhere (our reading, see ``config.PPOConfig``);
* gate temporal consistency ``L_cons = mean over valid pairs of ||w_{t+1} - w_t||^2``, a pair
  ``(t, t+1)`` being valid when both steps have the same regime and no episode ended at ``t``;
* transition expert alignment ``L_align = mean over transition samples of
  ||mu_motion - mu_recovery||^2``: while control is handed over the two experts should agree so
  the blended mean does not jump as the gate weights move.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from stablemimic_jax.config import PPOLossConfig, check_choice
from stablemimic_jax.learning.networks import (GATE_MOTION, GATE_RECOVERY, Networks, NormalizerParams, entropy,
                                      kl_diag_gaussian, log_prob, normalize)


def masked_mean(x: jax.Array, mask: jax.Array, empty: float = 0.0) -> jax.Array:
    """Mean of ``x`` over the entries where ``mask`` is nonzero; ``empty`` when there are none
    (the gate losses take 0, so an empty mask adds nothing; the trainer's metrics take NaN)."""
    mask = mask.astype(x.dtype)
    n = jnp.sum(mask)
    return jnp.where(n > 0, jnp.sum(x * mask) / jnp.maximum(n, 1.0), empty)


def gae(rewards: jax.Array, values: jax.Array, bootstrap_value: jax.Array,
        dones_terminal: jax.Array, truncations: jax.Array, truncation_values: jax.Array,
        gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation with failure terminations vs. time-out truncations.

    Args:
      rewards, values: ``(T, B)``; ``values[t] = V(s_t)``.
      bootstrap_value: ``(B,)``, ``V(s_T)`` of the observation after the last step.
      dones_terminal: ``(T, B)``, 1 where step ``t`` ended the episode by failure: no bootstrap.
      truncations: ``(T, B)``, 1 where step ``t`` ended the episode by time-out: bootstrap with
        ``truncation_values[t]``. Where both flags are set the termination wins.
      truncation_values: ``(T, B)``, critic value of the pre-reset final observation of step
        ``t``; read only where ``truncations`` is 1.
      gamma, lam: discount and GAE lambda.

    At an episode end the recursion is cut (the next stored observation belongs to a new
    episode): ``delta_t = r_t + gamma * v'_t - V(s_t)`` with ``v'_t`` = 0 (terminal),
    ``truncation_values[t]`` (time-out) or ``V(s_{t+1})`` (otherwise), and
    ``A_t = delta_t + gamma * lam * (1 - end_t) * A_{t+1}``.

    Returns:
      ``(advantages, value_targets)``, both ``(T, B)``, ``value_targets = advantages + values``.
    """
    terminal = dones_terminal.astype(values.dtype)
    truncated = truncations.astype(values.dtype) * (1.0 - terminal)
    episode_end = jnp.maximum(terminal, truncated)
    next_values = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
    next_values = jnp.where(truncated > 0, truncation_values, next_values) * (1.0 - terminal)
    deltas = rewards + gamma * next_values - values

    def step(carry: jax.Array, xs: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        delta, end = xs
        advantage = delta + gamma * lam * (1.0 - end) * carry
        return advantage, advantage

    _, advantages = jax.lax.scan(step, jnp.zeros_like(bootstrap_value), (deltas, episode_end),
                                 reverse=True)
    return advantages, advantages + values


def ppo_surrogate(log_prob_new: jax.Array, log_prob_old: jax.Array, advantages: jax.Array,
                  clip: float = 0.2) -> jax.Array:
    """rsl_rl clipped surrogate: ``mean(max(-A r, -A clip(r, 1-clip, 1+clip)))``, ``r = p_new/p_old``."""
    ratio = jnp.exp(log_prob_new - log_prob_old)
    surrogate = -advantages * ratio
    surrogate_clipped = -advantages * jnp.clip(ratio, 1.0 - clip, 1.0 + clip)
    return jnp.mean(jnp.maximum(surrogate, surrogate_clipped))


def value_loss(values: jax.Array, targets: jax.Array, old_values: jax.Array, clip: float = 0.2,
               clipped: bool = True) -> jax.Array:
    """rsl_rl value loss: ``mean(max((V - R)^2, (V_old + clip(V - V_old, +-clip) - R)^2))`` or MSE."""
    losses = (values - targets) ** 2
    if not clipped:
        return jnp.mean(losses)
    values_clipped = old_values + jnp.clip(values - old_values, -clip, clip)
    return jnp.mean(jnp.maximum(losses, (values_clipped - targets) ** 2))


def gate_cross_entropy(gate_logits: jax.Array, target: jax.Array, sample_weight: jax.Array | None = None
                       ) -> jax.Array:
    """Gate cross-entropy ``-mean_samples c_i sum_k y_k log softmax(gate_logits)_k``.

    ``gate_logits`` ``(..., 2)`` are the logits whose softmax is the gate weights (``MoEActor``'s
    ``aux["gate_logits"]``, already divided by the temperature); ``target`` ``(..., 2)`` is the soft
    regime label ``y`` (rows sum to 1). Minimal, equal to the entropy of ``y``, at ``w = y``.
    ``sample_weight`` ``(...)``: per-sample weight ``c_i`` (default 1; e.g. 4.0 on transition
    samples), averaged over all samples (not renormalized).
    """
    ce = -jnp.sum(target * jax.nn.log_softmax(gate_logits, axis=-1), axis=-1)
    return jnp.mean(ce if sample_weight is None else sample_weight * ce)


def gate_temporal_consistency(gate_weights: jax.Array, regime: jax.Array, dones: jax.Array) -> jax.Array:
    """Gate temporal consistency ``mean_{valid (t,t+1)} ||w_{t+1} - w_t||^2`` (0 if no valid pair).

    Args:
      gate_weights: ``(T, B, 2)``.
      regime: ``(T, B)`` integer regime label of each step (e.g. tracking / recovery / transition).
      dones: ``(T, B)``, 1 where step ``t`` ended the episode (failure or time-out), so step
        ``t + 1`` starts a new one.

    A pair is valid when ``regime[t] == regime[t+1]`` and ``dones[t] == 0``: the gate should not
    flicker inside a regime, but is free to switch across a regime change or a reset.
    """
    squared_diff = jnp.sum((gate_weights[1:] - gate_weights[:-1]) ** 2, axis=-1)
    valid = (regime[1:] == regime[:-1]) & (dones[:-1] == 0)
    return masked_mean(squared_diff, valid, empty=0.0)


def transition_expert_alignment(expert_means: jax.Array, is_transition: jax.Array) -> jax.Array:
    """Transition expert alignment ``mean_{transition samples} ||mu_motion - mu_recovery||^2``.

    Args:
      expert_means: ``(..., 2, A)``, ``[mu_motion, mu_recovery]`` (``aux["expert_means"]``).
      is_transition: ``(...)`` mask, 1 on samples where control is handed over between experts.

    Returns 0 when there is no transition sample.
    """
    mu_motion, mu_recovery = expert_means[..., GATE_MOTION, :], expert_means[..., GATE_RECOVERY, :]
    squared_dist = jnp.sum((mu_motion - mu_recovery) ** 2, axis=-1)
    return masked_mean(squared_dist, is_transition, empty=0.0)


def adaptive_lr(lr: jax.Array | float, kl: jax.Array | float, desired_kl: float = 0.01,
                lr_min: float = 1e-5, lr_max: float = 1e-2) -> jax.Array:
    """rsl_rl adaptive schedule: ``kl > 2 desired -> lr / 1.5``; ``0 < kl < desired / 2 -> lr * 1.5``.

    The result is clipped to ``[lr_min, lr_max]`` (as rsl_rl's max/min on the changed value).
    """
    lr = jnp.asarray(lr, jnp.float32)
    lr = jnp.where(kl > 2.0 * desired_kl, lr / 1.5,
                   jnp.where((kl < 0.5 * desired_kl) & (kl > 0.0), lr * 1.5, lr))
    return jnp.clip(lr, lr_min, lr_max)


def gate_losses(aux: dict, gate_target: jax.Array, regime: jax.Array, dones: jax.Array,
                is_transition: jax.Array, config: PPOLossConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The three gate terms with their coefficients, on a time-major ``(T, B)`` batch of actor
    outputs (``aux`` of ``MoEActor``) with the privileged regime labels; shared by PPO
    (``ppo_loss``, on the rollout) and the world-model learner (``learning.wm``, on imagined
    states). ``gate_ce_coef * L_gate(c_i: transition_ce_weight on transition samples) +
    consistency_coef * L_cons + alignment_coef * L_align``. The Single-MLP actor (no gate in
    ``aux``) gives 0 for every term. Returns ``(weighted sum, {gate_ce, gate_consistency,
    expert_alignment, gate_motion_weight})``."""
    dtype = gate_target.dtype
    if "gate_logits" not in aux:
        zero = jnp.zeros((), dtype)
        return zero, dict(gate_ce=zero, gate_consistency=zero, expert_alignment=zero, gate_motion_weight=zero)
    c = 1.0 + (config.transition_ce_weight - 1.0) * is_transition.astype(dtype)
    gate_ce = gate_cross_entropy(aux["gate_logits"], gate_target, c)
    consistency = gate_temporal_consistency(aux["gate_weights"], regime, dones)
    alignment = transition_expert_alignment(aux["expert_means"], is_transition)
    total = config.gate_ce_coef * gate_ce + config.consistency_coef * consistency + config.alignment_coef * alignment
    return total, dict(gate_ce=gate_ce, gate_consistency=consistency, expert_alignment=alignment,
                       gate_motion_weight=jnp.mean(aux["gate_weights"][..., GATE_MOTION]))


class PPOBatch(NamedTuple):
    """Time-major rollout minibatch ``(T, B, ...)`` for ``ppo_loss`` (old = stored at rollout)."""

    actor_obs: jax.Array  # (T, B, 884), raw (normalized inside ppo_loss)
    critic_obs: jax.Array  # (T, B, 1428), raw
    actions: jax.Array  # (T, B, 29)
    log_prob: jax.Array  # (T, B) old log-probability of actions
    mean: jax.Array  # (T, B, 29) old action mean
    log_std: jax.Array  # old log-std, broadcastable to (T, B, 29), e.g. (T, B, 29) or (T, B, 1)
    advantages: jax.Array  # (T, B), from gae
    value_targets: jax.Array  # (T, B), from gae
    values: jax.Array  # (T, B) old values
    gate_target: jax.Array  # (T, B, 2) soft regime target y
    regime: jax.Array  # (T, B) int regime label
    dones: jax.Array  # (T, B) episode ended at t (failure or time-out)
    is_transition: jax.Array  # (T, B) hand-over mask


def ppo_loss(params: Any, networks: Networks, normalizer_params: NormalizerParams, batch: PPOBatch,
             config: PPOLossConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
    """StableMimic PPO objective on one time-major minibatch (``config``: ``PPOConfig.loss_config()``).

    ``loss = surrogate + value_coef * value - entropy_coef * entropy + gate_ce_coef * L_gate
    + consistency_coef * L_cons + alignment_coef * L_align``. Observations are normalized with
    ``normalizer_params["actor" | "critic"]`` (clipped to ``obs_clip``); advantages are normalized
    over the minibatch. ``entropy`` is the Gaussian entropy summed over the 29 action dims
    (``entropy_reduction="sum"``, rsl_rl) or averaged over them (``"mean"``). For the
    Single-MLP actor (no gate in ``aux``) the three gate terms are reported as 0 and not added.

    Metrics: ``loss``, ``surrogate``, ``value``, ``entropy``, ``gate_ce``, ``gate_consistency``,
    ``expert_alignment``, ``approx_kl`` (mean per-sample KL(old || new)), ``clip_fraction``
    (fraction with ``|ratio - 1| > clip``), ``std`` (mean action std), ``gate_motion_weight``.
    """
    actor_obs = normalize(batch.actor_obs, normalizer_params["actor"], config.obs_clip)
    critic_obs = normalize(batch.critic_obs, normalizer_params["critic"], config.obs_clip)
    mean, log_std, aux = networks.actor_apply(params, actor_obs)
    values = networks.critic_apply(params, critic_obs)

    advantages = (batch.advantages - jnp.mean(batch.advantages)) / (jnp.std(batch.advantages) + 1e-8)
    new_log_prob = log_prob(mean, log_std, batch.actions)
    surrogate = ppo_surrogate(new_log_prob, batch.log_prob, advantages, config.clip)
    v_loss = value_loss(values, batch.value_targets, batch.values, config.clip, config.value_clipped)
    ent = jnp.mean(entropy(log_std, mean.shape[-1]))
    check_choice("ppo.entropy_reduction", config.entropy_reduction)
    if config.entropy_reduction == "mean":
        ent = ent / mean.shape[-1]

    gate_loss, g = gate_losses(aux, batch.gate_target, batch.regime, batch.dones, batch.is_transition, config)
    gate_ce, consistency, alignment, motion_weight = (g["gate_ce"], g["gate_consistency"], g["expert_alignment"],
                                                      g["gate_motion_weight"])
    loss = surrogate + config.value_coef * v_loss - config.entropy_coef * ent + gate_loss

    ratio = jnp.exp(new_log_prob - batch.log_prob)
    metrics = {
        "loss": loss,
        "surrogate": surrogate,
        "value": v_loss,
        "entropy": ent,
        "gate_ce": gate_ce,
        "gate_consistency": consistency,
        "expert_alignment": alignment,
        "approx_kl": jnp.mean(kl_diag_gaussian(batch.mean, batch.log_std, mean, log_std)),
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > config.clip).astype(mean.dtype)),
        "std": jnp.mean(jnp.exp(log_std)),
        "gate_motion_weight": motion_weight,
    }
    return loss, metrics
