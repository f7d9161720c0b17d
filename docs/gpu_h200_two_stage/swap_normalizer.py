"""The measurement record of README "The third GPU stretch": which part of stage 2 broke the
tracking, its network or its observation statistics?

    python docs/gpu_h200_two_stage/swap_normalizer.py WEIGHTS.onnx STATS.onnx OUT_DIR

Writes ``OUT_DIR/policy.onnx`` (+ ``policy.json``): the exported actor ``WEIGHTS.onnx`` with the
observation mean and std (the graph's ``obs_mean`` / ``obs_std`` constants, the actor's running
statistics at export) of ``STATS.onnx``. Both graphs must come from the same actor kind and
observation size. A diagnostic, not a trained policy: evaluate it with
``python -m experiments.evaluate --policy OUT_DIR --protocol tracking --motions dance --out ...``.
"""
import shutil
import sys
from pathlib import Path

import onnx


def _normalizer(model: onnx.ModelProto) -> dict[str, onnx.TensorProto]:
    found = {}
    for t in model.graph.initializer:
        for key in ("obs_mean", "obs_std"):
            if t.name == key or t.name.startswith(key + "_"):
                found[key] = t
    return found


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    weights, stats, out = Path(argv[0]), Path(argv[1]), Path(argv[2])
    w, s = onnx.load(str(weights)), onnx.load(str(stats))
    nw, ns = _normalizer(w), _normalizer(s)
    for key in ("obs_mean", "obs_std"):
        if key not in nw or key not in ns:
            print(f"error: {weights if key not in nw else stats}: no {key} constant in the graph", file=sys.stderr)
            return 2
        if list(nw[key].dims) != list(ns[key].dims):
            print(f"error: {key} shapes differ: {list(nw[key].dims)} ({weights}) vs {list(ns[key].dims)} ({stats})",
                  file=sys.stderr)
            return 2
        name = nw[key].name
        nw[key].CopyFrom(ns[key])
        nw[key].name = name
    out.mkdir(parents=True, exist_ok=True)
    onnx.save(w, str(out / "policy.onnx"))
    meta = weights.with_suffix(".json")
    if meta.exists():
        shutil.copy(meta, out / "policy.json")
    print(f"wrote {out / 'policy.onnx'}: the actor of {weights}, the observation statistics of {stats}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
