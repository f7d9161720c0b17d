"""The world-model learner beside PPO (the SuperMimic family): the same env, MoE actor, gate
losses, logs, checkpoints and export, the policy trained by backpropagation through rollouts
imagined in a learned model of the robot.

One iteration (``WMTrainer``; ``config.WMConfig`` holds every number), one compiled program:

  rollout(ts)   **collect**: ``collect_steps`` steps of the real MJX env (all regimes, the
                failure-adaptive sampler, the reset pool of PPO), the online actor's mean plus
                N(0, action_noise^2); **store** each transition (the env state as
                `compact_state`, the applied action, done) in the ring `Buffer`.
  update(ts, traj)
    ``_fit_model``   **fit the world model** ``model_fits`` times on open-loop windows of
                     ``model_window`` steps: errors normalized per dimension by the running
                     std of each quantity's one-step change, masked after a done (the loss of
                     every window step is logged);
    ``_imagine``     **update the policy** once: ``policy_batch`` buffer states, ``horizon``
                     steps through the frozen world model (gradients flow through its inputs),
                     each successor scored by the env's own reward code (`G1Env.successor` on
                     the predicted state: the Gaussian kernels on the differentiable forward
                     kinematics of the key bodies, joint limit, action rate, the recovery
                     regime's reward and the transition blend), tracking terminations soft
                     (`terminations.soft_survival`), the critic bootstrapping at the horizon
                     (SHAC); the gate losses of PPO (`losses.gate_losses`) on the imagined
                     states with their regime labels, each state held fixed as PPO's rollout
                     states are (``wm.gate_loss_states``, `imagined_gate_losses`);
    ``_fit_critic``  **fit the critic** ``critic_fits`` times on the imagined TD(lambda) targets
                     (``wm.critic_from="command"``: only those of rollouts from command starts);
    EMA              ``params["actor"]`` is the EMA (``wm.ema``) of the online actor: the policy
                     evaluated and exported (export / evaluate / render read ``params`` as for PPO;
                     ``export --actor online`` takes the online one); logged: ``wm/ema_gap_actor``
                     (||EMA - online|| / ||online||) and ``wm/update_norm_actor`` (the Adam step);
    ``_guard``       a non-finite update is skipped (state kept), as PPO's.

The world model (`WorldModel`, a LayerNorm MLP) reads heading-invariant robot features (root
height, projected gravity, root linear velocity in the root frame, root angular velocity, joint
positions and velocities), the action and the randomization context (the critic's
``randomization`` block), and predicts the root and joint velocity increments (root linear in
the root frame); positions follow by semi-implicit integration (`integrate`).

Python API: as PPO's ``Trainer`` (``init``, ``rollout``, ``update``, ``train_step``,
``abstract_state``, ``compile_s``); the host loop is ``runs.train.train`` (``--learner wm``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from stablemimic_jax import math as M
from stablemimic_jax.config import TrainConfig, check_choice, validate_config
from stablemimic_jax.envs import features as F
from stablemimic_jax.envs import terminations as T
from stablemimic_jax.envs.randomization import randomized_model
from stablemimic_jax.envs.regimes import RECOVERY, TRACKING
from stablemimic_jax.envs.sampler import SamplerState, update_from_rollout
from stablemimic_jax.learning import networks as N
from stablemimic_jax.learning.losses import gate_losses, masked_mean
from stablemimic_jax.learning.common import (INFO_KEYS, Compiled, add_env_steps, compile_ahead, frozen_mask,
                                             hold_frozen, load_libraries, module_mask, normalizer_metrics,
                                             normalizer_weights, rollout_metrics, without_frozen)
from stablemimic_jax.learning.state import DIAG_PREFIX, GUARD_METRIC, all_finite, strong_types
from stablemimic_jax.robots import get_robot
from stablemimic_jax.robots.spec import RobotSpec
from stablemimic_jax.sim import physics as P

# The env-state fields a buffer transition keeps beside (qpos, qvel): everything `G1Env.successor`
# and the observation producers read. The physics state is rebuilt by kinematics (`expand_state`).
STATE_FIELDS = ("actor_hist", "critic_hist", "regime", "cmd_clip", "cmd_frame", "get_clip", "get_frame",
                "align_xy", "steps", "err_steps", "trans_steps", "recovered_like", "last_action",
                "push_countdown", "rand", "start_library", "assist", "ep_track", "ep_budget")
# The MoE actor's outputs the gate losses read (`losses.gate_losses`).
GATE_AUX = ("gate_logits", "gate_weights", "expert_means")


# ====================================================================== world model
class WorldModel(nn.Module):
    """Deterministic MLP with LayerNorm: normalized features -> normalized velocity increments."""

    hidden: tuple[int, ...]
    out_dim: int

    @nn.compact
    def __call__(self, x):
        for i, h in enumerate(self.hidden):
            x = nn.silu(nn.LayerNorm(name=f"norm_{i}")(nn.Dense(h, name=f"dense_{i}")(x)))
        # zero output layer: the first prediction is the mean increment of the buffer
        return nn.Dense(self.out_dim, kernel_init=nn.initializers.zeros, name="out")(x)


def model_features(qpos, qvel, action, context):
    """Heading-invariant inputs: root height 1, projected gravity 3, root linear velocity in the
    root frame 3, root angular velocity (local, as MuJoCo's free joint) 3, joint pos J, joint vel J,
    action J, randomization context."""
    q = qpos[..., 3:7]
    return jnp.concatenate([qpos[..., 2:3], M.projected_gravity(q), M.quat_rotate_inv(q, qvel[..., :3]),
                            qvel[..., 3:6], qpos[..., 7:], qvel[..., 6:], action, context], axis=-1)


def velocity_increment(qpos, qvel, qvel_next):
    """The model's target: (root linear increment in the root frame at t, root angular increment,
    joint velocity increments); the inverse of `integrate`'s velocity update."""
    q = qpos[..., 3:7]
    return jnp.concatenate([M.quat_rotate_inv(q, qvel_next[..., :3] - qvel[..., :3]),
                            qvel_next[..., 3:] - qvel[..., 3:]], axis=-1)


def _quat_exp(w, dt):
    """Unit quaternion of the rotation ``w * dt`` (axis-angle), safe at zero."""
    v = w * (0.5 * dt)
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    n = jnp.sqrt(n2 + 1e-12)
    return jnp.concatenate([jnp.cos(n), jnp.sin(n) / n * v], axis=-1)


def integrate(qpos, qvel, increment, dt):
    """Semi-implicit Euler: velocities first (``increment``, see `velocity_increment`), then the
    positions with the new velocities (root orientation by the local angular velocity)."""
    q = qpos[..., 3:7]
    v = qvel[..., :3] + M.quat_rotate(q, increment[..., :3])
    rest = qvel[..., 3:] + increment[..., 3:]
    qvel_n = jnp.concatenate([v, rest], axis=-1)
    quat = M.normalize(M.quat_mul(q, _quat_exp(rest[..., :3], dt)))
    qpos_n = jnp.concatenate([qpos[..., :3] + v * dt, quat, qpos[..., 7:] + rest[..., 3:] * dt], axis=-1)
    return qpos_n, qvel_n


def state_change(qpos, qvel, qpos_n, qvel_n):
    """Per-dimension change over one step in the root frame at t (the model loss's units):
    root position 3, projected gravity 3, joint pos J, root linear velocity 3, root angular
    velocity 3, joint vel J."""
    q = qpos[..., 3:7]
    return jnp.concatenate([
        M.quat_rotate_inv(q, qpos_n[..., :3] - qpos[..., :3]),
        M.projected_gravity(qpos_n[..., 3:7]) - M.projected_gravity(q),
        qpos_n[..., 7:] - qpos[..., 7:],
        M.quat_rotate_inv(q, qvel_n[..., :3] - qvel[..., :3]),
        qvel_n[..., 3:6] - qvel[..., 3:6], qvel_n[..., 6:] - qvel[..., 6:]], axis=-1)


def error_floor(floors: tuple[float, ...], nj: int, nv: int) -> jax.Array:
    """The model loss's scale floor per `state_change` dimension from ``wm.model_error_floors`` (one
    per group: root position 3, projected gravity 3, joint pos nj, root linear velocity 3, root
    angular velocity 3, joint vel nv - 6); () gives 1e-6 everywhere."""
    sizes = (3, 3, nj, 3, 3, nv - 6)
    return jnp.asarray(np.repeat(np.asarray(floors or (1e-6,) * len(sizes), np.float32), sizes))


def state_error(ref_qpos, ref_qvel, qpos, qvel):
    """(predicted - real) in the units of `state_change` (the real state's root frame)."""
    return state_change(ref_qpos, ref_qvel, qpos, qvel)


# ====================================================================== replay buffer
@struct.dataclass
class Buffer:
    """Ring buffer of real transitions, time-major ``(slots, num_envs, ...)``: ``state`` (the
    `compact_state` before the action), ``action`` (as applied, clipped), ``done`` (the step ended
    the episode: the next slot holds a reset). All envs write the same slot each step."""

    items: dict
    ptr: jax.Array    # () int32 next slot to write
    count: jax.Array  # () int32 slots written (<= slots)

    @property
    def slots(self) -> int:
        return jax.tree.leaves(self.items)[0].shape[0]


def compact_state(state) -> dict:
    """What a buffer transition keeps of an env ``State``: (qpos, qvel) and `STATE_FIELDS`."""
    return dict(qpos=state.data.qpos, qvel=state.data.qvel, **{k: getattr(state, k) for k in STATE_FIELDS})


def chronological_slot(buf: Buffer, i):
    """Slot of the ``i``-th oldest written transition."""
    return (buf.ptr - buf.count + i) % buf.slots


class ModelWindow(NamedTuple):
    qpos: jax.Array     # (W+1, n, nq) real states
    qvel: jax.Array
    action: jax.Array   # (W, n, J)
    done: jax.Array     # (W, n)
    context: jax.Array  # (W, n, C) each step's context (the randomization, fixed in an episode; the assist force share)
    command: jax.Array | None = None  # (n,) 1 where the window starts in a command regime (the logs' split)


# ====================================================================== state
@struct.dataclass
class WMTrainingState:
    """Everything a ``wm`` run needs to continue exactly (checkpointed whole; the artifact leaves
    out ``env_state`` and ``buffer``, which a resume re-collects)."""

    params: Any          # {"actor": EMA actor (evaluated, exported), "critic": critic}
    actor: Any           # the online actor's params (the one the policy step updates)
    model: Any           # world-model params
    opt_state: Any       # {"actor", "critic", "model"} optax states
    normalizer: Any      # {"actor", "critic"} running observation statistics (as PPO's)
    model_stats: Any     # {"features", "increment", "change"} running statistics of the world model
    sampler: SamplerState
    env_state: Any
    buffer: Buffer
    lr: jax.Array        # () the policy's learning rate (for the common log and guard)
    iteration: jax.Array
    env_steps: jax.Array
    rng: jax.Array


class Collected(NamedTuple):
    """Time-major ``(collect_steps, B, ...)`` real steps: what ``rollout_metrics`` reads."""

    rewards: jax.Array
    values: jax.Array
    dones: jax.Array
    regime: jax.Array
    motion_weight: jax.Array
    gate_target: jax.Array
    obs: jax.Array
    critic_obs: jax.Array
    info: dict


def credit_by_regime(gate_weights, expert_means, motion):
    """The MoE mean ``w_m mu_m + w_r mu_r`` (the same value as the actor's) with each expert's
    gradient kept only where the regime label says it acts (``wm.expert_credit="regime"``):
    ``motion`` 1 keeps the motion expert's, 0 the recovery expert's; the gate's is kept."""
    keep = lambda mu, k: k * mu + (1.0 - k) * jax.lax.stop_gradient(mu)
    mu_m = keep(expert_means[..., N.GATE_MOTION, :], motion[..., None])
    mu_r = keep(expert_means[..., N.GATE_RECOVERY, :], 1.0 - motion[..., None])
    return (gate_weights[..., N.GATE_MOTION:N.GATE_MOTION + 1] * mu_m
            + gate_weights[..., N.GATE_RECOVERY:N.GATE_RECOVERY + 1] * mu_r)


def hold_gate(actor_params):
    """The actor's params with the MoE gate's under ``stop_gradient`` (``wm.gate_credit="labels"``):
    the same actor, but what it drives (the imagined return) trains the experts, not the gate;
    the gate still weighs and still passes gradient through its inputs."""
    return jax.tree.map(lambda held, x: jax.lax.stop_gradient(x) if held else x,
                        module_mask(actor_params, ("gate",)), actor_params)


def pick_by_share(command, key, n: int, share: float, other=None):
    """Indices of ``n`` of the candidates (``command``: (m,) bool, the candidate is of the command
    kind), round(share n) command ones first, then the rest from ``other`` ((m,) bool, disjoint;
    default: every candidate not of the command kind); each a random pick of its kind without
    repeats, a kind with too few candidates filled in by new ones of the others."""
    command = command.astype(jnp.float32)
    other = 1.0 - command if other is None else other.astype(jnp.float32)
    u = jax.random.uniform(key, command.shape)  # score > 1 for the wanted kind: top-k is a random pick of it
    n_cmd = int(round(share * n))
    _, i_cmd = jax.lax.top_k(command + u, n_cmd)
    _, i_rec = jax.lax.top_k((other + u).at[i_cmd].set(-jnp.inf), n - n_cmd)  # no repeats
    return jnp.concatenate([i_cmd, i_rec])


def start_kind(state: dict, kind: str):
    """Which compact states count as the command kind of `pick_by_share`: ``"command"`` the command
    regimes (tracking, transition); ``"tracking"`` the tracking regime only; ``"tracking_reset"``
    the tracking regime of episodes begun by a tracking reset (no state after a get-up)."""
    check_choice("wm.command_starts_from", kind)
    if kind == "command":
        return state["regime"] != RECOVERY
    tracking = state["regime"] == TRACKING
    return tracking if kind == "tracking" else tracking & (state["start_library"] == 0)


@jax.custom_vjp
def _clip_rows(leaves: tuple, ratio):
    return leaves


def _clip_rows_fwd(leaves, ratio):
    return leaves, ratio


def _clip_rows_bwd(ratio, cts):
    norm = jnp.sqrt(sum(jnp.sum(jnp.square(c.reshape(c.shape[0], -1)), axis=1) for c in cts))
    cap = ratio * jnp.nanmedian(jnp.where(norm > 0.0, norm, jnp.nan))  # all zero: NaN, nothing clipped
    scale = jnp.where(norm > cap, cap / jnp.maximum(norm, 1e-30), 1.0)
    return tuple(c * scale.reshape((-1,) + (1,) * (c.ndim - 1)).astype(c.dtype) for c in cts), jnp.zeros_like(ratio)


_clip_rows.defvjp(_clip_rows_fwd, _clip_rows_bwd)


def clip_trajectory_cotangents(tree, ratio: float):
    """Identity forward. Backward (``wm.bptt_clip_ratio``): each row's (the leading batch axis)
    cotangent, its norm taken over all float leaves of ``tree`` together, scaled down to at most
    ``ratio`` x the batch median of the non-zero row norms; rows below keep theirs exactly. Applied
    to the imagined state at every step, it bounds each trajectory's share of the policy gradient
    through time; ``ratio`` 0 returns ``tree`` untouched."""
    if ratio <= 0.0:
        return tree
    leaves, treedef = jax.tree.flatten(tree)
    idx = [i for i, x in enumerate(leaves) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    clipped = _clip_rows(tuple(leaves[i] for i in idx), jnp.asarray(ratio, jnp.float32))
    for i, x in zip(idx, clipped):
        leaves[i] = x
    return jax.tree.unflatten(treedef, leaves)


def make_optimizer(lr: float, max_grad_norm: float, kind: str = "adam", b2: float = 0.999,
                   clip_value: float = 0.0) -> optax.GradientTransformation:
    """Gradient-norm clip, then (``clip_value`` > 0) an elementwise clip to +-clip_value, then Adam
    with second-moment decay ``b2``, or Muon (``optax.contrib.muon``: Newton-Schulz orthogonalized
    momentum on 2-D weight matrices, Adam with ``b2`` on biases, norms and scalars). XMimic's
    policy optimizer is the global clip 1.0, the elementwise clip 0.1 and b2 = 0.95."""
    check_choice("wm.optimizer", kind)
    inner = optax.adam(lr, b2=b2) if kind == "adam" else optax.contrib.muon(lr, adam_b2=b2)
    clip = [optax.clip(clip_value)] if clip_value > 0.0 else []
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), *clip, inner)


def _stats(shape_or_dim) -> Any:
    return N.running_statistics.init_state(jnp.zeros((shape_or_dim,)))


def _normalize(x, st):
    return N.running_statistics.normalize(x, st)


def _denormalize(x, st):
    return N.running_statistics.denormalize(x, st)


# ====================================================================== trainer
class WMTrainer:
    """Env, actor-critic, world model, buffer and the compiled collect / update of one config."""

    def __init__(self, cfg: TrainConfig, command=None, getup=None, robot: RobotSpec | None = None):
        validate_config(cfg)
        robot = robot or get_robot(cfg.env.robot)
        from stablemimic_jax.envs.env import G1Env  # heavy import (mujoco / mjx)

        self.cfg = cfg
        self.mesh = None
        if command is None or getup is None:
            command, getup = load_libraries(cfg, robot)
        self.env = env = G1Env(command, getup, cfg.env, robot=robot, num_envs=cfg.ppo.num_envs)
        p, w = cfg.ppo, cfg.wm
        self.networks = N.make_networks(cfg.actor, gate_tau=p.gate_tau, init_std=p.init_std, layout=env.layout,
                                        reference_skip=p.reference_skip, robot=env.robot,
                                        reference_skip_lead=p.reference_skip_lead)
        self.loss_config = p.loss_config()
        # Imagination runs on MJX's JAX kinematics whatever env.physics_impl is.
        self.kin_model = P.put_model(env.mj_model, impl="jax")
        self.kin_data0 = P.make_data(self.kin_model, env.mj_model)
        self.nq, self.nv, self.nj = env.mj_model.nq, env.mj_model.nv, env.num_joints
        # features.randomization, then (assist curriculum on) the assist force's share of the weight
        self.context_dim = 6 + (1 if cfg.env.regime.assist_weight > 0.0 else 0)
        self.model_net = WorldModel(tuple(w.model_hidden), self.nv)
        self.feature_dim = 1 + 3 + 3 + 3 + 3 * self.nj + self.context_dim
        self.change_dim = 3 + 3 + self.nj + self.nv
        self.error_floor = error_floor(w.model_error_floors, self.nj, self.nv)
        self.slots = w.buffer_size // p.num_envs
        self.opt = dict(actor=make_optimizer(w.policy_lr, w.policy_max_grad_norm, w.optimizer, w.policy_b2,
                                             w.policy_clip_value),
                        critic=make_optimizer(w.critic_lr, w.critic_max_grad_norm, w.optimizer),
                        model=make_optimizer(w.model_lr, w.model_max_grad_norm, w.optimizer))
        self._vreset = jax.vmap(env.reset, in_axes=(0, None))
        self._vstep = jax.vmap(env.step, in_axes=(0, 0, None, 0))
        self._init = Compiled(self._init_fn, (), "init")
        self.rollout = Compiled(self._rollout_fn, (0,), "rollout")
        self.update = Compiled(self._update_fn, (0,), "update")
        self.train_step = Compiled(self._train_step_fn, (0,), "train_step")
        self._warm = Compiled(self._warm_fn, (0,), "normalizer_warmup")
        self.iterations_per_call = w.iterations_per_call

    # ------------------------------------------------------------------ init
    def init_params(self, seed: int | None = None):
        key = jax.random.PRNGKey(self.cfg.seed if seed is None else seed)
        return self.networks.init(jax.random.split(key, 3)[0])

    def _empty_buffer(self, env_state) -> Buffer:
        one = compact_state(env_state)
        items = dict(state=one, action=jnp.zeros((self.cfg.ppo.num_envs, self.nj)),
                     done=jnp.zeros((self.cfg.ppo.num_envs,)))
        items = jax.tree.map(lambda x: jnp.zeros((self.slots,) + x.shape, x.dtype), items)
        return Buffer(items=items, ptr=jnp.zeros((), jnp.int32), count=jnp.zeros((), jnp.int32))

    def _init_fn(self, key):
        k_net, k_env, k_run, k_model = jax.random.split(key, 4)
        params = self.networks.init(k_net)
        model = self.model_net.init(k_model, jnp.zeros((1, self.feature_dim)))["params"]
        opt_state = dict(actor=self.opt["actor"].init(params["actor"]),
                         critic=self.opt["critic"].init(params["critic"]), model=self.opt["model"].init(model))
        sampler = self.env.init_sampler()
        env_state = self._vreset(jax.random.split(k_env, self.cfg.ppo.num_envs), sampler)
        norm = N.init_normalizer_params(std_eps=self.cfg.ppo.normalizer_std_eps, layout=self.env.layout)
        stats = dict(features=_stats(self.feature_dim), increment=_stats(self.nv), change=_stats(self.change_dim))
        ts = WMTrainingState(params=params, actor=params["actor"], model=model, opt_state=opt_state, normalizer=norm,
                             model_stats=stats, sampler=sampler, env_state=env_state,
                             buffer=self._empty_buffer(env_state), lr=jnp.asarray(self.cfg.wm.policy_lr, jnp.float32),
                             iteration=jnp.zeros((), jnp.int32), env_steps=jnp.zeros(2, jnp.int32), rng=k_run)
        return strong_types(ts)

    def init(self, seed: int | None = None, warmup: bool | None = None) -> WMTrainingState:
        """Fresh state; with ``ppo.normalizer_warmup`` one collection seeds the observation
        statistics first (its transitions stay in the buffer)."""
        warmup = self.cfg.ppo.normalizer_warmup if warmup is None else warmup
        compile_ahead(self, warmup=warmup)
        ts = self._init(jax.random.PRNGKey(self.cfg.seed if seed is None else seed))
        if warmup:
            ts, traj = self.rollout(ts)
            ts = self._warm(ts, traj)
        return ts

    def _warm_fn(self, ts, traj: Collected):
        norm = self.networks.update_normalizer(ts.normalizer, traj.obs, traj.critic_obs,
                                               normalizer_weights(self.cfg, traj.regime))
        return strong_types(ts.replace(normalizer=norm))

    def abstract_state(self) -> WMTrainingState:
        return jax.eval_shape(self._init_fn, jax.random.PRNGKey(0))

    # ------------------------------------------------------------------ kinematic states
    def _context(self, s):
        """The world model's context of one env state (a `compact_state`):
        its randomization, and with the assist curriculum on the force share acting in the step."""
        ctx = F.randomization(dict(rand=s["rand"]))
        if self.context_dim == ctx.shape[-1]:
            return ctx
        share = self.env.assist_share(s["regime"], s["recovered_like"], s["assist"])
        return jnp.concatenate([ctx, share[None]])

    def kinematic_data(self, rand, qpos, qvel):
        """MJX data of one env at (qpos, qvel): poses and velocities by forward kinematics
        (differentiable; no collision, no dynamics), on the env's randomized model."""
        model = randomized_model(self.kin_model, rand, self.env.torso_body, self.cfg.env.randomization.enabled)
        return P.positions_and_velocities(model, self.kin_data0.replace(qpos=qpos, qvel=qvel))

    def expand_state(self, c: dict, rng):
        """An env ``State`` (one env) from a `compact_state`: physics by kinematics, critic obs
        rebuilt by the env's producers."""
        env = self.env
        data = self.kinematic_data(c["rand"], c["qpos"], c["qvel"])
        z = jnp.zeros(())
        lay = env.layout
        from stablemimic_jax.envs.env import State
        s = State(data=data, critic_obs=jnp.zeros(lay.critic_size), ep_return=z, rng=rng, reward=z, done=z,
                  truncation=z, info=env._empty_info(), **{k: c[k] for k in STATE_FIELDS})
        return s.replace(critic_obs=env._critic_obs(s, env._obs_inputs(s)))

    # ------------------------------------------------------------------ world model
    def predict(self, model_params, stats, qpos, qvel, action, context):
        """One world-model step: the next (qpos, qvel)."""
        x = _normalize(model_features(qpos, qvel, action, context), stats["features"])
        inc = _denormalize(self.model_net.apply({"params": model_params}, x), stats["increment"])
        return integrate(qpos, qvel, inc, self.env.dt)

    # ------------------------------------------------------------------ collect
    def _policy_mean(self, actor_params, norm, obs):
        mean, _, aux = self.networks.actor_apply({"actor": actor_params},
                                                 N.normalize(obs, norm["actor"], self.cfg.ppo.obs_clip))
        return mean, aux

    def _rollout_fn(self, ts: WMTrainingState):
        """``collect_steps`` real steps with the online actor's mean + noise, stored in the buffer;
        the model's running statistics take the real (not reset) transitions."""
        cfg, w = self.cfg, self.cfg.wm
        rng, k_roll, k_pool = jax.random.split(ts.rng, 3)
        sampler, norm = ts.sampler, ts.normalizer
        pool = self._vreset(jax.random.split(k_pool, cfg.ppo.num_envs), sampler)
        clip = cfg.env.action_clip

        def body(env_state, key):
            mean, aux = self._policy_mean(ts.actor, norm, env_state.obs)
            action = jnp.clip(mean + w.action_noise * jax.random.normal(key, mean.shape), -clip, clip)
            value = self.networks.critic_apply(ts.params, N.normalize(env_state.critic_obs, norm["critic"],
                                                                      cfg.ppo.obs_clip))
            nxt = self._vstep(env_state, action, sampler, pool)
            info = nxt.info
            wgt = aux["gate_weights"][..., N.GATE_MOTION] if "gate_weights" in aux else jnp.ones(mean.shape[:-1])
            out = Collected(rewards=nxt.reward, values=value, dones=nxt.done, regime=info["regime"],
                            motion_weight=wgt, gate_target=info["gate_target"], obs=env_state.obs,
                            critic_obs=env_state.critic_obs, info={k: info[k] for k in INFO_KEYS})
            stored = dict(state=compact_state(env_state), action=action, done=nxt.done)
            return nxt, (out, stored)

        keys = jax.random.split(k_roll, w.collect_steps)
        env_state, (traj, stored) = jax.lax.scan(body, ts.env_state, keys)
        buf, stats = self._store(ts.buffer, ts.model_stats, stored, env_state)
        ts = ts.replace(env_state=env_state, buffer=buf, model_stats=stats, rng=rng,
                        env_steps=add_env_steps(ts.env_steps, cfg.ppo.num_envs * w.collect_steps))
        return strong_types(ts), traj

    def _store(self, buf: Buffer, stats: dict, stored: dict, last_state):
        """Write the collected steps into the ring; update the model statistics with every real
        transition (s_t, a_t, s_t+1) of them (the last one's successor is ``last_state``)."""
        K = self.cfg.wm.collect_steps
        slots = (buf.ptr + jnp.arange(K)) % buf.slots
        items = jax.tree.map(lambda b, x: b.at[slots].set(x), buf.items, stored)
        buf = Buffer(items=items, ptr=(buf.ptr + K) % buf.slots, count=jnp.minimum(buf.count + K, buf.slots))
        s = stored["state"]
        nxt_q = jnp.concatenate([s["qpos"][1:], last_state.data.qpos[None]])
        nxt_v = jnp.concatenate([s["qvel"][1:], last_state.data.qvel[None]])
        real = 1.0 - stored["done"]  # a done step's successor is a reset, not the physics
        ctx = jax.vmap(jax.vmap(self._context))(s)
        feats = model_features(s["qpos"], s["qvel"], stored["action"], ctx)
        upd = lambda st, x: N.running_statistics.update(st, x, weights=real, pmap_axis_name=None)
        stats = dict(features=upd(stats["features"], feats),
                     increment=upd(stats["increment"], velocity_increment(s["qpos"], s["qvel"], nxt_v)),
                     change=upd(stats["change"], state_change(s["qpos"], s["qvel"], nxt_q, nxt_v)))
        return buf, stats

    # ------------------------------------------------------------------ model fit
    def _sample_windows(self, buf: Buffer, key) -> ModelWindow:
        """``model_batch`` windows of ``model_window`` steps, uniform over the written slots and
        envs; with ``wm.command_model_share`` s >= 0, round(s n) of them start in a command
        regime and the rest in recovery (as `_sample_starts`)."""
        W = self.cfg.wm.model_window
        start, env = self._draw(buf, key, self.cfg.wm.model_batch, self.cfg.wm.command_model_share, buf.count - W)
        slot = chronological_slot(buf, start[None] + jnp.arange(W + 1)[:, None])  # (W+1, n)
        get = lambda x: x[slot, env[None]]
        st = buf.items["state"]
        ctx = jax.vmap(jax.vmap(self._context))(jax.tree.map(lambda x: x[slot[:-1], env[None]], st))
        return ModelWindow(qpos=get(st["qpos"]), qvel=get(st["qvel"]), action=get(buf.items["action"])[:-1],
                           done=get(buf.items["done"])[:-1], context=ctx,
                           command=(st["regime"][slot[0], env] != RECOVERY).astype(jnp.float32))

    def model_loss(self, model_params, stats, win: ModelWindow):
        """Open-loop multi-step loss: from the window's first real state the model is rolled on
        the real actions; the squared errors in units of each dimension's one-step change std,
        masked once an episode ended. Returns (loss, (per-step losses (W,), the squared errors
        (W, n), the live mask (W, n)))."""
        scale = jnp.maximum(stats["change"].std, self.error_floor)

        def step(carry, xs):
            qpos, qvel, alive = carry
            action, done, q_real, v_real, context = xs
            qpos, qvel = self.predict(model_params, stats, qpos, qvel, action, context)
            alive = alive * (1.0 - done)
            err = jnp.mean(jnp.square(state_error(q_real, v_real, qpos, qvel) / scale), axis=-1)
            return (qpos, qvel, alive), (err, alive)

        init = (win.qpos[0], win.qvel[0], jnp.ones(win.qpos.shape[1]))
        _, (err, alive) = jax.lax.scan(step, init, (win.action, win.done, win.qpos[1:], win.qvel[1:], win.context))
        per_step = jax.vmap(masked_mean)(err, alive)
        loss = jnp.sum(per_step * jnp.mean(alive, -1)) / jnp.maximum(jnp.sum(jnp.mean(alive, -1)), 1e-6)
        return loss, (per_step, err, alive)

    def _fit_model(self, ts: WMTrainingState, key):
        grad_fn = jax.value_and_grad(self.model_loss, has_aux=True)

        def fit(carry, k):
            model, opt_state = carry
            win = self._sample_windows(ts.buffer, k)
            (loss, (per_step, err, alive)), g = grad_fn(model, ts.model_stats, win)
            upd, opt_state = self.opt["model"].update(g, opt_state, model)
            # the loss over the live window steps of each kind (by the window's first state)
            kinds = tuple(masked_mean(err, alive * k[None], jnp.nan) for k in (win.command, 1.0 - win.command))
            return (optax.apply_updates(model, upd), opt_state), (loss, per_step, kinds, optax.tree.norm(g))

        (model, opt_state), (loss, per_step, (cmd, rec), gn) = jax.lax.scan(
            fit, (ts.model, ts.opt_state["model"]), jax.random.split(key, self.cfg.wm.model_fits))
        return model, opt_state, dict(loss=loss, per_step=per_step, command=cmd, recovery=rec, grad_norm=gn)

    # ------------------------------------------------------------------ imagination
    START_CANDIDATES = 8  # candidates per start state when the starts are balanced by regime

    def _sample_starts(self, buf: Buffer, key):
        """``policy_batch`` buffer states, uniform over the written slots and envs; with
        ``wm.command_start_share`` s >= 0, the first round(s n) from the command regimes (tracking,
        transition) and the rest from recovery, each picked at random among `START_CANDIDATES` x n
        uniform candidates (a kind with too few candidates is filled in by the other);
        ``wm.command_starts_from`` narrows what counts as a command start (`start_kind`); the rest
        stay recovery states, the command-regime states it excludes are drawn only as a fill-in."""
        i, env = self._draw(buf, key, self.cfg.wm.policy_batch, self.cfg.wm.command_start_share, buf.count,
                            self.cfg.wm.command_starts_from)
        slot = chronological_slot(buf, i)
        return jax.tree.map(lambda x: x[slot, env], buf.items["state"])

    def _draw(self, buf: Buffer, key, n: int, share: float, stop, kind: str = "command"):
        """``n`` (chronological index in [0, stop), env) pairs, uniform; with ``share`` >= 0 picked by
        `pick_by_share` among `START_CANDIDATES` x n uniform candidates by the regime of the state
        there (the starts' and the model windows' one draw)."""
        m = n if share < 0 else n * self.START_CANDIDATES
        kt, ke, kc = jax.random.split(key, 3)
        i = jax.random.randint(kt, (m,), 0, jnp.maximum(stop, 1))
        env = jax.random.randint(ke, (m,), 0, self.cfg.ppo.num_envs)
        if share >= 0:
            slot = chronological_slot(buf, i)  # only the fields `start_kind` reads, not whole states
            st = {k: v[slot, env] for k, v in buf.items["state"].items() if k in ("regime", "start_library")}
            # the rest are recovery states: a narrowed command kind leaves its excluded states out
            pick = pick_by_share(start_kind(st, kind), kc, n, share, other=st["regime"] == RECOVERY)
            i, env = i[pick], env[pick]
        return i, env

    @staticmethod
    def imagine_noise_of(cfg) -> float:
        """The imagined actions' noise std: ``wm.imagine_noise``, or (-1) the collection's ``wm.action_noise``."""
        return cfg.wm.action_noise if cfg.wm.imagine_noise < 0.0 else cfg.wm.imagine_noise

    def _imagined_step(self, actor_params, params, model, ts, state, key):
        """One imagined step of one env: actor -> world model -> `G1Env.successor` (the analytic
        reward) and the soft survival of the successor."""
        cfg, env = self.cfg, self.env
        k_a, k_obs = jax.random.split(key)
        acting = hold_gate(actor_params) if cfg.wm.gate_credit == "labels" else actor_params
        mean, aux = self._policy_mean(acting, ts.normalizer, state.obs)
        if cfg.wm.expert_credit == "regime" and "expert_means" in aux:
            motion = ((state.regime != RECOVERY) | state.recovered_like).astype(jnp.float32)
            mean = credit_by_regime(aux["gate_weights"], aux["expert_means"], motion)
        action = jnp.clip(mean + self.imagine_noise_of(cfg) * jax.random.normal(k_a, mean.shape),
                          -cfg.env.action_clip, cfg.env.action_clip)
        qpos, qvel = self.predict(model, ts.model_stats, state.data.qpos, state.data.qvel, action,
                                  self._context(compact_state(state)))
        data = self.kinematic_data(state.rand, qpos, qvel)
        nxt, info, reward, ph = env.successor(state, data, action, state.push_countdown, k_obs, contact_terms=False)
        reg, ref = ph["reg"], ph["ref"]
        tctx = T.TerminationContext(view=ref["view"], cmd=ref["cmd"], anchor=env.anchor_key, ee_keys=env.ee_keys)
        soft = jnp.where(state.regime == TRACKING, T.soft_survival(tctx, cfg.env.regime, cfg.wm.survival_temperature),
                         1.0)
        hard_end = (reg["recovery_failed"] | reg["nan"]).astype(jnp.float32)
        timeout = (reg["timeout"] & ~reg["recovery_failed"] & ~reg["nan"]).astype(jnp.float32)
        value = self.networks.critic_apply(params, N.normalize(nxt.critic_obs, ts.normalizer["critic"],
                                                               cfg.ppo.obs_clip))
        out = dict(reward=reward, soft=soft, hard_end=hard_end, timeout=timeout, next_value=value,
                   critic_obs=state.critic_obs, gate_target=info["gate_target"], regime=info["regime"],
                   is_transition=info["is_transition"], terms=info["reward_terms"])
        if cfg.wm.gate_loss_states == "fixed" and "gate_logits" in aux:
            out["obs"] = state.obs  # the gate losses re-read the actor here, the state held fixed
        else:  # the gate losses read these outputs (none for the Single-MLP actor)
            out["gate"] = {k: aux[k] for k in GATE_AUX if k in aux}
        return nxt, out

    def imagined_gate_losses(self, actor_params, ts, traj, ends):
        """PPO's gate losses (`losses.gate_losses`) on the imagined states with their regime labels.
        ``wm.gate_loss_states="fixed"``: the actor is applied again to the imagined observations
        under ``stop_gradient``, so the losses train the gate and experts at those states, as PPO's
        do on its rollout; "imagined": the actor outputs of the rollout itself, whose gradient also
        runs back through the world model into the earlier actions."""
        if "obs" in traj:
            obs = jax.lax.stop_gradient(traj["obs"])
            _, aux = jax.vmap(lambda o: self._policy_mean(actor_params, ts.normalizer, o))(obs)
            gate = {k: aux[k] for k in GATE_AUX}
        else:
            gate = traj["gate"]
        return gate_losses(gate, traj["gate_target"], traj["regime"], ends, traj["is_transition"], self.loss_config)

    def imagine(self, actor_params, params, model, ts, starts: dict, key):
        """``horizon`` imagined steps from ``starts`` (compact states, batch-leading). Returns the
        policy loss (the negative discounted soft-survival return with the critic's horizon value,
        per step, a recovery start's weighted by ``wm.recovery_objective_weight``, plus the gate
        losses) and the trajectory (time-major) for the critic and logs."""
        cfg, w = self.cfg, self.cfg.wm
        B, H, gamma = w.policy_batch, w.horizon, cfg.ppo.gamma
        k0, kh = jax.random.split(key)
        states = jax.vmap(self.expand_state)(starts, jax.random.split(k0, B))
        params = jax.lax.stop_gradient(params)  # the critic scores, it is not trained here
        model = jax.lax.stop_gradient(model)    # the model is frozen; gradients flow through its inputs
        vstep = jax.vmap(self._imagined_step, in_axes=(None, None, None, None, 0, 0))

        @jax.checkpoint
        def body(carry, k):
            state, weight, disc, ret = carry
            state = clip_trajectory_cotangents(state, w.bptt_clip_ratio)
            nxt, out = vstep(actor_params, params, model, ts, state, jax.random.split(k, B))
            cont = out["soft"] * (1.0 - out["hard_end"])
            ret = ret + disc * weight * out["reward"] + disc * gamma * weight * cont * out["timeout"] * out["next_value"]
            new_weight = weight * cont * (1.0 - out["timeout"])
            out = dict(out, weight=weight)
            return (nxt, new_weight, disc * gamma, ret), out

        init = (states, jnp.ones(B), jnp.ones(()), jnp.zeros(B))
        (last, weight, disc, ret), traj = jax.lax.scan(body, init, jax.random.split(kh, H))
        traj = dict(traj, start_command=start_kind(starts, "command").astype(jnp.float32))  # (B,)
        ret = ret + disc * weight * traj["next_value"][-1]
        ends = jnp.maximum(traj["hard_end"], traj["timeout"])
        gate_loss, g = self.imagined_gate_losses(actor_params, ts, traj, ends)
        # each start's return, a recovery start's weighted by ``wm.recovery_objective_weight``
        start_weight = jnp.where(traj["start_command"] > 0, 1.0, w.recovery_objective_weight)
        objective = -jnp.mean(start_weight * ret) / H
        return objective + gate_loss, dict(traj=traj, ret=ret, final_weight=weight, gate=g, objective=objective)

    def _policy_step(self, ts: WMTrainingState, key):
        k_s, k_i = jax.random.split(key)
        starts = self._sample_starts(ts.buffer, k_s)
        grad_fn = jax.value_and_grad(self.imagine, has_aux=True)
        (loss, aux), g = grad_fn(ts.actor, ts.params, ts.model, ts, starts, k_i)
        g = without_frozen(g, frozen_mask(ts.actor, self.cfg.ppo.freeze))
        upd, opt_state = self.opt["actor"].update(g, ts.opt_state["actor"], ts.actor)
        return optax.apply_updates(ts.actor, upd), opt_state, dict(aux, loss=loss, grad_norm=optax.tree.norm(g),
                                                                   update_norm=optax.tree.norm(upd))

    # ------------------------------------------------------------------ critic
    def _lambda_targets(self, traj):
        """TD(lambda) targets of the imagined states from the imagined rewards and the critic's
        values (stop-gradient), continuation = soft survival x no end, bootstraps at time-outs."""
        gamma, lam = self.cfg.ppo.gamma, self.cfg.ppo.lam
        cont = traj["soft"] * (1.0 - traj["hard_end"])
        r = traj["reward"] + gamma * cont * traj["timeout"] * traj["next_value"]
        c = cont * (1.0 - traj["timeout"])

        def back(g_next, xs):
            r_h, c_h, v_next = xs
            g = r_h + gamma * c_h * ((1.0 - lam) * v_next + lam * g_next)
            return g, g

        _, targets = jax.lax.scan(back, traj["next_value"][-1], (r, c, traj["next_value"]), reverse=True)
        return jax.lax.stop_gradient(targets)

    def _fit_critic(self, ts: WMTrainingState, traj, key):
        cfg = self.cfg
        targets = self._lambda_targets(traj)
        obs = jax.lax.stop_gradient(traj["critic_obs"])
        weight = jax.lax.stop_gradient(traj["weight"])
        if cfg.wm.critic_from == "command":  # fit only on the rollouts imagined from command starts
            weight = weight * traj["start_command"][None]

        def loss_fn(critic):
            v = self.networks.critic_apply({"critic": critic}, N.normalize(obs, ts.normalizer["critic"],
                                                                            cfg.ppo.obs_clip))
            return jnp.sum(weight * jnp.square(v - targets)) / jnp.maximum(jnp.sum(weight), 1.0)

        def fit(carry, _):
            critic, opt_state = carry
            loss, g = jax.value_and_grad(loss_fn)(critic)
            upd, opt_state = self.opt["critic"].update(g, opt_state, critic)
            return (optax.apply_updates(critic, upd), opt_state), (loss, optax.tree.norm(g))

        (critic, opt_state), (loss, gn) = jax.lax.scan(fit, (ts.params["critic"], ts.opt_state["critic"]), None,
                                                       length=cfg.wm.critic_fits)
        return critic, opt_state, dict(loss=loss, grad_norm=gn, target=jnp.mean(targets))

    # ------------------------------------------------------------------ update
    def _update_fn(self, ts: WMTrainingState, traj: Collected):
        """Model fits -> policy step -> critic fits -> EMA -> sampler / normalizer -> guard -> metrics;
        the three learning steps wait until ``min_fill`` slots are written."""
        w = self.cfg.wm
        rng, k_m, k_p, k_c = jax.random.split(ts.rng, 4)
        ready = ts.buffer.count >= max(w.min_fill, w.model_window + 1)

        def learn(ts):
            model, opt_m, mm = self._fit_model(ts, k_m)
            ts1 = ts.replace(model=model)
            actor, opt_a, pm = self._policy_step(ts1, k_p)
            critic, opt_c, cm = self._fit_critic(ts1, pm["traj"], k_c)
            ema = jax.tree.map(lambda e, a: w.ema * e + (1.0 - w.ema) * a, ts.params["actor"], actor)
            # ``ppo.freeze``: the frozen leaves stay the EMA's (the deployed ones), online and EMA alike
            frozen = frozen_mask(actor, self.cfg.ppo.freeze)
            actor, ema = hold_frozen(actor, ts.params["actor"], frozen), hold_frozen(ema, ts.params["actor"], frozen)
            new = ts.replace(model=model, actor=actor, params={"actor": ema, "critic": critic},
                             opt_state=dict(actor=opt_a, critic=opt_c, model=opt_m))
            lm = self._learn_metrics(mm, pm, cm)
            # how far the deployed EMA sits from the online actor, relative to the online actor's norm
            lm["wm/ema_gap_actor"] = (optax.tree.norm(jax.tree.map(jnp.subtract, ema, actor))
                                      / jnp.maximum(optax.tree.norm(actor), 1e-12))
            return new, lm

        def wait(ts):
            return ts, jax.tree.map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype),
                                    jax.eval_shape(lambda t: learn(t)[1], ts))

        new, lm = jax.lax.cond(ready, learn, wait, ts)
        sampler = update_from_rollout(ts.sampler, traj.info, self.cfg.env.reset.failure_ema)
        norm = self.networks.update_normalizer(ts.normalizer, traj.obs, traj.critic_obs,
                                               normalizer_weights(self.cfg, traj.regime))
        fields = ("params", "actor", "model", "opt_state")
        ok = all_finite([getattr(new, f) for f in fields]) & all_finite(norm)
        kept = {f: jax.tree.map(lambda a, b: jnp.where(ok, a, b), getattr(new, f), getattr(ts, f)) for f in fields}
        kept_norm = jax.tree.map(lambda a, b: jnp.where(ok, a, b), norm, ts.normalizer)
        m = rollout_metrics(traj, self.cfg.actor)
        m.update(lm)
        m["wm/ready"] = ready.astype(jnp.float32)
        m["wm/buffer_fill"] = ts.buffer.count.astype(jnp.float32) / ts.buffer.slots
        m.update(normalizer_metrics(kept_norm, self.env.layout))
        m[GUARD_METRIC] = 1.0 - ok.astype(jnp.float32)
        m[f"{DIAG_PREFIX}loss"] = lm["loss/policy"]
        m[f"{DIAG_PREFIX}grad_norm_actor"] = lm["wm/grad_norm_actor"]
        m[f"{DIAG_PREFIX}grad_norm_critic"] = lm["wm/grad_norm_critic"]
        ts = ts.replace(**kept, sampler=jax.tree.map(lambda a, b: jnp.where(ok, a, b), sampler, ts.sampler),
                        normalizer=kept_norm,
                        iteration=ts.iteration + 1, rng=rng)
        return strong_types(ts), m

    @staticmethod
    def _learn_metrics(mm, pm, cm) -> dict:
        traj = pm["traj"]
        m = {"loss/model": mm["loss"][-1], "loss/policy": pm["loss"], "loss/critic": cm["loss"][-1],
             "wm/model_loss_command": mm["command"][-1], "wm/model_loss_recovery": mm["recovery"][-1],
             "loss/gate_ce": pm["gate"]["gate_ce"], "loss/gate_consistency": pm["gate"]["gate_consistency"],
             "loss/expert_alignment": pm["gate"]["expert_alignment"],
             "wm/imagined_return": jnp.mean(pm["ret"]), "wm/imagined_reward": jnp.mean(traj["reward"]),
             "wm/imagined_survival": jnp.mean(pm["final_weight"]), "wm/critic_target": cm["target"],
             "wm/grad_norm_model": mm["grad_norm"][-1], "wm/grad_norm_actor": pm["grad_norm"],
             "wm/update_norm_actor": pm["update_norm"],  # the optimizer's step on the online actor
             "wm/grad_norm_critic": cm["grad_norm"][-1]}
        for k, v in enumerate(mm["per_step"][-1]):
            m[f"wm/model_loss_step_{k + 1}"] = v
        for term, v in traj["terms"].items():
            m[f"wm/imagined_reward_{term}"] = jnp.mean(v)
        return m

    # ------------------------------------------------------------------ fused
    def _train_step_fn(self, ts: WMTrainingState):
        """``iterations_per_call`` whole iterations in one program; metrics averaged (NaN-aware)."""
        def one(ts, _):
            ts, traj = self._rollout_fn(ts)
            return self._update_fn(ts, traj)

        ts, ms = jax.lax.scan(one, ts, None, length=self.iterations_per_call)
        return ts, jax.tree.map(lambda x: jnp.nanmean(x, axis=0) if jnp.issubdtype(x.dtype, jnp.floating)
                                else x[-1], ms)

    @property
    def compile_s(self) -> dict[str, float]:
        return {c.name: c.compile_s for c in (self._init, self.rollout, self.update, self.train_step, self._warm)
                if c.compile_s is not None}


def make_trainer(cfg: TrainConfig, **kw):
    """The learner of ``cfg.learner``: PPO's ``Trainer`` or the world-model ``WMTrainer``."""
    check_choice("learner", cfg.learner)
    if cfg.learner == "wm":
        return WMTrainer(cfg, **kw)
    from stablemimic_jax.learning.ppo import Trainer
    return Trainer(cfg, **kw)

