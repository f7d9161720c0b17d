"""All run configuration as plain typed data (frozen dataclasses with dotted overrides).

`EnvConfig` holds the environment (regimes, resets, rewards, terminations, randomization);
`PPOConfig` the learner (`PPOConfig.loss_config()` is the view `losses.ppo_loss` reads);
`TrainConfig` the run. `make_config` builds a preset, `apply_overrides(cfg, ["env.rewards.lambda_get=3"])`
applies dotted overrides, `validate_config` checks a config before anything compiles, and
`config_to_dict` / `config_from_dict` are the ``config.json`` form (old files still load).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from stablemimic_jax.paths import DEFAULT_GETUP_MOTIONS, DEFAULT_MOTIONS, MOTIONS_DIR, STAND_MOTION, lafan_dir

PRESETS = ("moe", "mlp", "tracking_only", "stand")
SIZES = ("full", "smoke")
ACTORS = ("moe", "mlp")
# The one home of every string-valued option's allowed values (validate_config and the code that
# branches on the value both check through `check_choice`).
CHOICES = {
    "env.physics_impl": ("jax", "warp"),
    # CUDA graph capture of the MuJoCo Warp calls ("default": MJX's; else a warp.JaxCallableGraphMode name)
    "env.warp_graph_mode": ("default", "none", "jax", "warp", "warp_staged", "warp_staged_ex"),
    "env.rewards.weight_units": ("per_second", "per_step"),
    "ppo.schedule": ("adaptive", "fixed"),
    "ppo.entropy_reduction": ("mean", "sum"),
    "ppo.grad_clip": ("per_network", "global"),
    "ppo.transition_coef_on": ("gate_ce", "alignment"),
    "ppo.normalizer_from": ("all", "command"),
    "ppo.freeze": ("none", "motion"),
    "learner": ("ppo", "wm"),
    "wm.optimizer": ("adam", "muon"),
    "wm.expert_credit": ("blend", "regime"),
    "wm.gate_credit": ("return", "labels"),
    "wm.command_starts_from": ("command", "tracking", "tracking_reset"),
    "wm.gate_loss_states": ("fixed", "imagined"),
    "wm.critic_from": ("all", "command"),
    "env.regime.recovery_similarity": ("pose", "posture"),
}


def choice_error(key: str, value) -> str | None:
    """The message for a value outside ``CHOICES[key]``, else None."""
    allowed = CHOICES[key]
    if value in allowed:
        return None
    return f"{key} must be one of {', '.join(repr(a) for a in allowed)}, got {value!r}"


def check_choice(key: str, value) -> None:
    """ValueError unless ``value`` is one of ``CHOICES[key]``."""
    msg = choice_error(key, value)
    if msg:
        raise ValueError(msg)


@dataclass(frozen=True)
class KernelConfig:
    """Gaussian-kernel similarity K = sum_i w_i exp(-e_i / sigma_i^2) over six error families.

    Weights and sigmas are BeyondMimic's (mjlab tracking task).
    e_i: squared error (root position/orientation) or mean squared error over the 14 key bodies.
    """

    w_root_pos: float = 0.5
    w_root_ori: float = 0.5
    w_body_pos: float = 1.0
    w_body_ori: float = 1.0
    w_body_lin_vel: float = 1.0
    w_body_ang_vel: float = 1.0
    sigma_root_pos: float = 0.3
    sigma_root_ori: float = 0.4
    sigma_body_pos: float = 0.3
    sigma_body_ori: float = 0.4
    sigma_body_lin_vel: float = 1.0
    sigma_body_ang_vel: float = 3.14

    @property
    def total_weight(self) -> float:
        return (self.w_root_pos + self.w_root_ori + self.w_body_pos + self.w_body_ori
                + self.w_body_lin_vel + self.w_body_ang_vel)


@dataclass(frozen=True)
class RewardConfig:
    """Per-second weights of the reward terms (`rewards.reward_terms` is the table).

    IsaacLab / BeyondMimic convention: a weight is a rate per second; the env multiplies every
    term by the control dt (0.02 s) and sums. Where the paper is silent the weights are
    BeyondMimic's (action rate -0.1, joint limit -10, undesired contacts -0.1). The paper's
    lambdas stay: lambda_get = 2.5 lambda_cmd.
    """

    kernel: KernelConfig = field(default_factory=KernelConfig)
    lambda_cmd: float = 1.0        # tracking: lambda_cmd * K_cmd
    lambda_get: float = 2.5        # recovery: lambda_get * K_get  (= 2.5 x lambda_cmd)
    lambda_trans: float = 1.0      # transition: alpha_t * lambda_trans * K_cmd
    action_rate: float = -0.1      # * |a_t - a_{t-1}|^2 (BeyondMimic action_rate_l2)
    joint_limit: float = -10.0     # * sum of soft-limit violations (rad) (BeyondMimic joint_limit)
    self_collision: float = -0.1   # * touching self-collision pairs (BeyondMimic undesired_contacts)
    power: float = -2.0e-5         # * sum |tau * qdot| (W)
    success_bonus: float = 10.0    # * 1 on the step a recovery reaches terminal similarity
    soft_joint_limit: float = 0.9  # fraction of the joint range counted as "inside"
    # "per_second" (IsaacLab: weight x dt each step) or "per_step" (the literal reading: weights
    # summed unscaled each step, ~50x the scale; measured not to learn, see README).
    weight_units: str = "per_second"


@dataclass(frozen=True)
class ResetConfig:
    """Recovery-reset perturbation table (also used for tracking resets, as BeyondMimic)."""

    recovery_fraction: float = 0.5
    pos_xy: float = 0.05
    pos_z: float = 0.01
    roll_pitch: float = 0.1
    yaw: float = 0.2
    lin_vel_xy: float = 0.5
    lin_vel_z: float = 0.2
    ang_vel_roll_pitch: float = 0.52
    ang_vel_yaw: float = 0.78
    joint_noise: float = 0.1
    joint_noise_enabled: bool = True
    floor_margin: float = 0.002    # lowest collision point is lifted to at least this height
    # Failure-adaptive sampler: 50% uniform over frames + 50% failure-weighted phase bins.
    bin_seconds: float = 1.0
    adaptive_mix: float = 0.5
    failure_ema: float = 0.1
    # Start window of the get-up resets (not in the paper; 0 = off, the paper): > 0 draws a recovery
    # reset's frame only from the last getup_start_last_s seconds of its fall-to-stand segment (the
    # adaptive sampler's bins cut to that window; failures are still credited to the full bins), so
    # the hidden reference has at most that long left to standing: a reverse curriculum's first rung.
    getup_start_last_s: float = 0.0


@dataclass(frozen=True)
class RegimeConfig:
    """Tracking / recovery / transition switching (the paper's names)."""

    episode_seconds: float = 20.0
    recovery_timeout_s: float = 2.0      # target error persisting this long terminates
    recovery_error_similarity: float = 0.25  # pose similarity to the get-up ref below this = target error
    terminal_similarity: float = 0.75    # pose similarity to the get-up's last frame that ends recovery
    # The families both similarities above average (`kernels.SIMILARITY_FAMILIES`): "pose" the
    # paper's four (root height, root orientation, body positions, body orientations), "posture"
    # without the body orientations (the subject's own hand and foot orientations, which the actor
    # cannot see: a robot standing in the default pose scores 0.66 "pose" against a get-up's last frame).
    recovery_similarity: str = "pose"
    transition_seconds: float = 1.5
    recovered_like_height: float = 0.8   # base height >= 0.8 x command height keeps (1, 0)
    # Assist curriculum (HoST's upward pulling force; not in the paper; 0 = off, the paper): in the
    # recovery regime of a down start (gate target (0, 1)) an upward force of level x assist_weight
    # x the robot's nominal weight acts at the torso. Each env keeps its own level: 1 at the start
    # of training, assist_step lower after each of its down-start recovery successes, assist_step
    # higher after each time-out, in [0, 1] (so it settles where half the get-ups succeed, and
    # reaches 0 once they succeed unaided). Training only: evaluation and deployment have no force.
    assist_weight: float = 0.0
    assist_step: float = 0.05
    # BeyondMimic tracking terminations.
    anchor_height_error: float = 0.25
    anchor_gravity_error: float = 0.8
    ee_height_error: float = 0.25


@dataclass(frozen=True)
class NoiseConfig:
    """Uniform actor-observation corruption (BeyondMimic magnitudes); off in eval."""

    enabled: bool = True
    ang_vel: float = 0.2
    gravity: float = 0.05
    joint_pos: float = 0.01
    joint_vel: float = 0.5
    anchor_ori: float = 0.05


@dataclass(frozen=True)
class RandomizationConfig:
    """Domain randomization through a per-env mjx.Model; off in eval."""

    enabled: bool = True
    friction: tuple[float, float] = (0.3, 1.2)
    torso_com: tuple[float, float, float] = (0.025, 0.05, 0.05)
    link_mass_scale: tuple[float, float] = (0.9, 1.1)
    kp_scale: tuple[float, float] = (0.9, 1.1)
    kd_scale: tuple[float, float] = (0.9, 1.1)
    joint_offset: float = 0.01           # default-pose (encoder) offset, rad
    push_interval_s: tuple[float, float] = (1.0, 3.0)
    push_lin_vel_xy: float = 0.5
    push_lin_vel_z: float = 0.2
    push_ang_vel_rp: float = 0.52
    push_ang_vel_yaw: float = 0.78


@dataclass(frozen=True)
class EnvConfig:
    history: int = 4
    action_clip: float = 5.0       # actions are clipped to +-action_clip before use (train, export, eval)
    physics_impl: str = "jax"      # MJX implementation of the training env: "jax" or "warp" (physics.py)
    robot: str = "g1_29dof"        # the robot's RobotSpec name (robots.get_robot); older configs: the G1
    # MuJoCo Warp budgets (physics_impl="warp" only; docs/warp_backend.md). Contacts per env: the
    # G1's 17 floor-candidate geoms and 9 self pairs give at most ~45 contacts lying down; the
    # table is sized contacts_per_env x num_envs. njmax: constraint rows per env, 0 = derived
    # (sim.physics.warp_budget). Overflow is counted in counts/physics_overflow.
    warp_contacts_per_env: int = 64
    warp_njmax: int = 0
    # CUDA graph capture of the MuJoCo Warp calls (warp.JaxCallableGraphMode): "default" = MJX's
    # (WARP on a CUDA device), or none / jax / warp / warp_staged / warp_staged_ex, the way out
    # if capture inside lax.scan fails on a GPU.
    warp_graph_mode: str = "default"
    # False: drop the scene's explicit <pair> self-collision pairs (9 on the G1): a cheaper
    # collision pass; the self_collision reward term then sees no contacts (bench_env knob).
    explicit_pairs: bool = True
    # >0: the Newton solver's iteration count instead of scene.xml's (4); a JAX-backend throughput knob.
    solver_iterations: int = 0
    rewards: RewardConfig = field(default_factory=RewardConfig)
    reset: ResetConfig = field(default_factory=ResetConfig)
    regime: RegimeConfig = field(default_factory=RegimeConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)

    def eval(self) -> "EnvConfig":
        """The same env without corruption or randomization (evaluation convention)."""
        return dataclasses.replace(
            self,
            noise=dataclasses.replace(self.noise, enabled=False),
            randomization=dataclasses.replace(self.randomization, enabled=False))


@dataclass(frozen=True)
class PPOConfig:
    """The learner (rsl_rl PPO as used by BeyondMimic, plus the StableMimic gate losses).

    Batch: ``num_envs`` x ``rollout_steps`` samples per iteration, ``epochs`` passes of
    ``minibatches`` minibatches split along the env axis (time order kept inside a minibatch, as
    the gate temporal-consistency term needs consecutive steps).

    Readings of the paper's numbers (each alternative is one ``--set`` away; README "Readings"):

    * Entropy 0.05: ``entropy_reduction="mean"`` (default) weights the Gaussian entropy averaged
      over the 29 action dims; ``"sum"`` is the literal rsl_rl form (summed over dims), which grew
      the shared std 1.00 -> 1.21 in 28 iterations on the H100 while the paper's curves show it
      falling.
    * Gate weights CE 0.1, "transition 4.0", consistency 0.01, alignment 0.01:
      ``transition_coef_on="gate_ce"`` (default) reads 4.0 as the weight of transition samples in
      the gate cross-entropy, and ``alignment_coef`` 0.01 weights the transition expert
      alignment ``||mu_motion - mu_recovery||^2``. ``"alignment"`` is the earlier literal reading:
      4.0 on the alignment term (which forces the experts to agree; 4 x 18.3 = 73 at iteration 1,
      far above the surrogate), no transition weighting and ``alignment_coef`` unused.

    Learning rate: adam at ``learning_rate`` adapted every minibatch from the approx KL between
    the rollout policy and the current one, rsl_rl rule: ``kl > 2 desired_kl -> lr / 1.5``,
    ``0 < kl < desired_kl / 2 -> lr * 1.5``, clipped to ``[lr_min, lr_max]``
    (``schedule="fixed"`` keeps it constant). Gradients are clipped to norm ``max_grad_norm``
    separately for the actor and the critic (``grad_clip="per_network"``; the critic's gradient
    no longer starves the actor's) or jointly (``"global"``).

    Observations: normalized with running statistics that are warmed up on one rollout before the
    first update (``normalizer_warmup``), then clipped to ``+-obs_clip`` (training, export and
    evaluation alike). ``init_std`` 0.5: the initial shared action std (see README, "no
    learn-to-fall": at 1.0 the action-rate penalty alone exceeds the tracking kernel's maximum).
    """

    num_envs: int = 4096
    rollout_steps: int = 24
    epochs: int = 5
    minibatches: int = 4
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    value_coef: float = 1.0
    value_clipped: bool = True
    entropy_coef: float = 0.05
    entropy_reduction: str = "mean"   # "mean" over action dims (our reading) or "sum" (literal rsl_rl)
    learning_rate: float = 1e-3
    schedule: str = "adaptive"        # "adaptive" (rsl_rl KL rule) or "fixed"
    desired_kl: float = 0.01
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    max_grad_norm: float = 1.0
    grad_clip: str = "per_network"    # "per_network" (actor and critic apart) or "global"
    gate_ce_coef: float = 0.1
    consistency_coef: float = 0.01
    transition_coef: float = 4.0      # the paper's "transition 4.0" (see transition_coef_on)
    transition_coef_on: str = "gate_ce"  # "gate_ce" (transition samples' CE weight) or "alignment"
    alignment_coef: float = 0.01
    gate_tau: float = 1.0
    init_std: float = 0.5
    # The actor's residual on the reference (learning/networks.py): the motion expert's joint
    # target starts at the command's joint positions. Off: the paper's actor (default pose + offset).
    reference_skip: bool = False
    # Seconds the skip's target leads the reference along its joint velocities (q_ref + lead qd_ref;
    # 0.02 = the control step: the next frame, as XMimic's skip); 0 the newest frame's q_ref.
    reference_skip_lead: float = 0.0
    normalizer_std_eps: float = 1e-4  # added to the running variance (std >= 0.01, as rsl_rl's eps)
    normalizer_warmup: bool = True    # statistics from one rollout before the first update
    # Which steps the actor's observation statistics take: "all" (default), or "command": only
    # the command regimes' (tracking, transition). Get-up states (lying, rising) widen the std of
    # the proprio (projected gravity 3-5x on the CPU dance runs), which shrinks the tracking
    # states' normalized inputs; "command" keeps the tracking scale, get-up inputs then reach
    # the +-obs_clip. The critic's statistics take every step either way.
    normalizer_from: str = "all"
    # A second training stage (not in the paper; both learners): "motion" holds the motion expert
    # and its reference skip at their values, and the actor's observation statistics with them,
    # while the gate, the recovery expert, the std and the critic learn: resume a tracking run
    # (stage 1, env.reset.recovery_fraction=0) with the recovery half on. "none": all learn.
    freeze: str = "none"
    obs_clip: float = 10.0            # normalized observations clipped to +-obs_clip
    # Observation normalizer update with the rollout's obs: after the epochs (default: the loss
    # then normalizes with the statistics the rollout acted with, so the PPO ratio and the approx
    # KL start at exactly 1 / 0), or before them (brax's order).
    normalize_before_update: bool = False

    def loss_config(self) -> PPOLossConfig:
        """The loss coefficients of this config, with the transition reading resolved."""
        on_ce = self.transition_coef_on == "gate_ce"
        return PPOLossConfig(
            entropy_coef=self.entropy_coef,
            alignment_coef=self.alignment_coef if on_ce else self.transition_coef,
            clip=self.clip, value_coef=self.value_coef, value_clipped=self.value_clipped,
            gate_ce_coef=self.gate_ce_coef, consistency_coef=self.consistency_coef,
            transition_ce_weight=self.transition_coef if on_ce else 1.0,
            entropy_reduction=self.entropy_reduction, obs_clip=self.obs_clip)


@dataclass(frozen=True)
class PPOLossConfig:
    """What ``losses.ppo_loss`` reads: the loss coefficients of one ``PPOConfig`` with the
    transition reading resolved. No defaults on purpose: it is derived
    (``PPOConfig.loss_config()``), never a second home for the learner's numbers."""

    entropy_coef: float
    alignment_coef: float             # weight of L_align (transition_coef under the "alignment" reading)
    clip: float
    value_coef: float
    value_clipped: bool
    gate_ce_coef: float
    consistency_coef: float
    transition_ce_weight: float       # c_i of transition samples in the gate cross-entropy
    entropy_reduction: str            # entropy over the action dims: "sum" (rsl_rl) or "mean"
    obs_clip: float | None            # normalized observations clipped to +-obs_clip (None: no clip)


@dataclass(frozen=True)
class WMConfig:
    """The world-model learner (``learner="wm"``, `learning.wm`; the SuperMimic family).

    Each iteration: ``collect_steps`` real env steps (policy mean + N(0, ``action_noise``^2)) into
    a ring buffer of ``buffer_size`` transitions (``buffer_size // num_envs`` slots per env); then
    ``model_fits`` world-model steps on ``model_batch`` open-loop windows of ``model_window``
    steps; one policy step by backpropagation through ``horizon`` imagined steps from
    ``policy_batch`` buffer states (soft terminations of temperature ``survival_temperature``,
    the critic bootstrapping at the horizon); ``critic_fits`` critic steps on the imagined
    TD(lambda) targets. Updates start once ``min_fill`` slots per env are filled.
    ``iterations_per_call`` iterations run as one compiled program per host call.

    Shared with PPO (one home each): ``ppo.num_envs`` (env count), ``ppo.gamma``, ``ppo.lam``
    (the critic's lambda), the gate-loss coefficients (``ppo.loss_config()``), ``ppo.init_std``,
    ``ppo.gate_tau``, ``ppo.obs_clip``, ``ppo.normalizer_std_eps``.
    """

    collect_steps: int = 2
    buffer_size: int = 1 << 20
    min_fill: int = 32
    iterations_per_call: int = 1
    model_hidden: tuple[int, ...] = (512, 512, 512)
    model_window: int = 8
    # Floors of the model loss's per-dimension scales (each dimension's one-step change std), one per
    # group of `wm.state_change`: root position, projected gravity, joint pos, root linear velocity,
    # root angular velocity, joint vel; () keeps 1e-6 everywhere. XMimic's: 3e-3,5e-3,3e-3,2e-2,5e-2,5e-2.
    model_error_floors: tuple[float, ...] = ()
    model_fits: int = 4
    model_batch: int = 4096
    model_lr: float = 3e-4
    model_max_grad_norm: float = 1.0
    horizon: int = 32
    policy_batch: int = 4096
    policy_lr: float = 3e-4
    policy_max_grad_norm: float = 1.0
    critic_lr: float = 1e-3
    critic_fits: int = 4
    critic_max_grad_norm: float = 1.0
    action_noise: float = 0.2         # std of the collection noise (action units), also in imagination unless imagine_noise >= 0
    imagine_noise: float = -1.0       # std of the imagined actions' noise; -1: action_noise (XMimic: 0)
    policy_b2: float = 0.999          # the policy optimizer's Adam second-moment decay (XMimic: 0.95)
    policy_clip_value: float = 0.0    # > 0: elementwise clip of the policy gradient after the norm clip (XMimic: 0.1)
    survival_temperature: float = 0.1  # soft termination: sigmoid((thr - err) / (temperature * thr))
    ema: float = 0.995                # EMA of the actor params: the policy evaluated and exported
    optimizer: str = "adam"           # "adam", or "muon" (optax.contrib.muon on the hidden weight matrices)
    # Share of the imagination's start states in the command regimes (tracking or transition), the
    # rest from recovery; -1: as they come in the buffer. Recovery episodes last far longer than
    # tracking ones (82 % of the env steps of the first H200 run were recovery), so uniform starts
    # give the policy's objective mostly get-up states; 0.5 weights the two as the paper's reset
    # split does. Drawn from 8 x policy_batch candidates; short of one kind, the other fills in.
    command_start_share: float = -1.0
    # The same for the world model's training windows (by the regime of each window's first
    # state): -1 as they come; 0.5 fits the model on the command regimes' states as much as on
    # get-up ones, where uniform windows give it mostly lying and rising robots.
    command_model_share: float = -1.0
    # What the command side of ``command_start_share`` draws from (`wm.start_kind`): "command" the
    # tracking and transition regimes; "tracking" the tracking regime; "tracking_reset" the tracking
    # regime of episodes begun by a tracking reset (no transition, nothing after a get-up). The rest
    # of the starts stay recovery states (the excluded ones only fill in when a kind runs short).
    command_starts_from: str = "command"
    # The imagined rollouts the critic is fit on: "all", or "command" (only those from command-regime
    # starts; a diagnostic of whether one critic for both regimes' values holds tracking back: the
    # recovery starts then bootstrap from values never fit there).
    critic_from: str = "all"
    # Weight of a recovery start's imagined return in the policy objective (command starts: 1).
    # Get-up returns are larger (2.5 x the kernel, no soft termination) and their gradients 3-4x
    # the tracking ones on CPU; < 1 keeps them from setting the actor's step. The gate losses are
    # unweighted.
    recovery_objective_weight: float = 1.0
    # Per-trajectory clip of the backpropagation through time (0: off). At every imagined step, each
    # start's cotangent on the imagined state (its float leaves together) is scaled down to at most
    # this many times the batch median of those norms, so a few chaotic trajectories cannot set the
    # batch's gradient direction (`clip_trajectory_cotangents`). The H100 stage 2 of
    # `policies/wm_moe_two_stage` had 14 bursts of actor-gradient norms of 300x to 2.6e6x its median
    # (its stage 1: at most 9x); of the 11 that came while the real reward per step stood at
    # +0.03-0.07, 9 were followed within 15 iterations by it falling below 0
    # (`docs/gpu_h100_stage2/grad_spikes.py`). The batch-global norm clip (``policy_max_grad_norm``)
    # bounds the step, not its direction.
    bptt_clip_ratio: float = 0.0
    # Which expert the imagined return's gradient trains (the MoE actor): "blend" (default) as the
    # gate blends them, so the motion expert also learns from get-up states in proportion to its
    # gate weight there; "regime": the privileged regime label routes it, the motion expert
    # learning only from command-regime states (and recovered-like ones), the recovery expert only
    # from recovery states; the action, the gate's gradient and the gate losses are unchanged.
    expert_credit: str = "blend"
    # What trains the MoE gate in the policy step: "return" (default, as PPO's surrogate reaches
    # the paper's gate) the imagined return's gradient through the blend plus the gate losses;
    # "labels" the gate losses alone (the privileged regime labels): the gate's parameters get no
    # gradient from the return (`hold_gate`); the experts' gradients are unchanged. Made for the
    # gate's drift to the motion expert on get-up states (the seventh stretch's lr=3e-4 arm: 0.85);
    # on the CPU it kept the gate on its labels with b2=0.95 and lost it with lr=3e-4 (README, "On
    # the CPU after the seventh stretch").
    gate_credit: str = "return"
    # What the gate losses on the imagined states differentiate (the MoE actor): "fixed" (default)
    # the actor's parameters at the imagined states held fixed, as PPO's gate losses do on its
    # rollout (the gate and the experts learn to label and align there); "imagined": also through
    # the imagined trajectory, so the cross-entropy's gradient flows back through the world model
    # into the earlier actions, and the experts learn to steer the robot into states the gate
    # labels easily (a get-up start's (0, 1) target pulls the blended action toward lying states).
    gate_loss_states: str = "fixed"


@dataclass(frozen=True)
class TrainConfig:
    """One training run: preset, actor kind, motions, env, learner, loop cadence.

    ``preset`` is the method (``moe`` paper / ``mlp`` Single-MLP actor / ``tracking_only``
    BeyondMimic-style baseline / ``stand`` the paper's static-standing extension: ``moe`` with the
    constant standing pose ``motions/stand.csv`` as the command), ``size`` ``full`` (4096 envs) or ``smoke`` (a few-minute CPU run).
    ``clip_frames`` > 0 truncates every motion clip to its first frames (quick trials and tests).
    ``checkpoint_every`` 0 saves only at the end of the run (a checkpoint is always written at the
    last iteration). ``max_nonfinite``: the run stops after this many non-finite (skipped) updates
    in a row.
    """

    preset: str = "moe"
    size: str = "full"
    actor: str = "moe"
    iterations: int = 30_000          # rsl_rl BeyondMimic max_iterations
    checkpoint_every: int = 500
    log_every: int = 1
    seed: int = 0
    motions: tuple[str, ...] = DEFAULT_MOTIONS
    getup_motions: tuple[str, ...] = DEFAULT_GETUP_MOTIONS
    clip_frames: int = 0
    segment_getups: bool = True       # get-up motions -> fall-to-stand segments (getup_segments.segment_getups)
    devices: int = 1                  # local devices the envs are sharded over (data parallel)
    keep_checkpoints: int = 5         # newest complete checkpoints kept (0: all); ~360 MB each at 4096 envs
    max_nonfinite: int = 3            # skipped (non-finite) updates in a row that stop the run
    learner: str = "ppo"              # "ppo" (the paper's) or "wm" (the world-model learner, WMConfig)
    compile_ahead: bool = True        # compile the loop's programs side by side at init (learning.common.compile_ahead)
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    wm: WMConfig = field(default_factory=WMConfig)


def make_config(preset: str = "moe", size: str = "full", overrides: list[str] | tuple[str, ...] = (),
                num_envs: int | None = None, **fields: Any) -> TrainConfig:
    """Preset config: ``moe`` | ``mlp`` | ``tracking_only`` | ``stand``, sized ``full`` | ``smoke``.

    ``stand`` is ``moe`` (actor, gate losses, recovery resets) with the static-standing command
    ``paths.STAND_MOTION`` (the default joint pose held still) instead of the dance; a
    ``motions=`` field still replaces it.

    ``num_envs`` replaces the size preset's ``ppo.num_envs``, ``fields`` replace top-level
    TrainConfig fields (e.g. ``iterations=2``), then ``overrides`` (``"ppo.num_envs=8"``,
    ``"env.reset.recovery_fraction=0"``) are applied. Validated."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if size not in SIZES:
        raise ValueError(f"unknown size preset {size!r}; choose one of {', '.join(SIZES)}")
    env, ppo, actor = EnvConfig(), PPOConfig(), "moe"
    motions = DEFAULT_MOTIONS
    if preset == "stand":
        motions = (STAND_MOTION,)
    elif preset == "mlp":
        actor = "mlp"
    elif preset == "tracking_only":
        actor = "mlp"
        env = dataclasses.replace(env, reset=dataclasses.replace(env.reset, recovery_fraction=0.0))
        ppo = dataclasses.replace(ppo, gate_ce_coef=0.0, consistency_coef=0.0, alignment_coef=0.0,
                                  transition_coef=0.0)
    cfg = TrainConfig(preset=preset, size=size, actor=actor, motions=motions, env=env, ppo=ppo)
    if size == "smoke":
        cfg = dataclasses.replace(cfg, iterations=3, checkpoint_every=0, log_every=1,
                                  ppo=dataclasses.replace(cfg.ppo, num_envs=32),
                                  wm=dataclasses.replace(cfg.wm, buffer_size=32 * 64, min_fill=2, model_window=4,
                                                         model_fits=2, model_batch=64, model_hidden=(128, 128),
                                                         horizon=8, policy_batch=32, critic_fits=2))
    if num_envs is not None:
        cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=num_envs))
    if fields:
        cfg = dataclasses.replace(cfg, **fields)
    cfg = apply_overrides(cfg, list(overrides))
    validate_config(cfg)
    return cfg


def validate_config(cfg: TrainConfig) -> None:
    """Raise ValueError with a clear message for an inconsistent config (before any compile)."""
    bad = [f"{name} must be a finite number, got {v}" for name, v in _nonfinite_numbers(cfg)]
    if bad:
        raise ValueError("; ".join(bad))
    p = cfg.ppo
    errs = []
    if cfg.preset not in PRESETS:
        errs.append(f"unknown preset {cfg.preset!r}; choose one of {', '.join(PRESETS)}")
    if cfg.size not in SIZES:
        errs.append(f"unknown size preset {cfg.size!r}; choose one of {', '.join(SIZES)}")
    if cfg.actor not in ACTORS:
        errs.append(f"unknown actor {cfg.actor!r}; choose one of {', '.join(ACTORS)}")
    for name in ("num_envs", "rollout_steps", "epochs", "minibatches"):
        if getattr(p, name) < 1:
            errs.append(f"ppo.{name} must be >= 1, got {getattr(p, name)}")
    if cfg.env.history < 1:
        errs.append(f"env.history must be >= 1 observation frames, got {cfg.env.history}")
    if cfg.env.warp_contacts_per_env < 1:
        errs.append(f"env.warp_contacts_per_env must be >= 1, got {cfg.env.warp_contacts_per_env}")
    if cfg.env.solver_iterations < 0:
        errs.append(f"env.solver_iterations must be >= 0 (0: the scene's), got {cfg.env.solver_iterations}")
    if cfg.env.physics_impl == "warp" and cfg.devices > 1:
        errs.append(f"env.physics_impl=warp runs on one device (devices={cfg.devices}): MuJoCo Warp's contact "
                    "table is shared by all worlds and is not sharded yet")
    if cfg.env.warp_njmax < 0:
        errs.append(f"env.warp_njmax must be >= 0 (0: derived from the contact budget), got {cfg.env.warp_njmax}")
    if cfg.devices < 1:
        errs.append(f"devices must be >= 1, got {cfg.devices}")
    elif p.num_envs >= 1 and p.minibatches >= 1 and p.num_envs % (p.minibatches * cfg.devices):
        errs.append(f"ppo.num_envs ({p.num_envs}) must be divisible by ppo.minibatches x devices "
                    f"({p.minibatches} x {cfg.devices}): minibatches split the env axis on every device")
    if p.num_envs >= 1 and p.minibatches >= 1 and p.num_envs % p.minibatches:
        errs.append(f"ppo.num_envs ({p.num_envs}) must be divisible by ppo.minibatches ({p.minibatches}): "
                    "minibatches split the env axis")
    if not 0.0 < p.gamma <= 1.0:
        errs.append(f"ppo.gamma must be in (0, 1], got {p.gamma}")
    if not 0.0 <= p.lam <= 1.0:
        errs.append(f"ppo.lam must be in [0, 1], got {p.lam}")
    for name in ("clip", "learning_rate", "desired_kl", "lr_min", "lr_max", "max_grad_norm", "gate_tau",
                 "init_std", "obs_clip"):
        if not getattr(p, name) > 0.0:
            errs.append(f"ppo.{name} must be > 0, got {getattr(p, name)}")
    if p.lr_min > p.lr_max:
        errs.append(f"ppo.lr_min ({p.lr_min}) must be <= ppo.lr_max ({p.lr_max})")
    for name in ("value_coef", "entropy_coef", "gate_ce_coef", "consistency_coef", "alignment_coef",
                 "transition_coef", "normalizer_std_eps"):
        if getattr(p, name) < 0.0:
            errs.append(f"ppo.{name} must be >= 0, got {getattr(p, name)}")
    w = cfg.wm
    for name in ("collect_steps", "buffer_size", "min_fill", "iterations_per_call", "model_window", "model_fits",
                 "model_batch", "horizon", "policy_batch", "critic_fits"):
        if getattr(w, name) < 1:
            errs.append(f"wm.{name} must be >= 1, got {getattr(w, name)}")
    for name in ("model_lr", "policy_lr", "critic_lr", "model_max_grad_norm", "policy_max_grad_norm",
                 "critic_max_grad_norm", "survival_temperature"):
        if not getattr(w, name) > 0.0:
            errs.append(f"wm.{name} must be > 0, got {getattr(w, name)}")
    if not 0.0 <= w.ema < 1.0:
        errs.append(f"wm.ema must be in [0, 1), got {w.ema}")
    if not 0.0 <= w.recovery_objective_weight < float("inf"):
        errs.append(f"wm.recovery_objective_weight must be finite and >= 0, got {w.recovery_objective_weight}")
    if w.command_starts_from != "command" and w.command_start_share < 0.0:
        errs.append(f"wm.command_starts_from={w.command_starts_from} narrows the command side of "
                    "wm.command_start_share; set that to a share in [0, 1] (it is -1: starts as they come)")
    if w.action_noise < 0.0:
        errs.append(f"wm.action_noise must be >= 0, got {w.action_noise}")
    if not (w.imagine_noise >= 0.0 or w.imagine_noise == -1.0):
        errs.append(f"wm.imagine_noise must be >= 0 or -1 (the collection's action_noise), got {w.imagine_noise}")
    if not 0.0 <= w.policy_b2 < 1.0:
        errs.append(f"wm.policy_b2 must be in [0, 1), got {w.policy_b2}")
    if not (w.bptt_clip_ratio == 0.0 or 1.0 <= w.bptt_clip_ratio < float("inf")):
        errs.append(f"wm.bptt_clip_ratio must be 0 (off) or a finite ratio >= 1 to the batch median, "
                    f"got {w.bptt_clip_ratio}")
    if not w.policy_clip_value >= 0.0:
        errs.append(f"wm.policy_clip_value must be >= 0 (0: off), got {w.policy_clip_value}")
    if p.freeze == "motion" and cfg.actor != "moe":
        errs.append(f"ppo.freeze=motion holds the MoE actor's motion expert; actor {cfg.actor!r} has none")
    if cfg.learner == "wm" and w.gate_credit == "labels" and cfg.actor != "moe":
        errs.append(f"wm.gate_credit=labels holds the MoE gate out of the return; actor {cfg.actor!r} has none "
                    "(use wm.gate_credit=return)")
    if cfg.learner == "wm" and w.gate_credit == "labels" and w.gate_loss_states != "fixed":
        errs.append("wm.gate_credit=labels trains the gate by the gate losses at the imagined states held "
                    f"fixed; wm.gate_loss_states={w.gate_loss_states!r} reads the held rollout (use wm.gate_loss_states=fixed)")
    if cfg.learner == "wm" and w.expert_credit == "regime" and cfg.actor != "moe":
        errs.append(f"wm.expert_credit=regime routes the MoE experts' gradients; actor {cfg.actor!r} has none "
                    "(use wm.expert_credit=blend)")
    for name in ("command_start_share", "command_model_share"):
        v = getattr(w, name)
        if not (v == -1.0 or 0.0 <= v <= 1.0):
            errs.append(f"wm.{name} must be in [0, 1] or -1 (as in the buffer), got {v}")
    if not (math.isfinite(p.reference_skip_lead) and p.reference_skip_lead >= 0.0):
        errs.append(f"ppo.reference_skip_lead must be a finite number of seconds >= 0, got {p.reference_skip_lead}")
    elif p.reference_skip_lead > 0.0 and not p.reference_skip:
        errs.append("ppo.reference_skip_lead needs ppo.reference_skip=true (it leads the skip's target)")
    if w.model_error_floors and (len(w.model_error_floors) != 6
                                 or not all(math.isfinite(f) and f > 0.0 for f in w.model_error_floors)):
        errs.append("wm.model_error_floors must be empty or 6 finite values > 0 (root position, projected "
                    f"gravity, joint pos, root linear velocity, root angular velocity, joint vel), got {w.model_error_floors}")
    if not w.model_hidden or any(h < 1 for h in w.model_hidden):
        errs.append(f"wm.model_hidden must be one or more layer widths >= 1, got {w.model_hidden}")
    if cfg.learner == "wm" and p.num_envs >= 1:
        slots = w.buffer_size // p.num_envs
        need = max(w.min_fill, w.model_window + 1)
        if slots < need:
            errs.append(f"wm.buffer_size ({w.buffer_size}) holds {slots} slot(s) per env at ppo.num_envs={p.num_envs}; "
                        f"the learner needs >= {need} (wm.min_fill, wm.model_window + 1)")
        if cfg.iterations % w.iterations_per_call:
            errs.append(f"iterations ({cfg.iterations}) must be a multiple of wm.iterations_per_call "
                        f"({w.iterations_per_call})")
        if cfg.devices > 1:
            errs.append(f"learner=wm runs on one device (devices={cfg.devices})")
    values = {"env.physics_impl": cfg.env.physics_impl, "env.warp_graph_mode": cfg.env.warp_graph_mode,
              "learner": cfg.learner, "wm.optimizer": w.optimizer, "wm.expert_credit": w.expert_credit,
              "wm.gate_credit": w.gate_credit,
              "wm.command_starts_from": w.command_starts_from, "wm.critic_from": w.critic_from,
              "wm.gate_loss_states": w.gate_loss_states,
              "env.regime.recovery_similarity": cfg.env.regime.recovery_similarity,
              "env.rewards.weight_units": cfg.env.rewards.weight_units,
              **{f"ppo.{k}": getattr(p, k) for k in ("schedule", "entropy_reduction", "grad_clip",
                                                      "transition_coef_on", "normalizer_from", "freeze")}}
    errs += [m for m in (choice_error(k, values[k]) for k in CHOICES) if m]
    if not cfg.env.action_clip > 0.0:
        errs.append(f"env.action_clip must be > 0, got {cfg.env.action_clip}")
    if cfg.iterations < 1:
        errs.append(f"iterations must be >= 1, got {cfg.iterations}")
    if cfg.checkpoint_every < 0:
        errs.append(f"checkpoint_every must be >= 0 (0: only at the end), got {cfg.checkpoint_every}")
    if cfg.keep_checkpoints < 0:
        errs.append(f"keep_checkpoints must be >= 0 (0: keep all), got {cfg.keep_checkpoints}")
    if cfg.log_every < 1:
        errs.append(f"log_every must be >= 1, got {cfg.log_every}")
    if cfg.max_nonfinite < 1:
        errs.append(f"max_nonfinite must be >= 1, got {cfg.max_nonfinite}")
    if cfg.clip_frames < 0 or cfg.clip_frames == 1:
        errs.append(f"clip_frames must be 0 (keep whole clips) or >= 2, got {cfg.clip_frames}")
    if not cfg.motions:
        errs.append("no command motions given")
    if not cfg.getup_motions:
        errs.append("no get-up motions given")
    rg = cfg.env.regime
    if not cfg.env.reset.getup_start_last_s >= 0.0:
        errs.append(f"env.reset.getup_start_last_s must be >= 0 (seconds; 0 = the whole segment), "
                    f"got {cfg.env.reset.getup_start_last_s}")
    if not 0.0 <= rg.assist_weight <= 1.0:
        errs.append(f"env.regime.assist_weight must be in [0, 1] (a share of the robot's weight), got {rg.assist_weight}")
    if not 0.0 < rg.assist_step <= 1.0:
        errs.append(f"env.regime.assist_step must be in (0, 1], got {rg.assist_step}")
    rf = cfg.env.reset.recovery_fraction
    if not 0.0 <= rf <= 1.0:
        errs.append(f"env.reset.recovery_fraction must be in [0, 1], got {rf}")
    if errs:
        raise ValueError("; ".join(errs))


def _nonfinite_numbers(obj, prefix: str = ""):
    """``(dotted field name, value)`` of every NaN/Inf float in a nested config (tuples too)."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v):
            yield from _nonfinite_numbers(v, name + ".")
        elif isinstance(v, (tuple, list)):
            for i, x in enumerate(v):
                if isinstance(x, float) and not math.isfinite(x):
                    yield f"{name}[{i}]", x
        elif isinstance(v, float) and not math.isfinite(v):
            yield name, v


def config_to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(d: dict) -> TrainConfig:
    """Inverse of ``config_to_dict`` (lists back to tuples); unknown keys are an error. A config
    written before get-up segmentation existed (no ``segment_getups`` key) keeps whole clips; a
    world-model config written before ``wm.gate_loss_states`` existed keeps its gate losses
    through the imagined trajectory ("imagined"), as it trained."""
    d = dict(d)
    d.pop("run_id", None)  # config.json also records the run's id (not a setting)
    d.setdefault("segment_getups", False)
    if isinstance(d.get("wm"), dict) and "gate_loss_states" not in d["wm"]:
        d["wm"] = dict(d["wm"], gate_loss_states="imagined")
    return _from_dict(TrainConfig(), d, "config")


def _from_dict(default, d: dict, where: str):
    names = {f.name for f in dataclasses.fields(default)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}")
    kw = {}
    for k, v in d.items():
        cur = getattr(default, k)
        if dataclasses.is_dataclass(cur):
            kw[k] = _from_dict(cur, v, f"{where}.{k}")
        elif isinstance(cur, tuple):
            kw[k] = tuple(v)
        else:
            kw[k] = v
    return dataclasses.replace(default, **kw)


def apply_overrides(cfg, overrides: list[str]):
    """Apply `a.b.c=value` overrides to nested frozen dataclasses; clear errors on bad keys."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected KEY=VALUE, e.g. env.rewards.lambda_get=3.0")
        key, raw = item.split("=", 1)
        cfg = _set(cfg, key.strip().split("."), raw.strip(), key)
    return cfg


def _set(obj, path, raw, full):
    names = {f.name: f for f in dataclasses.fields(obj)}
    if path[0] not in names:
        raise ValueError(f"override {full!r}: {type(obj).__name__} has no field {path[0]!r}; "
                         f"fields: {', '.join(sorted(names))}")
    cur = getattr(obj, path[0])
    if len(path) > 1:
        if not dataclasses.is_dataclass(cur):
            raise ValueError(f"override {full!r}: {path[0]!r} is not a section")
        return dataclasses.replace(obj, **{path[0]: _set(cur, path[1:], raw, full)})
    return dataclasses.replace(obj, **{path[0]: _parse(cur, raw, full)})


def _parse(cur, raw, full):
    try:
        if isinstance(cur, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return raw.lower() in ("true", "1")
        if isinstance(cur, int):
            return int(raw)
        if isinstance(cur, float):
            return float(raw)
        if isinstance(cur, tuple) and cur and all(isinstance(v, int) for v in cur):  # layer widths: any length
            return tuple(int(v) for v in raw.strip("()[]").split(",") if v.strip())
        if isinstance(cur, tuple):  # a fixed-length float tuple; an empty default takes any length
            vals = tuple(float(v) for v in raw.strip("()[]").split(",") if v.strip())
            if cur and len(vals) != len(cur):
                raise ValueError
            return vals
        if isinstance(cur, str):
            return raw
    except ValueError:
        raise ValueError(f"override {full!r}: expected a value like {cur!r}") from None
    raise ValueError(f"override {full!r}: cannot set a field of type {type(cur).__name__}")


def relocate_motions(cfg: TrainConfig) -> tuple[TrainConfig, list[str]]:
    """A run carried to another machine (a resume artifact, a published policy folder) names its
    motion files by the paths of the machine it was made on. A path that does not exist here is
    replaced by the file of the same name in the LAFAN1 folder (``paths.lafan_dir()``) or in the
    embedded ``motions/``, where there is one; paths that exist, or have no such file, stay (the
    loader then names the missing file). Returns (config, ["old -> new", ...])."""
    from pathlib import Path
    moved: list[str] = []

    def fix(paths: tuple[str, ...]) -> tuple[str, ...]:
        out = []
        for p in paths:
            new = p
            if not Path(p).exists():
                for d in (lafan_dir(), MOTIONS_DIR):
                    cand = d / Path(p).name
                    if cand.is_file():
                        new = str(cand)
                        moved.append(f"{p} -> {new}")
                        break
            out.append(new)
        return tuple(out)
    return dataclasses.replace(cfg, motions=fix(cfg.motions), getup_motions=fix(cfg.getup_motions)), moved
