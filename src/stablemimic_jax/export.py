"""Deployable actor -> ONNX (built by hand with ``onnx.helper``, no torch) + ``policy.json``.

Only the deployable actor is exported: observation normalization, the mean network(s) and, for
the MoE actor, the gate. No critic, no log-std, no get-up library.

Graph (all float32, dynamic batch):

* input ``obs`` ``(batch, 884)``: 4 history frames x 221, oldest frame first (see ``policy.json``);
* ``x = (obs - mean) / std``: the brax running-statistics normalization folded in as the first
  ``Sub`` / ``Div`` nodes (``running_statistics.normalize`` without clipping, as in training);
* MoE: motion and recovery experts ``Gemm`` (+ ``Elu`` on hidden layers) on ``x``; the gate sees
  the proprio part of the 4 frames, ``Gather(x, idx, axis=1)`` with the 372 indices of
  ``networks.gate_obs_from_actor_obs``, then its ``Gemm``/``Elu`` layers, ``Div`` by tau and
  ``Softmax``; ``action_mean = w[:, 0:1] * mu_motion + w[:, 1:2] * mu_recovery`` (``Slice``,
  ``Mul``, ``Add``);
* outputs ``action_mean`` ``(batch, 29)`` and, for the MoE actor, ``gate_weights``
  ``(batch, 2)`` (index 0 motion expert, 1 recovery expert).

Deployment: joint position target ``q_target = default_joint_pos + action_scale * action_mean``
in the joint order of ``policy.json``, tracked by PD with its kp/kd at 200 Hz physics, the policy
at 50 Hz.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from stablemimic_jax import g1
from stablemimic_jax import networks as N

OPSET = 17
IR_VERSION = 8


def normalizer_mean_std(normalizer: Any) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) of the actor normalizer: a ``{"actor": state, ...}`` dict, a brax
    ``RunningStatisticsState`` / ``NestedMeanStd``, a ``{"mean", "std"}`` dict or ``None``
    (identity)."""
    if normalizer is None:
        return np.zeros(N.ACTOR_OBS, np.float32), np.ones(N.ACTOR_OBS, np.float32)
    if isinstance(normalizer, Mapping) and "actor" in normalizer:
        normalizer = normalizer["actor"]
    if isinstance(normalizer, Mapping):
        mean, std = normalizer["mean"], normalizer["std"]
    else:
        mean, std = normalizer.mean, normalizer.std
    mean = np.asarray(mean, np.float32).reshape(-1)
    std = np.asarray(std, np.float32).reshape(-1)
    if mean.shape != (N.ACTOR_OBS,) or std.shape != (N.ACTOR_OBS,):
        raise ValueError(f"actor normalizer must have {N.ACTOR_OBS} entries, got {mean.shape}, {std.shape}")
    return mean, std


def actor_params_of(params: Mapping[str, Any]) -> Mapping[str, Any]:
    """The actor's flax ``params`` collection from ``{"actor", "critic"}`` or the actor itself."""
    p = params["actor"] if "actor" in params else params
    return p["params"] if "params" in p and len(p) == 1 else p


def kind_of(actor_params: Mapping[str, Any]) -> str:
    if "motion_expert" in actor_params and "gate" in actor_params:
        return "moe"
    if "policy" in actor_params:
        return "mlp"
    raise ValueError(f"unrecognized actor params (keys {sorted(actor_params)})")


class _Builder:
    def __init__(self):
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._n = 0

    def name(self, base: str) -> str:
        self._n += 1
        return f"{base}_{self._n}"

    def const(self, base: str, value: np.ndarray) -> str:
        n = self.name(base)
        self.inits.append(numpy_helper.from_array(np.asarray(value), n))
        return n

    def op(self, op_type: str, inputs: list[str], base: str, out: str | None = None, **attrs) -> str:
        out = out or self.name(base)
        self.nodes.append(helper.make_node(op_type, inputs, [out], name=self.name(op_type), **attrs))
        return out

    def mlp(self, x: str, p: Mapping[str, Any], prefix: str, out: str | None = None) -> str:
        """Dense layers hidden_0..hidden_k (ELU) then output (linear), as ``networks.MLP``."""
        hidden = sorted((k for k in p if k.startswith("hidden_")), key=lambda k: int(k.split("_")[1]))
        for k in hidden:
            w = self.const(f"{prefix}/{k}/kernel", np.asarray(p[k]["kernel"], np.float32))
            b = self.const(f"{prefix}/{k}/bias", np.asarray(p[k]["bias"], np.float32))
            x = self.op("Gemm", [x, w, b], f"{prefix}/{k}")
            x = self.op("Elu", [x], f"{prefix}/{k}/elu", alpha=1.0)
        w = self.const(f"{prefix}/output/kernel", np.asarray(p["output"]["kernel"], np.float32))
        b = self.const(f"{prefix}/output/bias", np.asarray(p["output"]["bias"], np.float32))
        return self.op("Gemm", [x, w, b], f"{prefix}/output", out=out)


def gate_indices() -> np.ndarray:
    """Indices of the 372 gate inputs (proprio of the 4 frames, oldest first) in the 884 obs."""
    start = N.COMMAND_DIM + N.GETUP_DIM
    return np.concatenate([f * N.FRAME + start + np.arange(N.PROPRIO_DIM) for f in range(N.HISTORY)]
                          ).astype(np.int64)


def build_onnx(params: Mapping[str, Any], normalizer: Any = None, gate_tau: float = 1.0,
               kind: str | None = None) -> onnx.ModelProto:
    """ONNX model of the deployable actor (see the module docstring)."""
    ap = actor_params_of(params)
    kind = kind or kind_of(ap)
    if kind != kind_of(ap):
        raise ValueError(f"params are a {kind_of(ap)!r} actor, not {kind!r}")
    mean, std = normalizer_mean_std(normalizer)
    b = _Builder()
    x = b.op("Sub", ["obs", b.const("obs_mean", mean[None])], "obs_centered")
    x = b.op("Div", [x, b.const("obs_std", std[None])], "obs_normalized")
    outputs = [helper.make_tensor_value_info("action_mean", TensorProto.FLOAT, ["batch", N.ACTION])]
    if kind == "mlp":
        b.mlp(x, ap["policy"], "policy", out="action_mean")
    else:
        mu_m = b.mlp(x, ap["motion_expert"], "motion_expert")
        mu_r = b.mlp(x, ap["recovery_expert"], "recovery_expert")
        g = b.op("Gather", [x, b.const("gate_idx", gate_indices())], "gate_obs", axis=1)
        z = b.mlp(g, ap["gate"], "gate")
        z = b.op("Div", [z, b.const("gate_tau", np.array(gate_tau, np.float32))], "gate_logits")
        w = b.op("Softmax", [z], "gate", out="gate_weights", axis=-1)
        one = lambda v: b.const("i", np.array([v], np.int64))
        w_m = b.op("Slice", [w, one(N.GATE_MOTION), one(N.GATE_MOTION + 1), one(1)], "w_motion")
        w_r = b.op("Slice", [w, one(N.GATE_RECOVERY), one(N.GATE_RECOVERY + 1), one(1)], "w_recovery")
        a = b.op("Mul", [w_m, mu_m], "mix_motion")
        c = b.op("Mul", [w_r, mu_r], "mix_recovery")
        b.op("Add", [a, c], "mix", out="action_mean")
        outputs.append(helper.make_tensor_value_info("gate_weights", TensorProto.FLOAT, ["batch", 2]))
    graph = helper.make_graph(
        b.nodes, f"stablemimic_{kind}_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", N.ACTOR_OBS])],
        outputs, initializer=b.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="stablemimic_jax")
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {"actor_kind": kind, "gate_tau": str(gate_tau),
                                   "obs_layout": "4 x [command 64 | getup 64 zeros | proprio 93], oldest first"})
    onnx.checker.check_model(model)
    return model


def policy_metadata(kind: str, gate_tau: float = 1.0, onnx_file: str | None = None) -> dict:
    """Everything a deployment needs besides the network: joints, PD, rates, observation layout."""
    frame_blocks = [
        {"name": "command", "size": N.COMMAND_DIM, "parts": [
            {"name": "ref_joint_pos", "size": 29, "unit": "rad"},
            {"name": "ref_joint_vel", "size": 29, "unit": "rad/s"},
            {"name": "ref_anchor_ori_6d_in_robot_anchor_frame", "size": 6,
             "note": "first two columns of R(q_robot_torso^-1 q_ref_torso), row-major"}]},
        {"name": "getup", "size": N.GETUP_DIM, "parts": [{"name": "zeros", "size": 64,
                                                          "note": "always zero at deployment"}]},
        {"name": "proprio", "size": N.PROPRIO_DIM, "parts": [
            {"name": "base_ang_vel_body", "size": 3, "unit": "rad/s", "note": "pelvis frame (qvel[3:6])"},
            {"name": "projected_gravity", "size": 3, "note": "world (0,0,-1) in the pelvis frame"},
            {"name": "joint_pos_minus_default", "size": 29, "unit": "rad"},
            {"name": "joint_vel", "size": 29, "unit": "rad/s"},
            {"name": "last_action", "size": 29, "note": "previous raw action (policy output)"}]},
    ]
    return {
        "format": "stablemimic_policy/1",
        "onnx": onnx_file,
        "actor_kind": kind,
        "gate_tau": gate_tau if kind == "moe" else None,
        "inputs": {"obs": ["batch", N.ACTOR_OBS]},
        "outputs": ({"action_mean": ["batch", N.ACTION], "gate_weights": ["batch", 2]} if kind == "moe"
                    else {"action_mean": ["batch", N.ACTION]}),
        "gate_weights_order": ["motion_expert", "recovery_expert"] if kind == "moe" else None,
        "observation": {
            "size": N.ACTOR_OBS, "history": N.HISTORY, "history_order": "oldest_first",
            "frame_size": N.FRAME, "frame_blocks": frame_blocks,
            "history_init": "at start the history holds the first frame repeated 4 times",
            "normalization": "folded into the ONNX graph: (obs - mean) / std",
            "command_advances": "one reference frame per control step (50 fps motions)",
        },
        "action": {
            "joint_target": "default_joint_pos + action_scale * action_mean",
            "deterministic": "use action_mean (no sampling)",
        },
        "joint_names": list(g1.JOINT_NAMES),
        "default_joint_pos": [float(v) for v in g1.DEFAULT_JOINT_POS],
        "action_scale": [float(v) for v in g1.ACTION_SCALE],
        "kp": [float(v) for v in g1.KP],
        "kd": [float(v) for v in g1.KD],
        "effort_limit": [float(v) for v in g1.EFFORT_LIMIT],
        "armature": [float(v) for v in g1.JOINT_ARMATURE],
        "control_rate_hz": 1.0 / g1.CONTROL_DT,
        "control_dt": g1.CONTROL_DT,
        "physics_dt": g1.SIM_DT,
        "substeps": g1.N_SUBSTEPS,
        "key_bodies": list(g1.KEY_BODIES),
        "anchor_body": g1.ANCHOR_BODY,
        "root_body": g1.ROOT_BODY,
    }


def export(params: Mapping[str, Any], normalizer: Any, out: str | os.PathLike, gate_tau: float = 1.0,
           kind: str | None = None) -> tuple[Path, Path]:
    """Write ``out`` (.onnx) and its metadata JSON next to it (``policy.onnx`` -> ``policy.json``);
    returns both paths."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = build_onnx(params, normalizer, gate_tau, kind)
    kind = model.graph.name.split("_")[1]
    onnx.save(model, str(out))
    meta = out.with_suffix(".json")  # policy.onnx -> policy.json
    meta.write_text(json.dumps(policy_metadata(kind, gate_tau, out.name), indent=2) + "\n")
    return out, meta


def random_policy(kind: str = "moe", seed: int = 0, gate_tau: float = 1.0):
    """(params, identity normalizer) of a randomly initialized actor, for tests and dry runs."""
    import jax

    nets = N.make_networks(kind, gate_tau=gate_tau)
    return nets.init(jax.random.PRNGKey(seed)), N.init_normalizer_params()
