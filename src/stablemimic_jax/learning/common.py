"""What both learners (PPO, ``learning/ppo.py``; the world-model learner, ``learning/wm.py``) share
around the env: the motion libraries of a config, the info keys a rollout keeps, the real-env
metrics of a rollout, the env-step counter, the frozen experts of a second stage and the
ahead-of-time compiled call."""

from __future__ import annotations

import functools
import time
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable

import jax
import jax.numpy as jnp

from stablemimic_jax.config import TrainConfig
from stablemimic_jax.envs.regimes import RECOVERY, REGIME_NAMES
from stablemimic_jax.learning.losses import masked_mean
from stablemimic_jax.learning.state import STEP_BASE
from stablemimic_jax.robots import get_robot
from stablemimic_jax.robots.spec import RobotSpec


# ====================================================================== motions
def load_libraries(cfg: TrainConfig, robot: RobotSpec | None = None):
    """Command and get-up MotionLibrary (the robot's key bodies only; default the config's
    ``env.robot``). Raises MotionFormatError on bad files."""
    from stablemimic_jax.motion.getup_segments import segment_getups
    from stablemimic_jax.motion.library import MotionLibrary, load_motions
    from stablemimic_jax.motion.io import MOTION_ARRAYS

    robot = robot or get_robot(cfg.env.robot)

    def lib(paths, segment=False):
        motions = load_motions(list(paths))
        if segment:  # each segment its own clip (clip_frames then truncates the segments)
            motions, _ = segment_getups(motions, robot)
        if cfg.clip_frames:
            motions = [{k: (v[:cfg.clip_frames] if k in MOTION_ARRAYS else v) for k, v in m.items()}
                       for m in motions]
        return MotionLibrary.from_motions(motions, body_names=robot.key_bodies, robot=robot)

    return lib(cfg.motions), lib(cfg.getup_motions, cfg.segment_getups)


# ====================================================================== frozen experts
# ``ppo.freeze`` (a second training stage, not in the paper): the actor parameters that keep
# their values. "motion": the motion expert and its reference skip, so the recovery half can be
# added to a tracking policy (stage 1: ``env.reset.recovery_fraction=0``) without touching how
# it tracks; the gate, the recovery expert, the std and the critic go on learning.
FROZEN_MODULES = {"none": (), "motion": ("motion_expert", "reference_skip")}


def module_mask(params, names):
    """Python bools shaped like ``params``: True on the leaves under a module named in ``names``."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: any(getattr(k, "key", None) in names for k in path), params)


def frozen_mask(actor_params, freeze: str):
    """Python bools shaped like ``actor_params``: True on the leaves ``freeze`` holds."""
    return module_mask(actor_params, FROZEN_MODULES[freeze])


def without_frozen(grads, mask):
    """The gradient with the frozen leaves zeroed (they add nothing to the clipped norm)."""
    return jax.tree.map(lambda m, g: jnp.zeros_like(g) if m else g, mask, grads)


def hold_frozen(new, old, mask):
    """``new`` with the frozen leaves put back to ``old`` (the optimizer's momentum would move them)."""
    return jax.tree.map(lambda m, n, o: o if m else n, mask, new, old)


# ====================================================================== rollouts
def normalizer_weights(cfg: TrainConfig, regime: jax.Array) -> jax.Array | None:
    """Each rollout step's weight in the actor's observation statistics (``ppo.normalizer_from``):
    None (all steps) or 1 on the command regimes' steps, 0 on recovery ones; with ``ppo.freeze``
    on, 0 everywhere (the frozen expert keeps the input scale it was trained on)."""
    if cfg.ppo.freeze != "none":
        return jnp.zeros(regime.shape, jnp.float32)
    if cfg.ppo.normalizer_from == "all":
        return None
    return (regime != RECOVERY).astype(jnp.float32)


# The env ``info`` entries a rollout keeps (the rest is dropped inside the scan).
INFO_KEYS = ("failed", "recovery_failed", "tracking_failed", "episode_length", "episode_return",
             "episode_tracking_return", "start_library", "reward_task", "reward_terms", "termination",
             "sampler_library", "sampler_bin", "physics_overflow", "assist_level", "assist_share")


# Metric means over an empty mask (no finished episode, no sample of a regime) are NaN: "nothing
# to average" stays visible in metrics.csv (TensorBoard skips non-finite values).
_mean_or_nan = functools.partial(masked_mean, empty=float("nan"))


def normalizer_metrics(normalizer, layout) -> dict:
    """The actor's observation statistics as two numbers per iteration, over the newest history
    frame: the mean std of its proprio block and of the projected gravity. Get-up states entering
    the statistics of a trained tracker show as a step in both (README "The third GPU stretch": in
    a stage 2 the gravity's std grew 2.7x and broke the tracking; ``ppo.normalizer_from=command``)."""
    newest = normalizer["actor"].std[-layout.frame_size:]
    return {"normalizer/actor_proprio_std": jnp.mean(newest[layout.group_slice("proprio")]),
            "normalizer/actor_gravity_std": jnp.mean(newest[layout.frame_slice("projected_gravity")])}


def rollout_metrics(traj, actor: str) -> dict:
    """Means of one rollout of the real env (either learner): episodes, why they ended, every
    reward term per regime, regimes and gate weights. ``traj``: time-major ``rewards``, ``values``,
    ``dones``, ``regime``, ``motion_weight``, ``gate_target`` and the ``INFO_KEYS`` of ``info``."""
    info = traj.info
    done = traj.dones > 0
    m = {
        "rollout/reward": jnp.mean(traj.rewards),
        "rollout/reward_task": jnp.mean(info["reward_task"]),
        "rollout/value": jnp.mean(traj.values),
        "episode/finished": jnp.sum(done.astype(jnp.float32)),
        "episode/length": _mean_or_nan(info["episode_length"].astype(jnp.float32), done),
        "episode/return": _mean_or_nan(info["episode_return"], done),
        "counts/failures": jnp.sum(info["failed"].astype(jnp.float32)),
        "counts/tracking_failures": jnp.sum(info["tracking_failed"].astype(jnp.float32)),
        "counts/recovery_failures": jnp.sum(info["recovery_failed"].astype(jnp.float32)),
        # env steps whose substeps overflowed a MuJoCo Warp budget (always 0 under jax)
        "counts/physics_overflow": jnp.sum((info["physics_overflow"] != 0).astype(jnp.float32)),
    }  # recovery successes and time-outs: term/recovery_success, term/time_out below
    # Episode length by the regime the episode started in (tracking / recovery reset).
    for lib, name in ((0, "tracking"), (1, "recovery")):
        m[f"episode/length_{name}"] = _mean_or_nan(info["episode_length"].astype(jnp.float32),
                                                  done & (info["start_library"] == lib))
    # Normalized tracking return of the episodes started on the command (1 = the command tracked
    # perfectly for as long as the episode could last; an early fall scores low).
    m["episode/normalized_tracking_return"] = _mean_or_nan(info["episode_tracking_return"],
                                                           done & (info["start_library"] == 0))
    # Why episodes ended (and recovery successes), counted over the rollout.
    for cause, flag in info["termination"].items():
        m[f"term/{cause}"] = jnp.sum(flag.astype(jnp.float32))
    # The same two recovery ends of the recovery episodes that started down: gate target (0, 1),
    # i.e. not a recovered-like reset (`G1Env.reset`), which starts standing and may succeed on
    # its first step (the share of those is what `term/recovery_success` counted untrained).
    down = traj.gate_target[..., 1] > 0.5
    for cause in ("recovery_success", "recovery_timeout"):
        m[f"term/{cause}_down"] = jnp.sum((info["termination"][cause] & down).astype(jnp.float32))
    # The assist curriculum (`env.regime.assist_weight`; 0 when off): the envs' mean level, and the
    # upward force (share of the robot's weight) on the down-start recovery steps.
    m["assist/level"] = jnp.mean(info["assist_level"])
    m["assist/share_down"] = _mean_or_nan(info["assist_share"], down & (traj.regime == RECOVERY))
    # Every reward term's mean per step (x dt already), overall and per regime.
    for term, value in info["reward_terms"].items():
        m[f"reward/{term}"] = jnp.mean(value)
        for k, name in enumerate(REGIME_NAMES):
            m[f"reward_{name}/{term}"] = _mean_or_nan(value, traj.regime == k)
    for k, name in enumerate(REGIME_NAMES):
        in_k = traj.regime == k
        m[f"regime/frac_{name}"] = jnp.mean(in_k.astype(jnp.float32))
        if actor == "moe":
            m[f"gate/motion_weight_{name}"] = _mean_or_nan(traj.motion_weight, in_k)
    if actor == "moe":
        # By gate target instead of regime: recovered-like recovery resets carry target (1, 0),
        # so the recovery-regime mean mixes both targets.
        m["gate/motion_weight_target_recovery"] = _mean_or_nan(traj.motion_weight, traj.gate_target[..., 1] > 0.5)
        m["gate/motion_weight_target_motion"] = _mean_or_nan(traj.motion_weight, traj.gate_target[..., 0] > 0.5)
    return m


# ====================================================================== counters and compiled calls
def add_env_steps(c: jax.Array, n: int) -> jax.Array:
    lo = c[1] + n
    return jnp.stack([c[0] + lo // STEP_BASE, lo % STEP_BASE]).astype(jnp.int32)


class Compiled:
    """A jitted function compiled ahead of time on its first call (compile time recorded), or
    earlier, in the background, by `lower_ahead`.

    ``compile_s``: the program's own lowering + compilation seconds, wherever it ran. ``waited_s``:
    the seconds its first call was held up by it (``compile_s`` when compiled on that call; less,
    down to ~0, when `compile_ahead` compiled it beside the others)."""

    def __init__(self, fn: Callable, donate: tuple[int, ...], name: str):
        self.name = name
        self._jit = jax.jit(fn, donate_argnums=donate)
        self._exe = None
        self._pending: Future | None = None
        self.compile_s: float | None = None
        self.waited_s: float | None = None

    def lower_ahead(self, *args):
        """Trace and lower for ``args`` (arrays or `jax.ShapeDtypeStruct`s of the first call's
        types) in this thread, and hand the XLA compilation to a background thread (it releases
        the GIL, so several programs compile at once); the first call waits for it. Returns the
        outputs' shapes (`jax.ShapeDtypeStruct`s), the input of the program that follows."""
        t0 = time.perf_counter()
        traced = self._jit.trace(*args)
        if self._exe is None and self._pending is None:
            lowered = traced.lower()
            lower_s = time.perf_counter() - t0

            def build():
                t = time.perf_counter()
                exe = lowered.compile()
                self.compile_s = lower_s + time.perf_counter() - t
                return exe
            self._pending = _compile_pool().submit(build)
        return traced.out_info

    def __call__(self, *args):
        if self._exe is None:
            t0 = time.perf_counter()
            if self._pending is not None:
                pending, self._pending = self._pending, None
                self._exe = pending.result()  # a compile error surfaces here, on the call
            else:
                self._exe = self._jit.lower(*args).compile()
                self.compile_s = time.perf_counter() - t0
            self.waited_s = time.perf_counter() - t0
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
            return self._exe(*args)


@functools.cache
def _compile_pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=4, thread_name_prefix="xla-compile")


def compile_ahead(trainer, ts=None, warmup: bool = False) -> None:
    """Compile the training loop's programs side by side before their first calls: each is traced
    and lowered here, one after the other (tracing holds the GIL), from the shapes the one before
    it returns, and XLA compiles them all at once in background threads. On the first H200 run
    the `wm` learner's init, rollout and update compiled one after another in 20 + 61 + 113 s, a
    fifth of a 15-minute GPU stretch; side by side the wait is about the longest one.

    ``ts``: the state the loop starts from (a restored one; its shapes suffice), or None for a
    fresh run (then ``init`` is compiled too, and the normalizer warmup's program with ``warmup``).
    The programs are the ones `runs.train` calls: rollout and update, or the fused ``train_step``
    when the learner runs several iterations per call. A sharded trainer (``--devices``) is left
    to compile on its calls: shapes alone do not carry the shardings; ``--set compile_ahead=false``
    compiles each program on its first call, one after another, as before."""
    cfg = getattr(trainer, "cfg", None)
    if getattr(trainer, "mesh", None) is not None or not getattr(cfg, "compile_ahead", True):
        return
    fused = getattr(trainer, "iterations_per_call", 1) > 1
    progs = [trainer.rollout, trainer.train_step if fused else trainer.update]
    if ts is None:
        progs += [trainer._init] + ([trainer._warm] if warmup else [])
    if not all(isinstance(p, Compiled) for p in progs):  # a test's stand-in: compiled on its calls
        return
    if all(p._exe is not None or p._pending is not None for p in progs):
        return
    if ts is None:
        ts = trainer._init.lower_ahead(jax.random.PRNGKey(0))
    ts = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False)), ts)
    ts1, traj = trainer.rollout.lower_ahead(ts)
    if warmup:
        trainer._warm.lower_ahead(ts1, traj)
    if fused:
        trainer.train_step.lower_ahead(ts)
    else:
        trainer.update.lower_ahead(ts1, traj)
