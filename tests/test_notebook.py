"""notebooks/explore.ipynb runs top to bottom (nbclient) and shows its plots and frame strips.

The kernel is this interpreter (the venv): a temporary kernelspec whose argv is ``sys.executable``
is put first on ``JUPYTER_PATH``, so a system-wide ``python3`` kernelspec cannot pick another
Python. Slow (one MJX compile at batch 2, a few minutes on a small CPU).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "explore.ipynb"
MIN_IMAGES = 7  # clip plot, clip strip, gate target, env rewards, env strip, rollout plot, rollout strip
KERNEL = "stablemimic-test-venv"

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")


def _kernelspec(tmp: Path) -> None:
    d = tmp / "kernels" / KERNEL
    d.mkdir(parents=True)
    (d / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "stablemimic venv (test)", "language": "python"}))


@pytest.mark.slow  # a kernel that runs the whole notebook
def test_explore_notebook_runs(tmp_path, monkeypatch):
    _kernelspec(tmp_path / "jupyter")
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter") + os.pathsep + os.environ.get("JUPYTER_PATH", ""))
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name=KERNEL, timeout=1200, allow_errors=False,
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError (with the traceback) on any error
    wall = time.perf_counter() - t0
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= MIN_IMAGES, f"{len(images)} image outputs, expected >= {MIN_IMAGES}"
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert f"python: {sys.executable}" in text, "the kernel did not run this interpreter"
    print(f"notebook executed in {wall:.0f} s, {len(images)} images")
