"""Data-parallel training: a 2-device run equals a 1-device run with the same total batch and seed.

Runs in subprocesses because the 2 CPU devices must be requested before jax initializes
(XLA_FLAGS=--xla_force_host_platform_device_count=2). The 1-device and the 2-device run are two
processes started together (each compile is mostly one core's work, so on 2 cores they overlap);
each saves its updated params and this process compares them.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stablemimic_jax.xla_flags import add_xla_flags

REPO = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import sys
import jax, numpy as np
assert len(jax.devices()) == 2, jax.devices()
from stablemimic_jax.config import make_config
from stablemimic_jax.learning.ppo import Trainer

def one_update(devices):
    cfg = make_config("moe", "smoke", devices=devices, clip_frames=60,
                      overrides=["ppo.num_envs=4", "ppo.rollout_steps=3", "ppo.epochs=1", "ppo.minibatches=2",
                                 # Adam's first step is lr * sign(g): a gradient near 0 whose sign flips
                                 # with the reduction order moves a param by 2 lr, so keep lr small
                                 "ppo.schedule=fixed", "ppo.learning_rate=1e-5", "ppo.normalizer_warmup=false"])
    tr = Trainer(cfg)
    ts = tr.init()
    p0 = jax.device_get(ts.params)
    ts, _ = tr.train_step(ts)
    moved = max(float(np.max(np.abs(a - b))) for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(jax.device_get(ts.params))))
    assert moved > 1e-6, moved
    leaf = jax.tree.leaves(ts.env_state.data.qpos)[0]
    return jax.device_get(ts.params), len(leaf.sharding.device_set)

devices, out = int(sys.argv[1]), sys.argv[2]
params, n = one_update(devices)
np.savez(out, *jax.tree.leaves(params), n=n)
print("OK")
"""


def _leaves(path: Path) -> tuple[int, list[np.ndarray]]:
    with np.load(path) as z:
        return int(z["n"]), [z[f"arr_{i}"] for i in range(len(z.files) - 1)]


@pytest.mark.slow  # its own interpreters: two Trainer builds and compiles
def test_two_devices_match_one_device(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    add_xla_flags("--xla_force_host_platform_device_count=2", environ=env)  # keeps conftest's compile flags
    logs = {d: open(tmp_path / f"log{d}.txt", "w+") for d in (1, 2)}  # files: no pipe fills while we wait
    procs = {d: subprocess.Popen([sys.executable, "-c", SCRIPT, str(d), str(tmp_path / f"params{d}.npz")], cwd=REPO,
                                 env=env, stdout=logs[d], stderr=subprocess.STDOUT, text=True)
             for d in (1, 2)}
    try:
        for p in procs.values():
            p.wait(timeout=1500)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    for d, p in procs.items():
        logs[d].seek(0)
        out = logs[d].read()
        logs[d].close()
        assert p.returncode == 0 and "OK" in out, f"{d} device(s):\n" + out[-6000:]
    (n1, p1), (n2, p2) = _leaves(tmp_path / "params1.npz"), _leaves(tmp_path / "params2.npz")
    assert (n1, n2) == (1, 2), (n1, n2)
    assert len(p1) == len(p2) > 0 and all(a.shape == b.shape for a, b in zip(p1, p2))
    worst = max(float(np.max(np.abs(a - b))) for a, b in zip(p1, p2))
    scale = max(float(np.max(np.abs(a))) for a in p1)
    print("max abs diff", worst, "param scale", scale)
    assert worst < 1e-4, worst
