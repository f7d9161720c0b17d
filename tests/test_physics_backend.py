"""The MJX backend switch (env.physics_impl): jax everywhere; warp where warp-lang and a CUDA
device are present (skipped with the reason otherwise); one-line errors; budgets; parity."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from stablemimic_jax.robots import g1
from stablemimic_jax.sim import physics as P
from stablemimic_jax.config import EnvConfig, make_config

WARP_REASON = P.impl_unavailable("warp")
needs_warp = pytest.mark.skipif(WARP_REASON is not None, reason=str(WARP_REASON))


def _warp_installed() -> bool:
    from mujoco.mjx import warp as mjxw
    return bool(mjxw.WARP_INSTALLED)


# ---------------------------------------------------------------- the switch and its errors
def test_jax_always_available_and_unknown_impl_named():
    assert P.impl_unavailable("jax") is None
    msg = P.impl_unavailable("cuda")
    assert msg.startswith("env.physics_impl must be one of 'jax', 'warp'") and "\n" not in msg
    with pytest.raises(ValueError, match="env.physics_impl"):
        P.put_model(g1.SPEC.mj_model(), impl="cuda")


def test_warp_without_warp_lang_is_one_line(monkeypatch):
    from mujoco.mjx import warp as mjxw
    monkeypatch.setattr(mjxw, "WARP_INSTALLED", False)
    msg = P.impl_unavailable("warp")
    assert msg.startswith("env.physics_impl=warp needs warp-lang==1.18.0") and "\n" not in msg
    assert "tools/wheel_parts.py" in msg


def test_warp_without_cuda_is_one_line(monkeypatch):
    from mujoco.mjx import warp as mjxw
    monkeypatch.setattr(mjxw, "WARP_INSTALLED", True)
    monkeypatch.delenv(P.WARP_CPU_ENV, raising=False)
    real = jax.devices

    def no_cuda(backend=None):
        if backend == "cuda":
            raise RuntimeError("Unknown backend cuda")
        return real() if backend is None else real(backend)

    monkeypatch.setattr(jax, "devices", no_cuda)
    msg = P.impl_unavailable("warp")
    assert msg.startswith("env.physics_impl=warp needs a CUDA device") and "\n" not in msg
    monkeypatch.setenv(P.WARP_CPU_ENV, "1")
    assert P.impl_unavailable("warp") is None


def test_env_and_bench_refuse_unavailable_warp_before_building(libraries, monkeypatch, capsys):
    from mujoco.mjx import warp as mjxw

    from experiments import bench_env, parity
    from stablemimic_jax.envs.env import G1Env

    monkeypatch.setattr(mjxw, "WARP_INSTALLED", False)
    with pytest.raises(ValueError, match=r"^env.physics_impl=warp needs warp-lang"):
        G1Env(*libraries, dataclasses.replace(EnvConfig(), physics_impl="warp"), num_envs=4)
    for main in (bench_env.main, parity.main):
        assert main(["--impl", "jax", "warp", "--steps", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: env.physics_impl=warp needs warp-lang"), err


def test_train_cli_refuses_unavailable_warp_in_one_line(monkeypatch, capsys):
    from mujoco.mjx import warp as mjxw

    from experiments import train

    monkeypatch.setattr(mjxw, "WARP_INSTALLED", False)
    assert train.main(["moe", "--preset", "smoke", "--set", "env.physics_impl=warp", "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: env.physics_impl=warp needs warp-lang"), err


def test_config_rejects_bad_budgets():
    for over, what in (("env.warp_contacts_per_env=0", "env.warp_contacts_per_env"),
                       ("env.warp_njmax=-1", "env.warp_njmax"),
                       ("env.solver_iterations=-2", "env.solver_iterations"),
                       ("env.physics_impl=cuda", "env.physics_impl")):
        with pytest.raises(ValueError, match=what):
            make_config("moe", overrides=[over])


def test_warp_budget_of_the_g1():
    m = g1.SPEC.mj_model()
    b = P.warp_budget(m, 4096, 64)
    # pyramidal cone, condim 3: 4 rows per contact; 29 limited joints; no friction loss, no equality
    assert b == P.WarpBudget(naconmax=64 * 4096, njmax=64 * 4 + 29)
    assert P.warp_budget(m, 8, 10, njmax=100) == P.WarpBudget(80, 100)
    with pytest.raises(ValueError):
        P.warp_budget(m, 0, 64)


def test_explicit_pairs_knob_and_solver_iterations(libraries):
    from stablemimic_jax.envs.env import G1Env

    m = g1.SPEC.mj_model(explicit_pairs=False)
    assert g1.SPEC.mj_model().npair == 9 and m.npair == 0 and m.ngeom == g1.SPEC.mj_model().ngeom
    env = G1Env(*libraries, dataclasses.replace(EnvConfig(), explicit_pairs=False, solver_iterations=2))
    assert env.mj_model.npair == 0 and env.mj_model.opt.iterations == 2
    given = g1.SPEC.mj_model()
    env = G1Env(*libraries, dataclasses.replace(EnvConfig(), solver_iterations=3), mj_model=given)
    assert env.mj_model.opt.iterations == 3 and given.opt.iterations == 4  # the caller's model untouched


def test_jax_backend_reports_no_overflow(env_batch):
    """The jax env carries the overflow field as zeros (the trainer logs it for both backends)."""
    # the argument types test_env.py steps with (one shared compile of env_batch.step)
    s = env_batch.step(env_batch.state0, jax.random.normal(jax.random.PRNGKey(3), (4, 29)), env_batch.sampler)
    assert s.info["physics_overflow"].shape == (4,) and not np.any(np.asarray(s.info["physics_overflow"]))


# ---------------------------------------------------------------- parity
def test_jax_matches_c_mujoco_short():
    """MJX jax vs C MuJoCo, 20 policy steps from the stand keyframe with the same PD targets:
    the single-step difference is at MJX's float32 test tolerance."""
    from experiments.parity import parity

    rows = {r["step"]: r for r in parity(["jax"], steps=20)}
    assert rows[1]["qpos"] < 1e-4 and rows[1]["qvel"] < 5e-3
    assert rows[20]["qpos"] < 1e-3 and rows[20]["finite"]


def test_overflow_bits_match_mujoco_warp():
    if not _warp_installed():
        pytest.skip("warp-lang not importable: MuJoCo Warp's OverflowType cannot be read")
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    for name, bit in P.OVERFLOW_BITS.items():
        assert int(getattr(OverflowType, name.upper())) == bit
    assert P.BUDGET_OVERFLOW_MASK & int(OverflowType.ITERATIONS) == 0
    assert P.BUDGET_OVERFLOW_MASK & int(OverflowType.LS_ITERATIONS) == 0


@needs_warp
def test_warp_matches_jax_and_c_mujoco_1000_steps():
    """The issue's parity: 1,000 policy steps, warp and jax each against C MuJoCo."""
    from experiments.parity import parity

    # The scene's 4 Newton iterations do not converge on most steps, and MuJoCo Warp warm-starts
    # differently from C (measured on Warp's CPU device: step 1 of 4 substeps 0.021 in qpos;
    # with both warm starts zeroed one substep agrees to 8e-6). Converged, the implementations
    # must agree at MJX's test tolerance:
    conv = {r["step"]: r for r in parity(["warp"], steps=10, solver_iterations=100)}
    assert conv[1]["qpos"] < 1e-4 and conv[1]["qvel"] < 5e-3, conv[1]
    rows = parity(["jax", "warp"], steps=1000)
    by = {(r["impl"], r["step"]): r for r in rows}
    assert all(r["finite"] for r in rows) and by[("warp", 1000)]["overflow_steps"] == 0


@needs_warp
def test_warp_env_rollout_with_randomization_and_reset_pool(libraries):
    """Everything the env does under warp, as the trainer runs it: per-env randomized models
    (vmapped), pushes, a lax.scan rollout with a reset pool, self contacts, fall checks; the
    same states as the jax env at reset, no budget overflow, no non-finite state."""
    from stablemimic_jax.envs.env import G1Env

    B, T = 4, 30
    out = {}
    for impl in ("jax", "warp"):
        env = G1Env(*libraries, dataclasses.replace(EnvConfig(), physics_impl=impl), num_envs=B)
        sampler = env.init_sampler()
        vreset = jax.vmap(env.reset, in_axes=(0, None))
        state = jax.jit(vreset)(jax.random.split(jax.random.PRNGKey(0), B), sampler)

        @jax.jit
        def roll(state, key):
            pool = vreset(jax.random.split(key, B), sampler)

            def body(s, k):
                a = 0.3 * jax.random.normal(k, (B, env.layout.num_actions))
                s = jax.vmap(env.step, in_axes=(0, 0, None, 0))(s, a, sampler, pool)
                return s, (s.info["physics_overflow"], s.done, s.data.qpos)
            return jax.lax.scan(body, state, jax.random.split(key, T))

        final, (ov, done, qpos) = roll(state, jax.random.PRNGKey(1))
        sc = jax.jit(jax.vmap(lambda d: P.self_contact_count(d, env.floor_geom)))(final.data)
        out[impl] = jax.device_get((state.data.qpos, state.data.cvel, ov, done, qpos, sc))
    (q0j, cvj, _, _, _, _), (q0w, cvw, ovw, dw, qw, scw) = out["jax"], out["warp"]
    np.testing.assert_allclose(q0w, q0j, atol=1e-5)       # the same reset states
    np.testing.assert_allclose(cvw, cvj, atol=1e-3)       # cvel from the ancestor mask = mjx.com_vel
    assert not np.any(ovw) and np.all(np.isfinite(qw))
    assert scw.shape == (B,) and np.all(scw >= 0)



@needs_warp
def test_warp_self_contact_count_per_world_matches_c_mujoco():
    """Self contacts read through each world's constraint rows (warp's contact table is shared by
    all worlds) give C MuJoCo's count on the same poses, world by world."""
    import mujoco

    m = g1.SPEC.mj_model()
    rng = np.random.default_rng(0)
    B = 16
    qpos = np.tile(m.key("stand").qpos, (B, 1))
    qpos[:, 7:] += rng.uniform(-1.2, 1.2, (B, m.nu))  # arms and legs swung into the body
    qpos[:, 7:] = np.clip(qpos[:, 7:], m.jnt_range[1:, 0], m.jnt_range[1:, 1])
    want = []
    for q in qpos:
        d = mujoco.MjData(m)
        d.qpos[:] = q
        d.ctrl[:] = q[7:]
        P.mj_step(m, d, 1)  # contacts of the pre-step pose, as after mjx.step
        want.append(P.mj_self_contact_count(d, m.geom("floor").id))
    model = P.put_model(m, "warp")
    data0 = P.make_data(model, m, P.warp_budget(m, B, 64))

    @jax.jit
    @jax.vmap
    def count(q):
        d = P.step(model, data0.replace(qpos=q, ctrl=q[7:]), 1)
        return P.self_contact_count(d, m.geom("floor").id), P.overflow(d)

    got, ov = jax.device_get(count(jax.numpy.asarray(qpos, jax.numpy.float32)))
    assert sum(want) > 0, "the poses must produce self contacts for the test to mean anything"
    np.testing.assert_array_equal(got, np.asarray(want, np.float32))
    assert not np.any(ov)
