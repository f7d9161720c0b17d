"""The PPO learner of one config: training state, optimizer and the compiled rollout / update.

One iteration is ``train_step = update . rollout`` (Brax / purejaxrl style), each phase a named
method:

  rollout(ts):  lax.scan over ``rollout_steps`` control steps of all envs (vmapped G1Env.step,
                sampler broadcast): normalize obs with the current running statistics, actor ->
                Gaussian (mean, log_std) -> sampled action, critic -> value; store obs, critic obs,
                action, log-prob, mean, log-std, value, reward, done, truncation and the privileged
                gate target / regime / transition flags of the step. Bootstrap value V(s_T).
  update(ts, traj):
    ``_advantages``  GAE (failures cut, time-outs bootstrapped with the critic's value of the
                     final pre-reset observation, valued during the rollout) -> ``PPOBatch``;
    ``_epochs``      ``epochs`` x ``minibatches`` (nested lax.scan; minibatches split the ENV
                     axis, env indices reshuffled every epoch, whole time sequences kept) of
                     ``ppo_loss`` with adam + grad-norm clip, the learning rate adapted from each
                     minibatch's approx KL (rsl_rl rule, the lr lives in the optimizer state
                     through ``optax.inject_hyperparams``);
    sampler          failure-adaptive sampler update from the episodes that finished in the
                     rollout; normalizer update with the rollout obs (after the epochs by default,
                     see ``PPOConfig.normalize_before_update``);
    ``_guard``       a non-finite update is skipped (state kept, the skip reported);
    ``_metrics``     rollout, episode, reward-term, regime, gate and loss means.

Python API:
  cfg = config.make_config("moe", size="smoke", overrides=["ppo.entropy_coef=0.01"])
  trainer = Trainer(cfg)            # validates config, loads motions, builds env/networks (no compile)
  ts = trainer.init()               # TrainingState (jit of the vmapped reset)
  ts, traj = trainer.rollout(ts)    # compiled on first call; ``trainer.compile_s`` records the time
  ts, metrics = trainer.update(ts, traj)
  ts, metrics = trainer.train_step(ts)  # the fused single jit

The host loop with logging and checkpoints is ``stablemimic_jax.runs.train.train``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from stablemimic_jax.robots import get_robot
from stablemimic_jax.learning import networks as N
from stablemimic_jax.learning.state import DIAG_PREFIX, GUARD_METRIC, STEP_BASE, all_finite, env_steps_of, strong_types  # noqa: F401
from stablemimic_jax.config import TrainConfig, check_choice, validate_config
from stablemimic_jax.learning.common import (INFO_KEYS, Compiled, add_env_steps, compile_ahead, frozen_mask,
                                             hold_frozen, load_libraries, normalizer_metrics, normalizer_weights,
                                             rollout_metrics, without_frozen)
from stablemimic_jax.learning.losses import PPOBatch, adaptive_lr, gae, ppo_loss
from stablemimic_jax.robots.spec import RobotSpec
from stablemimic_jax.envs.sampler import SamplerState, update_from_rollout

def _first_step_diagnostics(lm: dict) -> dict:
    """The loss terms and gradient norms of the update's first minibatch (``DIAG_PREFIX`` keys):
    what the non-finite guard's advice reads (``runs.runctl.likely_cause``); later minibatches of a
    bad update already carry the NaN of the first step. Not logged."""
    keys = ("loss", "surrogate", "value", "entropy", "gate_ce", "gate_consistency", "expert_alignment",
            "grad_norm_actor", "grad_norm_critic")
    return {f"{DIAG_PREFIX}{k}": jnp.reshape(lm[k], (-1,))[0] for k in keys}


# ====================================================================== state
@struct.dataclass
class TrainingState:
    """Everything a run needs to continue exactly (all leaves are arrays; checkpointed whole)."""

    params: Any               # {"actor": ..., "critic": ...}
    opt_state: Any            # optax state; the adaptive lr is opt_state.hyperparams["learning_rate"]
    normalizer: Any           # {"actor", "critic"} running statistics
    sampler: SamplerState     # failure-adaptive reset sampler
    env_state: Any            # batched G1Env State (num_envs leading axis)
    lr: jax.Array             # () current learning rate (mirror of the optimizer's hyperparameter)
    iteration: jax.Array      # () int32 completed iterations
    env_steps: jax.Array      # (2,) int32 [high, low] env steps = high * 2**30 + low (no int64 on jax)
    rng: jax.Array            # PRNG key (raw uint32)


class Transition(NamedTuple):
    """Time-major rollout ``(T, B, ...)``; ``bootstrap_value`` is ``(B,)``."""

    obs: jax.Array
    critic_obs: jax.Array
    actions: jax.Array
    log_prob: jax.Array
    mean: jax.Array
    log_std: jax.Array        # (T, B, 1)
    values: jax.Array
    truncation_values: jax.Array  # V(final pre-reset critic obs) of each step (time-out bootstrap)
    rewards: jax.Array
    dones: jax.Array
    truncations: jax.Array
    gate_target: jax.Array    # (T, B, 2)
    regime: jax.Array
    is_transition: jax.Array
    motion_weight: jax.Array  # (T, B) gate weight of the motion expert (1 for the MLP actor)
    info: dict                # per-step scalars used by metrics and the sampler update
    bootstrap_value: jax.Array


# ====================================================================== optimizer
def clip_each_network(max_norm: float) -> optax.GradientTransformation:
    """``clip_by_global_norm`` applied to each top-level subtree (``"actor"``, ``"critic"``) on its
    own: the critic's large value-loss gradients do not shrink the actor's step."""
    inner = optax.clip_by_global_norm(max_norm)

    def update(updates, state, params=None):
        del params
        return {k: inner.update(v, inner.init(v))[0] for k, v in updates.items()}, state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_optimizer(max_grad_norm: float, learning_rate: float, grad_clip: str = "per_network"
                    ) -> optax.GradientTransformation:
    check_choice("ppo.grad_clip", grad_clip)
    clip = clip_each_network if grad_clip == "per_network" else optax.clip_by_global_norm

    def chain(learning_rate):
        return optax.chain(clip(max_grad_norm), optax.adam(learning_rate))

    return optax.inject_hyperparams(chain)(learning_rate=learning_rate)


# ====================================================================== trainer
class Trainer:
    """Env, networks, optimizer and the compiled rollout / update / train_step of one config."""

    def __init__(self, cfg: TrainConfig, command=None, getup=None, robot: RobotSpec | None = None):
        validate_config(cfg)
        robot = robot or get_robot(cfg.env.robot)
        from stablemimic_jax.envs.env import G1Env  # heavy import (mujoco / mjx)

        self.cfg = cfg
        # Data parallel: environments (and with them every minibatch) are split over a 1-D device
        # mesh; params, optimizer, normalizer and sampler are replicated. The update is written
        # for the global batch, so XLA's partitioner inserts the gradient all-reduce: a run on N
        # devices computes the same update as one device with the same total batch.
        if cfg.devices > 1:
            devs = jax.devices()
            if len(devs) < cfg.devices:
                raise ValueError(f"--devices {cfg.devices} asked for, but jax sees {len(devs)} device(s): {devs}")
            self.mesh = Mesh(np.array(devs[:cfg.devices]), ("envs",))
        else:
            self.mesh = None
        if command is None or getup is None:
            command, getup = load_libraries(cfg, robot)
        self.env = G1Env(command, getup, cfg.env, robot=robot, num_envs=cfg.ppo.num_envs)
        p = cfg.ppo
        self.networks = N.make_networks(cfg.actor, gate_tau=p.gate_tau, init_std=p.init_std, layout=self.env.layout,
                                        reference_skip=p.reference_skip, robot=self.env.robot,
                                        reference_skip_lead=p.reference_skip_lead)
        self.optimizer = make_optimizer(p.max_grad_norm, p.learning_rate, p.grad_clip)
        self.loss_config = p.loss_config()
        self._vreset = jax.vmap(self.env.reset, in_axes=(0, None))
        self._vstep = jax.vmap(self.env.step, in_axes=(0, 0, None, 0))
        self._init = Compiled(self._init_fn, (), "init")
        self.rollout = Compiled(self._rollout_fn, (0,), "rollout")
        self.update = Compiled(self._update_fn, (0,), "update")
        self.train_step = Compiled(self._train_step_fn, (0,), "train_step")
        self._warm = Compiled(self._warm_fn, (0,), "normalizer_warmup")

    # ------------------------------------------------------------------ sharding
    def _shard(self, tree, axis: int):
        """Constrain every leaf with more than `axis` dims to be split along `axis` over devices."""
        if self.mesh is None:
            return tree

        def one(x):
            spec = PartitionSpec(*([None] * axis), "envs") if x.ndim > axis else PartitionSpec()
            return jax.lax.with_sharding_constraint(x, NamedSharding(self.mesh, spec))
        return jax.tree.map(one, tree)

    # ------------------------------------------------------------------ init
    def init_params(self, seed: int | None = None):
        """Network params only (no env compile): for summaries and dry runs."""
        key = jax.random.PRNGKey(self.cfg.seed if seed is None else seed)
        return self.networks.init(jax.random.split(key, 3)[0])

    def _init_fn(self, key):
        k_net, k_env, k_run = jax.random.split(key, 3)
        params = self.networks.init(k_net)
        opt_state = self.optimizer.init(params)
        sampler = self.env.init_sampler()
        env_state = self._shard(self._vreset(jax.random.split(k_env, self.cfg.ppo.num_envs), sampler), 0)
        # Identity statistics here; `init` then warms them up on one rollout (seeding them from
        # the reset observations alone would give the all-zero last-action dims a 0.01 std).
        norm = N.init_normalizer_params(std_eps=self.cfg.ppo.normalizer_std_eps, layout=self.env.layout)
        ts = TrainingState(params=params, opt_state=opt_state, normalizer=norm, sampler=sampler,
                           env_state=env_state, lr=jnp.asarray(self.cfg.ppo.learning_rate, jnp.float32),
                           iteration=jnp.zeros((), jnp.int32), env_steps=jnp.zeros(2, jnp.int32), rng=k_run)
        return strong_types(ts)

    def init(self, seed: int | None = None, warmup: bool | None = None) -> TrainingState:
        """Fresh TrainingState; with ``ppo.normalizer_warmup`` the observation statistics are
        first gathered on one rollout (as rsl_rl's normalizer already holds statistics at its
        first update), so the first update does not learn on identity-normalized observations."""
        warmup = self.cfg.ppo.normalizer_warmup if warmup is None else warmup
        compile_ahead(self, warmup=warmup)
        ts = self._init(jax.random.PRNGKey(self.cfg.seed if seed is None else seed))
        if warmup:
            ts = self.warmup_normalizer(ts)
        return ts

    def warmup_normalizer(self, ts: TrainingState) -> TrainingState:
        """One rollout (counted in env_steps, not an iteration) whose observations seed the
        running statistics; the env states continue from where it ended."""
        ts, traj = self.rollout(ts)
        return self._warm(ts, traj)

    def _warm_fn(self, ts: TrainingState, traj: "Transition") -> TrainingState:
        p = self.cfg.ppo
        norm = self.networks.update_normalizer(ts.normalizer, traj.obs, traj.critic_obs,
                                               normalizer_weights(self.cfg, traj.regime))
        return strong_types(ts.replace(normalizer=norm,
                                  env_steps=add_env_steps(ts.env_steps, p.num_envs * p.rollout_steps)))

    def abstract_state(self) -> TrainingState:
        """Shapes/dtypes of a TrainingState (restore target), without compiling anything."""
        return jax.eval_shape(self._init_fn, jax.random.PRNGKey(0))

    # ------------------------------------------------------------------ rollout
    def _policy(self, params, norm, obs, critic_obs, key):
        nets = self.networks
        c = self.cfg.ppo.obs_clip
        mean, log_std, aux = nets.actor_apply(params, N.normalize(obs, norm["actor"], c))
        value = nets.critic_apply(params, N.normalize(critic_obs, norm["critic"], c))
        action = N.sample(key, mean, log_std)
        lp = N.log_prob(mean, log_std, action)
        w = aux["gate_weights"][..., N.GATE_MOTION] if "gate_weights" in aux else jnp.ones(mean.shape[:-1])
        return action, lp, mean, jnp.broadcast_to(log_std, mean.shape[:-1] + (1,)), value, w

    def _rollout_fn(self, ts: TrainingState):
        rng, k_roll, k_pool = jax.random.split(ts.rng, 3)
        params, norm, sampler = ts.params, ts.normalizer, ts.sampler
        # Reset pool: one fresh (sampler-drawn) reset per env for this rollout; an episode that
        # ends takes its env's pool state, so no reset is recomputed inside every step.
        pool = self._shard(self._vreset(jax.random.split(k_pool, self.cfg.ppo.num_envs), sampler), 0)

        def body(env_state, key):
            action, lp, mean, log_std, value, w = self._policy(params, norm, env_state.obs,
                                                               env_state.critic_obs, key)
            nxt = self._shard(self._vstep(env_state, action, sampler, pool), 0)
            info = nxt.info
            final_value = self.networks.critic_apply(
                params, N.normalize(info["final_critic_obs"], norm["critic"], self.cfg.ppo.obs_clip))
            out = dict(obs=env_state.obs, critic_obs=env_state.critic_obs, actions=action, log_prob=lp,
                       mean=mean, log_std=log_std, values=value, truncation_values=final_value,
                       rewards=nxt.reward, dones=nxt.done,
                       truncations=nxt.truncation, gate_target=info["gate_target"], regime=info["regime"],
                       is_transition=info["is_transition"], motion_weight=w,
                       info={k: info[k] for k in INFO_KEYS})
            return nxt, out

        keys = jax.random.split(k_roll, self.cfg.ppo.rollout_steps)
        env_state, out = jax.lax.scan(body, ts.env_state, keys)
        boot = self.networks.critic_apply(params, N.normalize(env_state.critic_obs, norm["critic"],
                                                               self.cfg.ppo.obs_clip))
        traj = Transition(bootstrap_value=boot, **out)
        return strong_types(ts.replace(env_state=env_state, rng=rng)), traj

    # ------------------------------------------------------------------ update
    def _update_fn(self, ts: TrainingState, traj: Transition):
        """GAE -> epochs of minibatches -> sampler (and normalizer) update -> NaN guard -> metrics."""
        p = self.cfg.ppo
        rng, k_epochs = jax.random.split(ts.rng)
        batch = self._advantages(traj)
        new_norm = self.networks.update_normalizer(ts.normalizer, traj.obs, traj.critic_obs,
                                                   normalizer_weights(self.cfg, traj.regime))
        norm = new_norm if p.normalize_before_update else ts.normalizer
        params, opt_state, lm = self._epochs(ts.params, ts.opt_state, norm, batch, k_epochs)
        # failure-adaptive sampler: failures credited to the phase bin where they happened
        sampler = update_from_rollout(ts.sampler, traj.info, self.cfg.env.reset.failure_ema)
        ok, (params, opt_state, new_norm, sampler) = self._guard(
            lm, (params, opt_state, new_norm, sampler), (ts.params, ts.opt_state, ts.normalizer, ts.sampler))
        lr = opt_state.hyperparams["learning_rate"]
        metrics = self._metrics(traj, lm, lr)
        metrics[GUARD_METRIC] = 1.0 - ok.astype(jnp.float32)
        metrics.update(_first_step_diagnostics(lm))
        metrics.update(normalizer_metrics(new_norm, self.env.layout))
        ts = ts.replace(params=params, opt_state=opt_state, normalizer=new_norm, sampler=sampler, lr=lr,
                        iteration=ts.iteration + 1,
                        env_steps=add_env_steps(ts.env_steps, p.num_envs * p.rollout_steps), rng=rng)
        return strong_types(ts), metrics

    def _advantages(self, traj: Transition) -> PPOBatch:
        """GAE over the rollout (failures cut, time-outs bootstrapped) -> the PPO batch."""
        p = self.cfg.ppo
        terminal = traj.dones * (1.0 - traj.truncations)
        advantages, targets = gae(traj.rewards, traj.values, traj.bootstrap_value, terminal, traj.truncations,
                                  traj.truncation_values, p.gamma, p.lam)
        return PPOBatch(actor_obs=traj.obs, critic_obs=traj.critic_obs, actions=traj.actions,
                        log_prob=traj.log_prob, mean=traj.mean, log_std=traj.log_std, advantages=advantages,
                        value_targets=targets, values=traj.values, gate_target=traj.gate_target,
                        regime=traj.regime, dones=traj.dones, is_transition=traj.is_transition)

    def _epochs(self, params, opt_state, norm, batch: PPOBatch, key):
        """``epochs`` passes of ``minibatches`` env-axis minibatches; (params, opt_state, per-step metrics)."""
        p = self.cfg.ppo
        B, M = p.num_envs, p.minibatches
        grad_fn = jax.value_and_grad(ppo_loss, has_aux=True)

        def minibatch(carry, idx):
            params, opt_state = carry
            mb = self._shard(jax.tree.map(lambda x: jnp.take(x, idx, axis=1), batch), 1)
            (_, m), grads = grad_fn(params, self.networks, norm, mb, self.loss_config)
            frozen = frozen_mask(params, p.freeze)  # ``ppo.freeze``: (the critic has no expert)
            grads = without_frozen(grads, frozen)
            lr = opt_state.hyperparams["learning_rate"]
            if p.schedule == "adaptive":  # rsl_rl: KL of this minibatch sets the lr of this step
                lr = adaptive_lr(lr, m["approx_kl"], p.desired_kl, p.lr_min, p.lr_max)
            opt_state = opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": lr})
            updates, opt_state = self.optimizer.update(grads, opt_state, params)
            params = hold_frozen(optax.apply_updates(params, updates), params, frozen)
            g_actor, g_critic = optax.tree.norm(grads["actor"]), optax.tree.norm(grads["critic"])
            m = dict(m, lr=lr, grad_norm=jnp.sqrt(g_actor ** 2 + g_critic ** 2), grad_norm_actor=g_actor,
                     grad_norm_critic=g_critic)
            return (params, opt_state), m

        def epoch(carry, key):
            # A global permutation, the same for any device count (gathers cross devices).
            idx = jax.random.permutation(key, B).reshape(M, B // M)
            return jax.lax.scan(minibatch, carry, idx)

        (params, opt_state), lm = jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, p.epochs))
        return params, opt_state, lm

    @staticmethod
    def _guard(lm: dict, new, old):
        """NaN guard: a non-finite update (loss, grads -> params, optimizer, normalizer) is
        skipped, the state kept as it was (``old``) and the skip reported; the host loop stops a
        run after ``max_nonfinite`` skips in a row and never saves non-finite state. ``new`` /
        ``old``: (params, opt_state, normalizer, sampler). Returns (ok, kept)."""
        ok = (all_finite(new[:3]) & jnp.isfinite(jnp.mean(lm["loss"])) & jnp.isfinite(jnp.mean(lm["grad_norm"])))
        return ok, jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)

    def _metrics(self, traj: Transition, lm: dict, lr) -> dict:
        """Means of the rollout (`rollout_metrics`) and of the epochs."""
        m = rollout_metrics(traj, self.cfg.actor)
        for k in ("loss", "surrogate", "value", "entropy", "gate_ce", "gate_consistency", "expert_alignment"):
            m[f"loss/{k}"] = jnp.mean(lm[k])
        m["ppo/approx_kl"] = jnp.mean(lm["approx_kl"])
        m["ppo/clip_fraction"] = jnp.mean(lm["clip_fraction"])
        m["ppo/std"] = jnp.mean(lm["std"])
        m["ppo/grad_norm"] = jnp.mean(lm["grad_norm"])
        m["ppo/grad_norm_actor"] = jnp.mean(lm["grad_norm_actor"])
        m["ppo/grad_norm_critic"] = jnp.mean(lm["grad_norm_critic"])
        # The lr adapts every minibatch (rsl_rl), so the end-of-iteration value can hide a sawtooth
        # within the iteration: log what the minibatch steps actually used, and the last KL.
        m["ppo/lr"] = lr
        m["ppo/lr_mean"] = jnp.mean(lm["lr"])
        m["ppo/lr_max"] = jnp.max(lm["lr"])
        m["ppo/approx_kl_last"] = lm["approx_kl"][-1, -1]
        return m

    # ------------------------------------------------------------------ fused
    def _train_step_fn(self, ts: TrainingState):
        ts, traj = self._rollout_fn(ts)
        return self._update_fn(ts, traj)

    @property
    def compile_s(self) -> dict[str, float]:
        return {c.name: c.compile_s for c in (self._init, self.rollout, self.update, self.train_step, self._warm)
                if c.compile_s is not None}
