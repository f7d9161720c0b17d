"""Collision pair count, contact budget and MJX step rate of the G1 scene.

    .venv/bin/python experiments/bench_model.py [--batch 64] [--steps 20]

Pairs are counted the way MJX builds its list (mujoco.mjx._src.collision_driver.geom_pairs:
explicit <pair>s, then body pairs that pass MuJoCo's filters -- same weld body, parent/child,
<exclude> -- and the contype/conaffinity bit test). The step rate is for a jit(vmap) of one
policy step (N_SUBSTEPS mjx.step calls with a PD target), half the worlds standing and half
lying face down, after a warm-up call.
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax.sim.physics import mjx  # first: mujoco.mjx imported without the warp notice
from mujoco.mjx._src import collision_driver  # noqa: I001
from stablemimic_jax.robots import g1


def pair_counts(m: mujoco.MjModel) -> dict:
    floor = m.geom("floor").id
    pairs = list(collision_driver.geom_pairs(m))
    explicit = [p for p in pairs if p[2] >= 0]
    floor_pairs = [p for p in pairs if p[2] < 0 and floor in p[:2]]
    other = [p for p in pairs if p[2] < 0 and floor not in p[:2]]
    return dict(total=len(pairs), floor=len(floor_pairs), explicit=len(explicit), other=len(other))


def lying_qpos(m: mujoco.MjModel) -> np.ndarray:
    d = mujoco.MjData(m)
    a = np.pi / 2
    d.qpos[3:7] = [np.cos(a / 2), 0, np.sin(a / 2), 0]
    d.qpos[7:] = 0.0
    J = g1.JOINT_NAMES.index
    for s in ("left", "right"):
        d.qpos[7 + J(f"{s}_elbow_joint")] = 1.45
    mujoco.mj_kinematics(m, d)
    d.qpos[2] += 0.12 - d.xpos[m.body("pelvis").id][2]
    return d.qpos.copy()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20, help="timed policy steps")
    args = ap.parse_args()

    m = mujoco.MjModel.from_xml_path(str(g1.scene_xml()))
    pc = pair_counts(m)
    mx = mjx.put_model(m)
    d0 = mjx.make_data(m)
    print(f"device: {jax.devices()[0].device_kind} ({platform.processor() or platform.machine()}), "
          f"jax {jax.__version__}, mujoco {mujoco.__version__}")
    print(f"collision pairs checked by MJX: {pc['total']} = {pc['floor']} floor + {pc['explicit']} explicit"
          f" + {pc['other']} other")
    print(f"max contacts (mjx.Data ncon): {getattr(d0, '_impl', d0).ncon}")
    print(f"solver: {mujoco.mjtSolver(m.opt.solver).name} iterations={m.opt.iterations} "
          f"ls_iterations={m.opt.ls_iterations} timestep={m.opt.timestep} cone={mujoco.mjtCone(m.opt.cone).name}")

    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    stand = d.qpos.copy()
    lie = lying_qpos(m)
    B = args.batch
    qpos = np.stack([stand if i < B // 2 else lie for i in range(B)])
    ctrl = np.stack([qpos[i, 7:] for i in range(B)]).astype(np.float32)

    def one(q, c):
        return mjx.make_data(mx).replace(qpos=q, ctrl=c)

    batch = jax.jit(jax.vmap(one))(jnp.asarray(qpos, jnp.float32), jnp.asarray(ctrl))

    def policy_step(dx):
        def sub(dx, _):
            return mjx.step(mx, dx), None

        dx, _ = jax.lax.scan(sub, dx, None, length=g1.N_SUBSTEPS)
        return dx

    step = jax.jit(jax.vmap(policy_step))
    t0 = time.perf_counter()
    batch = step(batch)
    jax.block_until_ready(batch.qpos)
    compile_s = time.perf_counter() - t0
    batch = step(batch)  # warm-up
    jax.block_until_ready(batch.qpos)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        batch = step(batch)
    jax.block_until_ready(batch.qpos)
    dt = time.perf_counter() - t0
    rate = args.steps * B / dt
    print(f"compile + first call: {compile_s:.1f} s")
    print(f"batch {B}, {g1.N_SUBSTEPS} substeps: {rate:.0f} policy-steps/s "
          f"({rate * g1.N_SUBSTEPS:.0f} physics steps/s, {dt / args.steps * 1e3:.0f} ms per batched policy step)")
    print(f"finite: {bool(np.isfinite(np.asarray(batch.qpos)).all())}, "
          f"pelvis z stand/lie: {float(batch.qpos[0, 2]):.3f}/{float(batch.qpos[-1, 2]):.3f}")


if __name__ == "__main__":
    main()
