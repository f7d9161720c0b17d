"""Data-parallel training: a 2-device run equals a 1-device run with the same total batch and seed.

Runs in a subprocess because the 2 CPU devices must be requested before jax initializes
(XLA_FLAGS=--xla_force_host_platform_device_count=2).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SCRIPT = r"""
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

p1, n1 = one_update(1)
p2, n2 = one_update(2)
assert (n1, n2) == (1, 2), (n1, n2)
worst = max(float(np.max(np.abs(a - b))) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)))
scale = max(float(np.max(np.abs(a))) for a in jax.tree.leaves(p1))
print("max abs diff", worst, "param scale", scale)
assert worst < 1e-4, worst
print("OK")
"""


@pytest.mark.slow  # its own interpreter: two Trainer builds and compiles
def test_two_devices_match_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=1500)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
