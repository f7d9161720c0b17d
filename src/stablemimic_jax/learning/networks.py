"""StableMimic actor-critic networks (flax.linen), Gaussian action helpers, observation normalization.

Observation layout (``obs.ObsLayout``, produced by the environment; the numbers are the G1's
with the default history of 4, ``obs.LAYOUT``; ``make_networks(layout=...)`` takes another):

* actor obs, 884 = ``HISTORY`` (4) frames x ``FRAME`` (221), frames ordered oldest -> newest; each
  frame is ``[command 64 | get-up slots 64 (always zero) | proprio 93]`` with proprio =
  base angular velocity 3, projected gravity 3, joint pos 29, joint vel 29, previous action 29;
* gate obs, 372 = the proprio part of the 4 frames (``gate_obs_from_actor_obs``): the gate decides
  between tracking and recovery from the robot's own state only, never from the command;
* critic obs, 1428 (privileged, asymmetric critic).

Policy (the paper's "MoE actor"): a motion expert and a recovery expert (each 884 -> 512 -> 256 ->
128 -> 29, ELU), a gate (372 -> 128 -> 64 -> 2, ELU) whose weights ``w = softmax(z / tau)`` blend
the expert means, ``mu = w_motion * mu_motion + w_recovery * mu_recovery``, and one shared learned
scalar log-std. Gate index 0 is the motion (tracking) expert, index 1 the recovery expert.

Parameter counts (exact; asserted in ``tests/test_networks.py``):

* motion expert = recovery expert = 884*512+512 + 512*256+256 + 256*128+128 + 128*29+29 = 621,085;
* gate = 372*128+128 + 128*64+64 + 64*2+2 = 56,130;
* std = 1 (one scalar log-std shared by the 29 action dims);
* MoE actor = 2*621,085 + 56,130 + 1 = 1,298,301, equal to the paper's 1,298,301 (the paper's
  count therefore also implies a scalar std: a 29-D std would give 1,298,329);
* Single-MLP ablation actor 884 -> 1024 -> 512 -> 256 -> 29 = 1,569,821 weights and biases + 1 std
  = 1,569,822, i.e. 28 fewer than the paper's 1,569,850. The paper's number is exactly
  1,569,821 + 29, i.e. it counts a 29-D (per-action) std for this ablation; we keep the same
  scalar std as the MoE actor so that the ablation changes only the mean network;
* critic 1428 -> 512 -> 256 -> 128 -> 1 = 731,648 + 131,328 + 32,896 + 129 = 896,001, equal to the
  paper's 896,001.

Reference skip (``ppo.reference_skip``, off by default: the paper's actor): the motion expert's
mean (the MLP actor's mean) gets ``(q_ref - q_default) / action_scale`` added, with ``q_ref`` the
command's joint positions in the newest frame, so the joint target is ``q_ref + action_scale *
mu_net`` and a fresh actor already replays the reference pose (the SuperMimic family's residual on
the reference, e.g. XMimic's ``pi_ref_skip``). The deployed contract is unchanged (target =
default + action_scale * action): the skip is part of the actor (and of its ONNX graph), as a
per-joint affine ``q_ref * scale + offset`` (params ``reference_skip/{scale, offset}``, 2 x 29,
initialized from the robot; trained with the rest). Those 29 observation entries enter unnormalized
(`Networks.raw_obs_indices`: the normalizer keeps mean 0, std 1 there), so the actor reads radians.
With a lead (``ppo.reference_skip_lead`` = L seconds > 0) the skip also adds ``qd_ref * velocity_scale``
(the command's joint velocities of the newest frame, left raw too; ``velocity_scale`` initialized to
L / action_scale), so a fresh actor's target is ``q_ref + L qd_ref``: with L = the control step,
the next frame's reference, as XMimic's skip is. Like every actor input, ``qd_ref`` is clipped at
``+-obs_clip`` (in training and in the ONNX graph alike), so the lead is at most ``obs_clip * L`` rad.

Action distribution: a diagonal Gaussian with the shared std, no tanh squashing (actions are
joint-target offsets and the environment clips nothing).

Observation normalization reuses ``brax.training.acme.running_statistics`` unchanged (checked
against brax 0.14.2 on jax 0.11.2, pmap-free path ``pmap_axis_name=None``): normalizer params are
``{"actor": RunningStatisticsState, "critic": RunningStatisticsState}``, created and updated by the
two thin wrappers below and applied with ``running_statistics.normalize(obs, state)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stablemimic_jax.sim import physics as _physics  # noqa: F401  first: brax imports mujoco.mjx (quietly here)
from brax.training.acme import running_statistics  # noqa: E402, I001
from stablemimic_jax.envs.obs import LAYOUT, ObsLayout

Params = Mapping[str, Any]
NormalizerParams = dict[str, running_statistics.RunningStatisticsState]

# The default layout's sizes (G1, history 4), kept as names for callers and tests.
HISTORY = LAYOUT.history  # 4
COMMAND_DIM = LAYOUT.group_size("command")  # 64
GETUP_DIM = LAYOUT.group_size("getup")  # 64
PROPRIO_DIM = LAYOUT.group_size("proprio")  # 93
FRAME = LAYOUT.frame_size  # 221
ACTOR_OBS = LAYOUT.actor_size  # 884
GATE_OBS = LAYOUT.gate_size  # 372
CRITIC_OBS = LAYOUT.critic_size  # 1428
ACTION = LAYOUT.num_actions  # 29

GATE_MOTION = 0  # gate weight index of the motion (tracking) expert
GATE_RECOVERY = 1  # gate weight index of the recovery expert

PAPER_MOE_ACTOR_PARAMS = 1_298_301
PAPER_MLP_ACTOR_PARAMS = 1_569_850
PAPER_CRITIC_PARAMS = 896_001

_LOG_2PI = math.log(2.0 * math.pi)


def gate_obs_from_actor_obs(obs: jax.Array, layout: ObsLayout = LAYOUT) -> jax.Array:
    """The gate blocks (proprio) of every history frame: ``(..., 884) -> (..., 372)`` for the
    default layout, oldest frame first."""
    if obs.shape[-1] != layout.actor_size:
        raise ValueError(f"actor obs must have last dim {layout.actor_size}, got {obs.shape}")
    frames = obs.reshape(*obs.shape[:-1], layout.history, layout.frame_size)
    idx = layout.gate_frame_indices
    if np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):  # one contiguous run: a slice
        picked = frames[..., int(idx[0]):int(idx[0]) + len(idx)]
    else:
        picked = frames[..., idx]
    return picked.reshape(*obs.shape[:-1], layout.gate_size)


class MLP(nn.Module):
    """Dense layers with ELU after every hidden layer and a linear output layer.

    ``output_scale``: the output layer starts orthogonal with this gain and zero bias (``None``:
    flax's default init). Policy heads use 0.01, so the initial action means sit near 0 (the
    default pose) and the initial gate is 0.5 / 0.5, instead of PD offsets of order 1.
    """

    hidden_sizes: Sequence[int]
    output_size: int
    output_scale: float | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.hidden_sizes):
            x = nn.elu(nn.Dense(size, name=f"hidden_{i}")(x))
        if self.output_scale is None:
            return nn.Dense(self.output_size, name="output")(x)
        return nn.Dense(self.output_size, name="output", kernel_init=nn.initializers.orthogonal(self.output_scale),
                        bias_init=nn.initializers.zeros)(x)


POLICY_OUTPUT_SCALE = 0.01  # gain of the experts', the gate's and the MLP actor's output layers


def _newest_frame_indices(layout: ObsLayout, block: str) -> tuple[int, ...]:
    sl = layout.frame_slice(block)
    start = (layout.history - 1) * layout.frame_size
    return tuple(range(start + sl.start, start + sl.stop))


def reference_skip_indices(layout: ObsLayout = LAYOUT) -> tuple[int, ...]:
    """Actor-obs indices of the command's joint positions in the newest frame (the reference skip's
    input, left unnormalized when the skip is on)."""
    return _newest_frame_indices(layout, "ref_joint_pos")


def reference_skip_velocity_indices(layout: ObsLayout = LAYOUT) -> tuple[int, ...]:
    """Actor-obs indices of the command's joint velocities in the newest frame (the lead term of
    the reference skip, left unnormalized when the lead is on)."""
    return _newest_frame_indices(layout, "ref_joint_vel")


class ReferenceSkip(nn.Module):
    """``obs[index] * scale + offset`` (+ ``obs[velocity_index] * velocity_scale`` with a lead): with
    ``scale = 1 / action_scale``, ``offset = -q_default / action_scale`` and ``velocity_scale =
    lead / action_scale`` (the robot's, ``init_values``), the action that makes the PD target the
    reference joint position ``obs[index]`` (``lead`` seconds ahead along the reference's joint
    velocities ``obs[velocity_index]``). Without ``init_values`` (an actor rebuilt to apply
    checkpointed params) the params start at scale 1, offset 0, velocity scale 0."""

    index: tuple[int, ...]
    init_values: tuple[tuple[float, ...], ...] | None = None
    velocity_index: tuple[int, ...] = ()

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        n = len(self.index)
        init = self.init_values if self.init_values is not None else ((1.0,) * n, (0.0,) * n, (0.0,) * n)
        scale = self.param("scale", lambda _: jnp.asarray(init[0], jnp.float32))
        offset = self.param("offset", lambda _: jnp.asarray(init[1], jnp.float32))
        out = obs[..., np.asarray(self.index)] * scale + offset
        if self.velocity_index:
            vscale = self.param("velocity_scale", lambda _: jnp.asarray(init[2], jnp.float32))
            out = out + obs[..., np.asarray(self.velocity_index)] * vscale
        return out


def has_reference_skip(actor_params: Params) -> bool:
    """Whether checkpointed actor params carry the reference skip."""
    return "reference_skip" in actor_params


def has_reference_skip_lead(actor_params: Params) -> bool:
    """Whether checkpointed actor params carry the reference skip's lead (velocity) term."""
    return has_reference_skip(actor_params) and "velocity_scale" in actor_params["reference_skip"]


def _velocity_index(layout: ObsLayout, lead: bool) -> tuple[int, ...]:
    return reference_skip_velocity_indices(layout) if lead else ()


class MoEActor(nn.Module):
    """StableMimic mixture-of-experts actor: gate-blended motion/recovery expert means.

    ``__call__(obs) -> (mean, log_std, aux)`` with ``mean`` ``(..., 29)``, ``log_std`` the shared
    scalar (shape ``()``, broadcasts against ``mean``) and ``aux``:

    * ``gate_weights`` ``(..., 2)``: ``softmax(z / tau)``, index 0 motion, 1 recovery;
    * ``gate_logits`` ``(..., 2)``: the temperature-scaled logits ``z / tau``, so that
      ``gate_weights == softmax(gate_logits)`` (the gate cross-entropy is computed from them);
    * ``expert_means`` ``(..., 2, 29)``: ``[mu_motion, mu_recovery]``.
    """

    action_dim: int = ACTION
    expert_hidden: Sequence[int] = (512, 256, 128)
    gate_hidden: Sequence[int] = (128, 64)
    gate_tau: float = 1.0
    init_std: float = 1.0
    layout: ObsLayout = LAYOUT
    reference_skip: bool = False
    skip_init: tuple[tuple[float, ...], ...] | None = None
    skip_lead: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        s = POLICY_OUTPUT_SCALE
        mu_motion = MLP(self.expert_hidden, self.action_dim, s, name="motion_expert")(obs)
        if self.reference_skip:  # the motion expert is a residual on the reference; recovery is not
            mu_motion = mu_motion + ReferenceSkip(reference_skip_indices(self.layout), self.skip_init,
                                                  _velocity_index(self.layout, self.skip_lead),
                                                  name="reference_skip")(obs)
        mu_recovery = MLP(self.expert_hidden, self.action_dim, s, name="recovery_expert")(obs)
        logits = MLP(self.gate_hidden, 2, s, name="gate")(gate_obs_from_actor_obs(obs, self.layout)) / self.gate_tau
        weights = jax.nn.softmax(logits, axis=-1)
        mean = weights[..., GATE_MOTION:GATE_MOTION + 1] * mu_motion \
            + weights[..., GATE_RECOVERY:GATE_RECOVERY + 1] * mu_recovery
        log_std = self.param("log_std", nn.initializers.constant(math.log(self.init_std)), ())
        aux = {
            "gate_weights": weights,
            "gate_logits": logits,
            "expert_means": jnp.stack([mu_motion, mu_recovery], axis=-2),
        }
        return mean, log_std, aux


class MLPActor(nn.Module):
    """Single-MLP ablation actor (884 -> 1024 -> 512 -> 256 -> 29) with the same scalar log-std.

    Returns ``(mean, log_std, {})`` (no gate, empty aux) so it is a drop-in for ``MoEActor``.
    """

    action_dim: int = ACTION
    hidden: Sequence[int] = (1024, 512, 256)
    init_std: float = 1.0
    layout: ObsLayout = LAYOUT
    reference_skip: bool = False
    skip_init: tuple[tuple[float, ...], ...] | None = None
    skip_lead: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        mean = MLP(self.hidden, self.action_dim, POLICY_OUTPUT_SCALE, name="policy")(obs)
        if self.reference_skip:
            mean = mean + ReferenceSkip(reference_skip_indices(self.layout), self.skip_init,
                                        _velocity_index(self.layout, self.skip_lead),
                                        name="reference_skip")(obs)
        log_std = self.param("log_std", nn.initializers.constant(math.log(self.init_std)), ())
        return mean, log_std, {}


class Critic(nn.Module):
    """Privileged value function 1428 -> 512 -> 256 -> 128 -> 1; returns values of shape ``(...)``."""

    hidden: Sequence[int] = (512, 256, 128)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1, name="value")(obs)[..., 0]


@dataclasses.dataclass(frozen=True)
class Networks:
    """Actor and critic modules plus pure functions over ``params = {"actor": ..., "critic": ...}``.

    ``params[...]`` are the modules' ``"params"`` collections (no ``{"params": ...}`` wrapper).
    Frozen and hashable: close over it or pass it as a static argument to ``jax.jit``.
    """

    kind: str
    actor: nn.Module
    critic: nn.Module
    init: Callable[[jax.Array], dict[str, Any]]
    actor_apply: Callable[[Params, jax.Array], tuple[jax.Array, jax.Array, dict[str, jax.Array]]]
    critic_apply: Callable[[Params, jax.Array], jax.Array]
    layout: ObsLayout = LAYOUT
    raw_obs_indices: tuple[int, ...] = ()  # actor-obs entries the normalizer leaves as they are

    def update_normalizer(self, normalizer_params: "NormalizerParams", actor_obs: jax.Array,
                          critic_obs: jax.Array, actor_weights: jax.Array | None = None) -> "NormalizerParams":
        """`update_normalizer_params` with this actor's `raw_obs_indices` (the trainers' one call)."""
        return update_normalizer_params(normalizer_params, actor_obs, critic_obs, self.raw_obs_indices,
                                        actor_weights)


def make_networks(kind: str = "moe", gate_tau: float = 1.0, init_std: float = 1.0,
                  layout: ObsLayout = LAYOUT, reference_skip: bool = False, robot: Any = None,
                  reference_skip_lead: float = 0.0) -> Networks:
    """Build the ``"moe"`` (StableMimic) or ``"mlp"`` (Single-MLP ablation) actor and the critic
    for an observation ``layout`` (default the G1 with a history of 4: ``G1Env.layout``).
    ``reference_skip``: the actor's residual on the reference (module docstring), initialized
    from ``robot``'s default pose and action scale (a `RobotSpec`; None: an actor that will apply
    checkpointed params); ``reference_skip_lead`` > 0 (seconds) adds its velocity term."""
    lead = bool(reference_skip and reference_skip_lead > 0.0)
    skip_init = None
    if reference_skip and robot is not None:
        scale = np.asarray(robot.action_scale, np.float64)
        skip_init = (tuple(float(v) for v in 1.0 / scale),
                     tuple(float(v) for v in -np.asarray(robot.default_joint_pos, np.float64) / scale),
                     tuple(float(v) for v in reference_skip_lead / scale))
    skip = dict(reference_skip=reference_skip, skip_init=skip_init, skip_lead=lead, layout=layout)
    if kind == "moe":
        actor: nn.Module = MoEActor(action_dim=layout.num_actions, gate_tau=gate_tau, init_std=init_std, **skip)
    elif kind == "mlp":
        actor = MLPActor(action_dim=layout.num_actions, init_std=init_std, **skip)
    else:
        raise ValueError(f"unknown network kind {kind!r} (expected 'moe' or 'mlp')")
    critic = Critic()

    def init(rng: jax.Array) -> dict[str, Any]:
        actor_rng, critic_rng = jax.random.split(rng)
        return {
            "actor": actor.init(actor_rng, jnp.zeros((1, layout.actor_size)))["params"],
            "critic": critic.init(critic_rng, jnp.zeros((1, layout.critic_size)))["params"],
        }

    def actor_apply(params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        return actor.apply({"params": params["actor"]}, obs)

    def critic_apply(params: Params, obs: jax.Array) -> jax.Array:
        return critic.apply({"params": params["critic"]}, obs)

    raw = (reference_skip_indices(layout) + _velocity_index(layout, lead)) if reference_skip else ()
    return Networks(kind, actor, critic, init, actor_apply, critic_apply, layout, raw)


def param_count(tree: Any) -> int:
    """Total number of scalars in a pytree of arrays."""
    return sum(int(math.prod(jnp.shape(leaf))) for leaf in jax.tree_util.tree_leaves(tree))


def summary(params: Params) -> str:
    """Table of parameter counts per actor part (experts, gate, std / MLP), actor, critic, total."""
    rows = [(f"actor/{name}", param_count(sub)) for name, sub in params["actor"].items()]
    rows += [("actor (total)", param_count(params["actor"])),
             ("critic", param_count(params["critic"])),
             ("total", param_count(params))]
    width = max(len(name) for name, _ in rows)
    lines = [f"{'part':<{width}}  {'params':>10}", "-" * (width + 12)]
    lines += [f"{name:<{width}}  {count:>10,}" for name, count in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Diagonal Gaussian with a shared (scalar or per-dim) log-std; no squashing.
# ---------------------------------------------------------------------------------------------

def log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Log-density of ``action`` under N(mean, exp(log_std)^2), summed over the last (action) axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def entropy(log_std: jax.Array, action_dim: int = ACTION) -> jax.Array:
    """Differential entropy summed over ``action_dim`` dims (scalar for a scalar ``log_std``)."""
    log_std = jnp.broadcast_to(log_std, jnp.broadcast_shapes(jnp.shape(log_std), (action_dim,)))
    return jnp.sum(log_std + 0.5 * (_LOG_2PI + 1.0), axis=-1)


def sample(rng: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Draw ``mean + exp(log_std) * eps`` with ``eps ~ N(0, I)`` of ``mean``'s shape."""
    return mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, mean.dtype)


def kl_diag_gaussian(mean_old: jax.Array, log_std_old: jax.Array,
                     mean_new: jax.Array, log_std_new: jax.Array) -> jax.Array:
    """Per-sample KL(old || new) summed over action dims (rsl_rl's adaptive-lr KL).

    ``sum_i log(s_new/s_old) + (s_old^2 + (mu_old - mu_new)^2) / (2 s_new^2) - 1/2``; log-stds
    broadcast against the means (scalar, ``(..., 1)`` or ``(..., A)``).
    """
    shape = jnp.broadcast_shapes(mean_old.shape, mean_new.shape)
    lso = jnp.broadcast_to(log_std_old, shape)
    lsn = jnp.broadcast_to(log_std_new, shape)
    per_dim = lsn - lso + (jnp.exp(2.0 * lso) + (mean_old - mean_new) ** 2) / (2.0 * jnp.exp(2.0 * lsn)) - 0.5
    return jnp.sum(per_dim, axis=-1)


# ---------------------------------------------------------------------------------------------
# Observation normalization (brax running statistics, pmap-free).
# ---------------------------------------------------------------------------------------------

def init_normalizer_params(std_eps: float = 0.0, mode: str = "welford", layout: ObsLayout = LAYOUT
                           ) -> NormalizerParams:
    """Fresh ``{"actor", "critic"}`` running statistics (mean 0, std 1: identity until updated).

    ``std_eps`` is added to the variance before the square root (brax semantics); ``mode`` is
    ``"welford"`` (exact running moments) or ``"ema"`` (rsl_rl's EmpiricalNormalization rate).
    """
    return {
        "actor": running_statistics.init_state(jnp.zeros((layout.actor_size,)), std_eps=std_eps, mode=mode),
        "critic": running_statistics.init_state(jnp.zeros((layout.critic_size,)), std_eps=std_eps, mode=mode),
    }


def normalize(obs: jax.Array, state: running_statistics.RunningStatisticsState,
              clip: float | None = None) -> jax.Array:
    """``(obs - mean) / std`` with the running statistics, clipped to ``+-clip`` (``ppo.obs_clip``;
    the same clip is applied in training, the ONNX export and evaluation)."""
    x = running_statistics.normalize(obs, state)
    return x if clip is None else jnp.clip(x, -clip, clip)


def update_normalizer_params(normalizer_params: NormalizerParams, actor_obs: jax.Array,
                             critic_obs: jax.Array, raw_actor: Sequence[int] = (),
                             actor_weights: jax.Array | None = None) -> NormalizerParams:
    """Update both running statistics with a batch (any leading dims, e.g. ``(T, B, obs)``).
    ``raw_actor``: actor-obs entries kept at mean 0, std 1 (`Networks.raw_obs_indices`).
    ``actor_weights`` (the leading dims): each sample's weight in the actor's statistics (None: 1;
    ``ppo.normalizer_from="command"`` gives 0 to recovery steps); the critic's take every sample.
    A batch of zero total weight leaves the actor's statistics as they were (brax's update would
    divide by a zero count there and stay NaN for good)."""
    old = normalizer_params["actor"]
    actor = running_statistics.update(old, actor_obs, weights=actor_weights, pmap_axis_name=None)
    if actor_weights is not None:
        some = jnp.sum(actor_weights) > 0
        actor = jax.tree.map(lambda new, prev: jnp.where(some, new, prev), actor, old)
    if len(raw_actor):
        idx = np.asarray(raw_actor)
        actor = actor.replace(mean=actor.mean.at[idx].set(0.0), std=actor.std.at[idx].set(1.0))
    return {
        "actor": actor,
        "critic": running_statistics.update(normalizer_params["critic"], critic_obs, pmap_axis_name=None),
    }
