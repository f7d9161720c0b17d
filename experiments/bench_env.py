"""Benchmark: MJX backends and throughput settings side by side, in one process on one device.

    python -m experiments.bench_env --impl jax warp --num-envs 4096 8192 16384 [--steps 50]
        [--solver-iterations 0 2 3 4] [--explicit-pairs on off] [--train-iterations 3] [--out FILE]

One row per (backend, solver iterations, explicit pairs, envs):
  raw physics  `mjx.step` x 4 substeps (one policy step) of the nominal model, vmapped over the
               batch, from the env's own reset states (half recovery resets, mostly lying);
               reported as physics steps/s (substeps x envs / s) and policy steps/s.
  env          `G1Env.step` (action -> substeps -> references -> kernels -> regimes ->
               observations -> auto-reset), vmapped, with the trainer's reset pool (one
               pre-computed reset per env per rollout, included in the time); `--fresh-reset`
               also times a fresh reset computed inside every step.
  training     (`--train-iterations K`) K PPO iterations of the `moe` trainer at that env count
               after its first (compile) one: training env-steps/s (envs x rollout steps / iteration
               time) and the update's share of an iteration.
Each is one jitted `lax.scan`. Solver iterations 0 = scene.xml's; explicit pairs off drops the
scene's 9 self-collision `<pair>`s (env.explicit_pairs). Warp rows also report the env steps that
overflowed a MuJoCo Warp budget (must be 0). Prints one Markdown table; `--out` writes it.
A backend that cannot run here (warp without warp-lang or a CUDA device) is one `error:` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time

import jax
import jax.numpy as jnp
import mujoco

from stablemimic_jax.envs.env import G1Env
from stablemimic_jax.sim import physics as P
from stablemimic_jax.sim.physics import mjx  # imported quietly (no warp notice)
from stablemimic_jax.config import make_config
from stablemimic_jax.paths import DEFAULT_GETUP_MOTIONS, DEFAULT_MOTIONS
from stablemimic_jax.learning.common import load_libraries


def _time(fn, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def bench(env, num_envs: int, steps: int, fresh_reset: bool) -> dict:
    sampler = env.init_sampler()
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    states, t_reset = _time(reset, jax.random.split(jax.random.PRNGKey(0), num_envs), sampler)

    model = env.mjx_model

    def physics_step(data, _):
        def sub(d, _):
            return mjx.step(model, d), None
        data, _ = jax.lax.scan(sub, data, None, length=env.n_substeps)
        return data, None

    @jax.jit
    def physics(data):
        return jax.lax.scan(jax.vmap(physics_step, in_axes=(0, None)), data, None, length=steps)[0]

    def env_rollout(use_pool: bool):
        vstep = jax.vmap(env.step, in_axes=(0, 0, None, 0 if use_pool else None))

        @jax.jit
        def run(states, key):
            # The trainer's convention: one pre-computed reset per env for the whole rollout;
            # without it each step computes a fresh reset for every env.
            pool = (jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), sampler)
                    if use_pool else None)

            def body(s, k):
                return vstep(s, 0.3 * jax.random.normal(k, (num_envs, env.layout.num_actions)), sampler, pool), None
            return jax.lax.scan(body, states, jax.random.split(key, steps))[0]
        return run

    rollout, rollout_pool = env_rollout(False), env_rollout(True)
    overflow = jax.jit(lambda st: jnp.sum(P.overflow(st.data) != 0))

    _, t_phys_compile = _time(physics, states.data)
    _, t_phys = _time(physics, states.data)
    if fresh_reset:
        _, t_env_compile = _time(rollout, states, jax.random.PRNGKey(1))
        _, t_env = _time(rollout, states, jax.random.PRNGKey(2))
    else:
        t_env_compile = t_env = float("nan")
    _, t_pool_compile = _time(rollout_pool, states, jax.random.PRNGKey(1))
    out, t_pool = _time(rollout_pool, states, jax.random.PRNGKey(2))
    # the last step's overflow flags (the rollout's earlier steps are cleared by each step)
    n_overflow = int(overflow(out))
    phys_rate = num_envs * steps / t_phys
    env_rate = num_envs * steps / t_env
    pool_rate = num_envs * steps / t_pool
    return dict(num_envs=num_envs, physics_sps=phys_rate, env_sps=env_rate, ratio=env_rate / phys_rate,
                substep_sps=phys_rate * env.n_substeps, overflow=n_overflow,
                pool_sps=pool_rate, pool_ratio=pool_rate / phys_rate,
                compile_reset_s=t_reset, compile_physics_s=t_phys_compile - t_phys,
                compile_env_s=t_pool_compile - t_pool)


def bench_training(cfg, iterations: int, profile_dir: str | None = None) -> dict:
    """``iterations`` PPO iterations after the first (compile) one: env-steps/s and update share.
    ``profile_dir``: one more iteration under `jax.profiler.trace` (TensorBoard / Perfetto)."""
    from stablemimic_jax.learning.ppo import Trainer

    trainer = Trainer(cfg)
    ts = jax.block_until_ready(trainer.init())
    roll = upd = 0.0
    for i in range(iterations + 1):
        ta = time.perf_counter()
        ts, traj = trainer.rollout(ts)
        jax.block_until_ready(traj)
        tb = time.perf_counter()
        ts, metrics = trainer.update(ts, traj)
        jax.block_until_ready(metrics)
        tc = time.perf_counter()
        if i > 0:
            roll, upd = roll + tb - ta, upd + tc - tb
    if profile_dir:
        with jax.profiler.trace(profile_dir):
            ts, traj = trainer.rollout(ts)
            jax.block_until_ready(traj)
            jax.block_until_ready(trainer.update(ts, traj))
    samples = cfg.ppo.num_envs * cfg.ppo.rollout_steps * iterations
    comp = trainer.compile_s
    return dict(train_sps=samples / (roll + upd), update_share=upd / (roll + upd),
                compile_train_s=comp.get("rollout", 0.0) + comp.get("update", 0.0),
                train_overflow=float(metrics.get("counts/physics_overflow", 0.0)))


def _on_off(v: str) -> bool:
    if v not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {v!r}")
    return v == "on"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, nargs="+", default=[4096, 8192, 16384])
    p.add_argument("--steps", type=int, default=50, help="policy steps per timed scan")
    p.add_argument("--impl", nargs="+", default=None, choices=list(P.IMPLS),
                   help="MJX backends to compare (default: the config's env.physics_impl, i.e. jax)")
    p.add_argument("--solver-iterations", type=int, nargs="+", default=[0],
                   help="Newton iterations to compare (0: scene.xml's)")
    p.add_argument("--explicit-pairs", type=_on_off, nargs="+", default=[True],
                   help="on / off: with / without the scene's self-collision <pair>s")
    p.add_argument("--train-iterations", type=int, default=0,
                   help="also time this many moe training iterations per row (after a compile iteration)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="with --train-iterations: trace one more iteration per row into DIR/<backend>_<envs>")
    p.add_argument("--fresh-reset", action="store_true",
                   help="also time the env with a fresh reset computed inside every step")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="config overrides for every row, e.g. env.warp_graph_mode=jax env.warp_contacts_per_env=96")
    p.add_argument("--out", default=None, help="also write the table (Markdown) here")
    p.add_argument("--motions", nargs="+", default=list(DEFAULT_MOTIONS), help="command clips")
    p.add_argument("--getup-motions", nargs="+", default=list(DEFAULT_GETUP_MOTIONS), help="get-up clips")
    args = p.parse_args(argv)
    bad = [f"--{k} must be >= {lo}" for k, v, lo in (("num-envs", min(args.num_envs), 1), ("steps", args.steps, 1),
                                                    ("solver-iterations", min(args.solver_iterations), 0),
                                                    ("train-iterations", args.train_iterations, 0)) if v < lo]
    if bad:
        print(f"error: {'; '.join(bad)}", file=sys.stderr)
        return 2
    try:
        base = make_config("moe", overrides=args.overrides, motions=tuple(args.motions),
                           getup_motions=tuple(args.getup_motions))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    impls = args.impl or [base.env.physics_impl]
    for impl in impls:  # every backend checked before anything is compiled
        reason = P.impl_unavailable(impl)
        if reason is not None:
            print(f"error: {reason}", file=sys.stderr)
            return 2
    libs = load_libraries(base)
    dev = jax.devices()[0]
    m0 = G1Env(*libs, base.env).mj_model
    head = (f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, mujoco {mujoco.__version__}, "
            f"python {platform.python_version()}, {args.steps} policy steps (x{round(0.02 / m0.opt.timestep)} "
            f"substeps) per scan; scene solver iterations {m0.opt.iterations}/{m0.opt.ls_iterations}")
    cols = ["backend", "solver iters", "self pairs", "envs", "physics steps/s (substeps)", "raw physics policy-steps/s",
            "env steps/s (reset pool)", "env / physics", "compile physics s", "compile env s", "warp overflow envs"]
    if args.fresh_reset:
        cols += ["env steps/s (reset every step)"]
    if args.train_iterations:
        cols += ["training env-steps/s", "update share", "compile train s"]
    rows = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    print(head, flush=True)
    print(rows[0], flush=True)
    for impl in impls:
        for iters in args.solver_iterations:
            for pairs in args.explicit_pairs:
                env_cfg = dataclasses.replace(base.env, physics_impl=impl, solver_iterations=iters,
                                              explicit_pairs=pairs)
                for n in args.num_envs:
                    env = G1Env(*libs, env_cfg, num_envs=n)
                    r = bench(env, n, args.steps, args.fresh_reset)
                    cells = [impl, str(env.mj_model.opt.iterations), "on" if pairs else "off", str(n),
                             f"{r['substep_sps']:,.0f}", f"{r['physics_sps']:,.0f}", f"{r['pool_sps']:,.0f}",
                             f"{r['pool_ratio']:.2f}", f"{r['compile_physics_s']:.1f}", f"{r['compile_env_s']:.1f}",
                             str(r["overflow"]) if impl == "warp" else "-"]
                    if args.fresh_reset:
                        cells += [f"{r['env_sps']:,.0f}"]
                    if args.train_iterations:
                        cfg = dataclasses.replace(base, env=env_cfg, ppo=dataclasses.replace(base.ppo, num_envs=n))
                        prof = (f"{args.profile}/{impl}_it{iters}_pairs{'on' if pairs else 'off'}_{n}"
                                if args.profile else None)
                        t = bench_training(cfg, args.train_iterations, prof)
                        cells += [f"{t['train_sps']:,.0f}", f"{t['update_share']:.2f}", f"{t['compile_train_s']:.1f}"]
                    rows.append("| " + " | ".join(cells) + " |")
                    print(rows[-1], flush=True)
    table = head + "\n\n" + "\n".join(rows) + "\n"
    print("\n" + table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
