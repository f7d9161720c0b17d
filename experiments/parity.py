"""Parity: the same model and actions under MJX (jax / warp) and C MuJoCo, step by step.

    python -m experiments.parity --impl jax warp [--steps 1000] [--seed 0] [--out FILE]

From the G1's standing keyframe with a small random joint perturbation, every backend runs the
same PD targets (the default pose plus a smooth random offset, 0.1 rad, new every 10 policy
steps) for ``--steps`` policy steps of 4 substeps. Each MJX backend is compared to C MuJoCo
(float64) at steps 1, 10, 100, ... and the last: max |qpos| and |qvel| difference, root height
difference. MJX runs in float32, so differences grow with the step count once contacts switch;
MJX's own tests compare single steps at atol 1e-4 .. 5e-3 (mujoco/mjx/_src/*_test.py), which is
the scale to read the first rows against. Prints one Markdown table; `--out` writes it.
"""

from __future__ import annotations

import argparse
import copy
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax.robots import g1
from stablemimic_jax.sim import physics as P


def targets(mj_model: mujoco.MjModel, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(qpos0 (nq,), PD targets (steps, nu)) shared by every backend."""
    rng = np.random.default_rng(seed)
    key = mj_model.key("stand")
    qpos0 = key.qpos.copy()
    qpos0[7:] += rng.uniform(-0.05, 0.05, mj_model.nu)
    base = key.qpos[7:]
    knots = rng.uniform(-0.1, 0.1, (steps // 10 + 2, mj_model.nu))
    t = np.arange(steps) / 10.0
    i = np.floor(t).astype(int)
    w = (t - i)[:, None]
    return qpos0, base + (1 - w) * knots[i] + w * knots[i + 1]


def run_c(mj_model, qpos0, ctrl, n_substeps) -> tuple[np.ndarray, np.ndarray]:
    d = mujoco.MjData(mj_model)
    d.qpos[:] = qpos0
    qs, vs = [], []
    for c in ctrl:
        d.ctrl[:] = c
        P.mj_step(mj_model, d, n_substeps)
        qs.append(d.qpos.copy())
        vs.append(d.qvel.copy())
    return np.array(qs), np.array(vs)


def run_mjx(mj_model, impl, qpos0, ctrl, n_substeps) -> tuple[np.ndarray, np.ndarray, int]:
    """(qpos, qvel) per policy step and the number of steps with a warp budget overflow."""
    model = P.put_model(mj_model, impl=impl)
    budget = P.warp_budget(mj_model, 1, 64) if impl == "warp" else None
    data = P.make_data(model, mj_model, budget).replace(qpos=jnp.asarray(qpos0, jnp.float32))

    @jax.jit
    def rollout(data, ctrl):
        def body(d, c):
            d = P.step(model, d.replace(ctrl=c), n_substeps)
            return d, (d.qpos, d.qvel, P.overflow(d))
        return jax.lax.scan(body, data, ctrl)[1]

    q, v, ov = jax.device_get(rollout(data, jnp.asarray(ctrl, jnp.float32)))
    return np.asarray(q, np.float64), np.asarray(v, np.float64), int(np.sum(np.asarray(ov) != 0))


def checkpoints(steps: int) -> list[int]:
    marks = [1]
    while marks[-1] * 10 < steps:
        marks.append(marks[-1] * 10)
    return sorted(set(marks + [steps]))


def parity(impls, steps: int = 1000, seed: int = 0, mj_model: mujoco.MjModel | None = None,
           solver_iterations: int = 0) -> list[dict]:
    """One dict per (impl, checkpoint step): max |dqpos|, max |dqvel|, |dz root| vs C MuJoCo.
    ``solver_iterations`` > 0 replaces the scene's 4 Newton iterations (and ls_iterations 8 ->
    the same count): converged, the comparison shows the implementations rather than where
    each one's unconverged solve (and warm start) stops."""
    m = mj_model or g1.SPEC.mj_model()
    if solver_iterations:
        m = copy.copy(m)
        m.opt.iterations = solver_iterations
        m.opt.ls_iterations = max(m.opt.ls_iterations, solver_iterations)
    n_sub = g1.SPEC.n_substeps
    qpos0, ctrl = targets(m, steps, seed)
    qc, vc = run_c(m, qpos0, ctrl, n_sub)
    rows = []
    for impl in impls:
        q, v, n_over = run_mjx(m, impl, qpos0, ctrl, n_sub)
        for s in checkpoints(steps):
            k = s - 1
            rows.append(dict(impl=impl, step=s, qpos=float(np.max(np.abs(q[k] - qc[k]))),
                             qvel=float(np.max(np.abs(v[k] - vc[k]))), root_z=float(abs(q[k, 2] - qc[k, 2])),
                             finite=bool(np.all(np.isfinite(q[:s]))), overflow_steps=n_over))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--impl", nargs="+", default=["jax"], choices=list(P.IMPLS))
    p.add_argument("--steps", type=int, default=1000, help="policy steps (x4 substeps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--solver-iterations", type=int, default=0,
                   help="Newton iterations for every backend (0: the scene's 4, which do not converge on most "
                        "steps; MuJoCo Warp then differs from C by its warm start)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.solver_iterations < 0:
        print(f"error: --solver-iterations must be >= 0, got {args.solver_iterations}", file=sys.stderr)
        return 2
    if args.steps < 1:
        print(f"error: --steps must be >= 1, got {args.steps}", file=sys.stderr)
        return 2
    for impl in args.impl:
        reason = P.impl_unavailable(impl)
        if reason is not None:
            print(f"error: {reason}", file=sys.stderr)
            return 2
    dev = jax.devices()[0]
    head = (f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, mujoco {mujoco.__version__}; "
            f"G1 stand keyframe, smooth random PD targets, seed {args.seed}; MJX float32 vs C MuJoCo float64")
    lines = ["| backend | policy step | max abs qpos diff | max abs qvel diff | root height diff | finite | "
             "warp overflow steps |", "|---|---|---|---|---|---|---|"]
    head += f"; solver iterations {args.solver_iterations or 'scene (4)'}"
    for r in parity(args.impl, args.steps, args.seed, solver_iterations=args.solver_iterations):
        lines.append(f"| {r['impl']} | {r['step']} | {r['qpos']:.2e} | {r['qvel']:.2e} | {r['root_z']:.2e} | "
                     f"{r['finite']} | {r['overflow_steps'] if r['impl'] == 'warp' else '-'} |")
    table = head + "\n\n" + "\n".join(lines) + "\n"
    print(table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
