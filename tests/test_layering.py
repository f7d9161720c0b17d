"""The module layering: the CPU evaluator, export and checkpoint I/O sit below the trainer.

Each check runs in a fresh interpreter, so modules imported by other tests of the session
cannot hide (or fake) an import.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

TRAINER_MODULES = ("stablemimic_jax.train", "stablemimic_jax.trainer")


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_evaluator_export_and_checkpoint_io_do_not_import_the_trainer():
    code = (
        "import sys\n"
        "import stablemimic_jax.evaluation, stablemimic_jax.eval_pool, stablemimic_jax.export\n"
        "import stablemimic_jax.checkpoint as C, stablemimic_jax.artifact\n"
        "from stablemimic_jax.config import config_to_dict, make_config\n"
        "cfg = make_config('moe', 'smoke')\n"
        "assert C.config_from_dict(config_to_dict(cfg)) == cfg  # what reading a checkpoint's config runs\n"
        f"bad = [m for m in {TRAINER_MODULES!r} if m in sys.modules]\n"
        "assert not bad, bad\n"
        "print('OK')\n")
    r = _run(code)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]


def test_config_and_checkpoint_sources_name_no_trainer_import():
    """No lazy ``from stablemimic_jax.train(er) import`` hides inside a function either."""
    src = REPO / "src" / "stablemimic_jax"
    for name in ("config.py", "checkpoint.py", "artifact.py", "paths.py", "export.py", "evaluation.py",
                 "eval_protocol.py", "eval_metrics.py", "eval_policy.py", "eval_pool.py", "losses.py", "runlog.py"):
        text = (src / name).read_text()
        for mod in TRAINER_MODULES:
            short = mod.rsplit(".", 1)[1]
            assert f"from {mod} import" not in text and f"import {mod}" not in text, (name, mod)
            assert f"from stablemimic_jax import {short}" not in text, (name, mod)


def test_a_config_written_before_the_split_still_loads():
    """The first H100 run's config.json (written by the pre-split `train.py`) reads back through
    `config.py`, validates, and describes networks of the paper's sizes."""
    import json

    from stablemimic_jax import config as C
    from stablemimic_jax import networks as N
    from stablemimic_jax import obs

    d = json.loads((REPO / "docs" / "gpu_h100" / "moe_4096_config.json").read_text())
    cfg = C.config_from_dict(d.get("config", d))
    C.validate_config(cfg)
    assert (cfg.preset, cfg.actor, cfg.ppo.num_envs) == ("moe", "moe", 4096)
    assert cfg.segment_getups is False  # a key it predates keeps the old behaviour (whole clips)
    layout = obs.make_layout(history=cfg.env.history)
    assert (layout.actor_size, layout.gate_size, layout.critic_size) == (884, 372, 1428)
    import jax

    params = jax.eval_shape(N.make_networks(cfg.actor, layout=layout).init, jax.random.PRNGKey(0))
    assert (N.param_count(params["actor"]), N.param_count(params["critic"])) == (1_298_301, 896_001)


def test_no_warp_notice_unless_warp_is_asked_for():
    """mujoco.mjx prints two "Failed to import warp" lines at import on a machine without Warp;
    the package keeps them quiet and shows them only for ``physics_impl="warp"``."""
    import importlib.util

    import pytest

    if importlib.util.find_spec("warp") is not None:
        pytest.skip("NVIDIA Warp is installed here: there is no notice to hide")
    code = ("import stablemimic_jax.export, stablemimic_jax.train, stablemimic_jax.evaluation, stablemimic_jax.render\n"
            "import mujoco\n"
            "from stablemimic_jax import g1, physics\n"
            "print('IMPORTED', flush=True)\n"
            "try:\n"
            "    physics.put_model(mujoco.MjModel.from_xml_path(str(g1.scene_xml())), impl='warp')\n"
            "except ValueError as e:\n"
            "    print('WARP-ERROR', e)\n")
    r = _run(code)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Failed to import" not in r.stdout.split("IMPORTED")[0] + r.stderr, r.stdout + r.stderr
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("WARP-ERROR")]
    assert line and "physics_impl=warp needs NVIDIA Warp" in line[0] and "Failed to import warp" in line[0], r.stdout


def test_pytest_settings_print_the_slowest_and_hide_orbax_unraisables():
    """Issue 21.4 / the suite's time: `pytest -q` (the README's command, CI's) lists the 15
    slowest tests, knows the `slow` marker, and filters the unraisable-exception warnings of
    garbage-collected orbax read coroutines, so it ends on its summary."""
    import tomllib

    ini = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert "--durations=15" in ini["addopts"].split()
    assert any(m.startswith("slow:") for m in ini["markers"])
    assert any("PytestUnraisableExceptionWarning" in f and "coroutine" in f for f in ini["filterwarnings"])
