"""Benchmark: environment policy-steps/s next to the raw physics rate on the same model and batch.

    python -m experiments.bench_env [--num-envs 1024 4096 8192] [--steps 50] [--motions ...]

Raw physics = `mjx.step` x 4 substeps (one policy step) of the nominal model, vmapped over the
batch, started from the env's own reset states (half of them recovery resets, mostly lying).
Env = `G1Env.step` (action -> substeps -> references -> kernels -> regimes -> observations ->
auto-reset), vmapped; measured with the trainer's reset pool (one pre-computed reset per env
per rollout, included in the time) and with a fresh reset computed inside every step. Both run as one `lax.scan` of `--steps` policy steps inside jit, so the
ratio is the environment overhead on top of the physics. Prints one table; `--out` writes it.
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

from stablemimic_jax.env import G1Env
from stablemimic_jax.physics import mjx  # imported quietly (no warp notice)
from stablemimic_jax.config import make_config
from stablemimic_jax.paths import DEFAULT_GETUP_MOTIONS, DEFAULT_MOTIONS
from stablemimic_jax.trainer import load_libraries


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

    _, t_phys_compile = _time(physics, states.data)
    _, t_phys = _time(physics, states.data)
    if fresh_reset:
        _, t_env_compile = _time(rollout, states, jax.random.PRNGKey(1))
        _, t_env = _time(rollout, states, jax.random.PRNGKey(2))
    else:
        t_env_compile = t_env = float("nan")
    _, t_pool_compile = _time(rollout_pool, states, jax.random.PRNGKey(1))
    _, t_pool = _time(rollout_pool, states, jax.random.PRNGKey(2))
    phys_rate = num_envs * steps / t_phys
    env_rate = num_envs * steps / t_env
    pool_rate = num_envs * steps / t_pool
    return dict(num_envs=num_envs, physics_sps=phys_rate, env_sps=env_rate, ratio=env_rate / phys_rate,
                pool_sps=pool_rate, pool_ratio=pool_rate / phys_rate,
                compile_reset_s=t_reset, compile_physics_s=t_phys_compile - t_phys,
                compile_env_s=t_pool_compile - t_pool)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 8192])
    p.add_argument("--steps", type=int, default=50, help="policy steps per timed scan")
    p.add_argument("--impl", default=None, choices=["jax", "warp"],
                   help="MJX backend (default: the config's env.physics_impl, i.e. jax)")
    p.add_argument("--fresh-reset", action="store_true",
                   help="also time the env with a fresh reset computed inside every step")
    p.add_argument("--out", default=None, help="also write the table (Markdown) here")
    p.add_argument("--motions", nargs="+", default=list(DEFAULT_MOTIONS), help="command clips")
    p.add_argument("--getup-motions", nargs="+", default=list(DEFAULT_GETUP_MOTIONS), help="get-up clips")
    args = p.parse_args(argv)
    cfg = make_config("moe", motions=tuple(args.motions), getup_motions=tuple(args.getup_motions))
    if args.impl is not None:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, physics_impl=args.impl))
    env = G1Env(*load_libraries(cfg), cfg.env)
    dev = jax.devices()[0]
    head = (f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, mujoco {mujoco.__version__}, "
            f"MJX impl={env.impl}, python {platform.python_version()}, {args.steps} policy steps "
            f"(x{env.n_substeps} substeps) per scan, solver iterations {env.mj_model.opt.iterations}/"
            f"{env.mj_model.opt.ls_iterations}")
    rows = ["| envs | raw physics policy-steps/s | env policy-steps/s (reset pool) | env / physics "
            "(reset pool) | env policy-steps/s (reset every step) | env / physics (reset every step) "
            "| compile reset s | compile physics s | compile env s |", "|---|---|---|---|---|---|---|---|---|"]
    print(head, flush=True)
    for n in args.num_envs:
        r = bench(env, n, args.steps, args.fresh_reset)
        rows.append(f"| {n} | {r['physics_sps']:,.0f} | {r['pool_sps']:,.0f} | {r['pool_ratio']:.2f} | "
                    f"{r['env_sps']:,.0f} | {r['ratio']:.2f} | "
                    f"{r['compile_reset_s']:.1f} | {r['compile_physics_s']:.1f} | {r['compile_env_s']:.1f} |")
        print(rows[-1], flush=True)
    table = head + "\n\n" + "\n".join(rows) + "\n"
    print("\n" + table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
