"""The module layering: the CPU evaluator, export and checkpoint I/O sit below the trainer.

Each check runs in a fresh interpreter, so modules imported by other tests of the session
cannot hide (or fake) an import.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

TRAINER_MODULES = ("stablemimic_jax.runs.train", "stablemimic_jax.learning.ppo")


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_evaluator_export_and_checkpoint_io_do_not_import_the_trainer():
    code = (
        "import sys\n"
        "import stablemimic_jax.evaluation.runner, stablemimic_jax.evaluation.pool, stablemimic_jax.deploy.export\n"
        "import stablemimic_jax.runs.checkpoint as C, stablemimic_jax.runs.artifact\n"
        "from stablemimic_jax.config import config_to_dict, make_config\n"
        "cfg = make_config('moe', 'smoke')\n"
        "assert C.config_from_dict(config_to_dict(cfg)) == cfg  # what reading a checkpoint's config runs\n"
        f"bad = [m for m in {TRAINER_MODULES!r} if m in sys.modules]\n"
        "assert not bad, bad\n"
        "print('OK')\n")
    r = _run(code)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]


def test_config_and_checkpoint_sources_name_no_trainer_import():
    """No lazy ``from stablemimic_jax.runs.train import`` / ``learning.ppo`` hides inside a function either."""
    src = REPO / "src" / "stablemimic_jax"
    for name in ("config.py", "runs/checkpoint.py", "runs/artifact.py", "paths.py", "deploy/export.py",
                 "evaluation/runner.py", "evaluation/protocol.py", "evaluation/metrics.py", "evaluation/policy.py",
                 "evaluation/pool.py", "learning/losses.py", "runs/runlog.py"):
        text = (src / name).read_text()
        for mod in TRAINER_MODULES:
            pkg, short = mod.rsplit(".", 1)
            assert f"from {mod} import" not in text and f"import {mod}" not in text, (name, mod)
            assert f"from {pkg} import {short}" not in text, (name, mod)


def test_a_config_written_before_the_split_still_loads():
    """The first H100 run's config.json (written by the pre-split `train.py`) reads back through
    `config.py`, validates, and describes networks of the paper's sizes."""
    import json

    from stablemimic_jax import config as C
    from stablemimic_jax.learning import networks as N
    from stablemimic_jax.envs import obs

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


# ====================================================================== the package layout
# Which subpackages each one may import (every import counts, also one inside a function or
# under TYPE_CHECKING). "core" is the top-level modules (config, math, paths). Read it bottom-up:
# the robot, the physics, the motions, the env, the learners, a training run, the deployable
# policy, the matched evaluation, the pictures.
ALLOWED = {
    "core": set(),
    "robots": {"core"},
    "sim": {"core"},
    "motion": {"core", "robots"},
    "envs": {"core", "robots", "sim", "motion"},
    "learning": {"core", "robots", "sim", "motion", "envs"},
    "runs": {"core", "robots", "sim", "motion", "envs", "learning"},
    "deploy": {"core", "robots", "envs", "learning"},
    "evaluation": {"core", "robots", "sim", "motion", "envs", "learning", "runs", "deploy"},
    "viz": {"core", "robots", "sim", "motion", "envs", "learning", "runs", "deploy", "evaluation"},
}
PKG_DIR = REPO / "src" / "stablemimic_jax"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG_DIR.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PKG_DIR.rglob("*.py"))}


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``path`` imports anywhere in its text (a package counts as its
    ``__init__``; ``from pkg import mod`` counts as ``pkg.mod``)."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                     for a in node.names]
        else:
            continue
        out |= {n for n in names if n.split(".")[0] == "stablemimic_jax" and n != "stablemimic_jax"}
    return out


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or parts[1] in ALLOWED else "core"


def test_every_module_sits_in_a_layer():
    for name in _modules():
        if name != "stablemimic_jax":
            assert _layer(name) in ALLOWED, name


def test_imports_between_subpackages_go_the_allowed_way():
    modules = _modules()
    bad = []
    for name, path in modules.items():
        if name == "stablemimic_jax":
            continue
        src = _layer(name)
        for dep in _imports(path, modules):
            dst = _layer(dep)
            if dst != src and dst not in ALLOWED[src]:
                bad.append(f"{name} ({src}) imports {dep} ({dst})")
    assert not bad, "\n".join(bad)


def test_no_import_cycles_between_modules():
    modules = _modules()
    graph = {n: {d for d in _imports(p, modules) if d in modules} for n, p in modules.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def test_the_layering_check_sees_a_lazy_upward_import(tmp_path, monkeypatch):
    """The checks above read imports inside functions too: one lazy import of the trainer from
    the env is reported."""
    fake = tmp_path / "stablemimic_jax"
    for p in PKG_DIR.rglob("*.py"):
        dst = fake / p.relative_to(PKG_DIR)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_text(p.read_text())
    kern = fake / "envs" / "kernels.py"
    kern.write_text(kern.read_text() + "\n\ndef _late():\n    from stablemimic_jax.learning import ppo  # noqa\n")
    monkeypatch.setattr(sys.modules[__name__], "PKG_DIR", fake)
    import pytest

    with pytest.raises(AssertionError, match="envs.kernels .envs. imports stablemimic_jax.learning.ppo"):
        test_imports_between_subpackages_go_the_allowed_way()


def test_src_reads_nothing_from_experiments():
    """The package holds its own data (the disturbance table is package data): no string in
    ``src/`` other than a docstring names the ``experiments/`` folder."""
    import ast

    for path in PKG_DIR.rglob("*.py"):
        tree = ast.parse(path.read_text())
        docs = {id(n.body[0].value) for n in ast.walk(tree)
                if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
                and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                assert "experiments/" not in node.value and node.value != "experiments", (path, node.value)


def test_only_the_robot_registry_names_the_g1():
    """Outside ``robots/`` the G1 is reached through a RobotSpec (``robots.get_robot``, the
    config's ``env.robot``), never by importing its module."""
    modules = _modules()
    bad = [n for n, p in modules.items() if not n.startswith("stablemimic_jax.robots")
           and "stablemimic_jax.robots.g1" in _imports(p, modules)]
    assert not bad, bad


def test_the_readme_tree_lists_every_module():
    """The package tree in the README's "Where each idea lives" names every module of each
    subpackage (and every top-level module) and nothing that is gone."""
    import re

    text = (REPO / "README.md").read_text()
    section = text[text.index("## Where each idea lives"):]
    block = section[section.index("```") + 3:]
    block = block[:block.index("```")]
    lines: dict[str, str] = {}
    current = "core"
    for line in block.strip("\n").splitlines():
        m = re.match(r"^(\w+)/\s", line)
        if m:
            current = m.group(1)
        elif not line.startswith(" "):
            current = "core"
        lines[current] = lines.get(current, "") + " " + line
    for name in _modules():
        parts = name.split(".")
        if parts[-1] == "__init__" or name == "stablemimic_jax" or len(parts) == 2 and parts[1] in ALLOWED:
            continue
        layer, stem = _layer(name), parts[-1]
        assert layer in lines, f"README tree has no line for {layer}/"
        assert re.search(rf"\b{stem}\b", lines[layer]), f"README tree line of {layer}/ misses {stem}"
    for layer, line in lines.items():
        if layer != "core":
            assert (PKG_DIR / layer).is_dir(), f"README lists {layer}/, not in the tree"


def test_no_warp_notice_unless_warp_is_asked_for():
    """mujoco.mjx prints two "Failed to import warp" lines at import on a machine without Warp;
    the package keeps them quiet and shows them only for ``physics_impl="warp"``."""
    import importlib.util

    import pytest

    if importlib.util.find_spec("warp") is not None:
        pytest.skip("NVIDIA Warp is installed here: there is no notice to hide")
    code = ("import stablemimic_jax.deploy.export, stablemimic_jax.runs.train, stablemimic_jax.evaluation.runner\n"
            "import stablemimic_jax.viz.render\n"
            "from stablemimic_jax.robots import get_robot\n"
            "from stablemimic_jax.sim import physics\n"
            "print('IMPORTED', flush=True)\n"
            "try:\n"
            "    physics.put_model(get_robot().mj_model(), impl='warp')\n"
            "except ValueError as e:\n"
            "    print('WARP-ERROR', e)\n")
    r = _run(code)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Failed to import" not in r.stdout.split("IMPORTED")[0] + r.stderr, r.stdout + r.stderr
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("WARP-ERROR")]
    assert line and "physics_impl=warp needs warp-lang" in line[0] and "Failed to import warp" in line[0], r.stdout


def test_pytest_settings_print_the_slowest_and_hide_orbax_unraisables():
    """Issue 21.4 / the suite's time: `pytest -q` (the README's command, CI's) lists the 15
    slowest tests, knows the `slow` marker, and filters the unraisable-exception warnings of
    garbage-collected orbax read coroutines, so it ends on its summary."""
    import tomllib

    ini = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert "--durations=15" in ini["addopts"].split()
    assert any(m.startswith("slow:") for m in ini["markers"])
    assert any("PytestUnraisableExceptionWarning" in f and "coroutine" in f for f in ini["filterwarnings"])


def test_xdist_workers_group_the_tests_that_share_a_compile_and_hand_out_the_longest_first():
    """Issue 21 / the suite's time: in an xdist worker (collection runs there, with `dist` set to
    "no" by xdist) every test gets the xdist_group of its shared compiled program, and the
    longest groups come first; a serial run keeps the file order and adds no group."""
    import conftest

    class Item:
        def __init__(self, path):
            self.fspath, self.marks = path, []

        def add_marker(self, mark):
            self.marks.append(mark)

    names = ["test_env.py", "test_losses.py", "test_train.py", "test_wm.py", "test_physics_backend.py",
             "test_learning.py"]
    items = [Item(REPO / "tests" / n) for n in names]
    serial = list(items)
    conftest.pytest_collection_modifyitems(type("Cfg", (), {})(), serial)
    assert serial == items and not any(i.marks for i in items)
    worker = type("Cfg", (), {"workerinput": {"workerid": "gw0"}})()
    conftest.pytest_collection_modifyitems(worker, items)
    groups = [i.marks[0].args[0] for i in items]
    assert all(m.name == "xdist_group" for i in items for m in i.marks)
    assert groups == ["tiny_trainer", "tiny_trainer", "test_wm", "env_batch", "env_batch", "test_losses"]
    assert [Path(str(i.fspath)).name for i in items][:2] == ["test_train.py", "test_learning.py"]


def test_xla_flags_are_merged_never_overwritten():
    """`add_xla_flags` adds only the flags whose names are not set yet: the tests' compile flags
    (conftest) reach every subprocess, and a flag from outside, or a test's own, wins."""
    from conftest import TEST_XLA_FLAGS
    from stablemimic_jax.xla_flags import add_xla_flags, merged_xla_flags
    import os

    import pytest

    assert merged_xla_flags(None, "--a=1") == "--a=1"
    assert merged_xla_flags("--a=2 --b", "--a=1", "--c=3") == "--a=2 --b --c=3"
    with pytest.raises(ValueError, match="must start with '--'"):  # XLA would drop every flag after it
        merged_xla_flags(None, "intra_op_parallelism_threads=1")
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=2"}
    out = add_xla_flags(*TEST_XLA_FLAGS, "--xla_force_host_platform_device_count=2", environ=env)
    assert out.split() == ["--xla_backend_optimization_level=2", "--xla_llvm_disable_expensive_passes=true",
                           "--xla_force_host_platform_device_count=2"] and env["XLA_FLAGS"] == out
    have = os.environ["XLA_FLAGS"].split()
    assert all(f in have or f.split("=")[0] in " ".join(have) for f in TEST_XLA_FLAGS)


def test_a_flag_added_after_the_evaluators_still_reaches_xla():
    """experiments/evaluate.py adds its one-thread flag at import; a device count added after it
    (test_multidevice's) still takes effect: every word of XLA_FLAGS is a real "--" flag (a bare
    ``intra_op_parallelism_threads=1`` there once made XLA drop everything after it)."""
    import os

    code = ("import experiments.evaluate\n"
            "from stablemimic_jax.xla_flags import add_xla_flags\n"
            "add_xla_flags('--xla_force_host_platform_device_count=2')\n"
            "import jax\n"
            "print(len(jax.devices()))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "2", out.stdout
