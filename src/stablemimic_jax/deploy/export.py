"""Deployable actor -> ONNX (built by hand with ``onnx.helper``, no torch) + ``policy.json``.

Only the deployable actor is exported: observation normalization, the mean network(s) and, for
the MoE actor, the gate. No critic, no log-std, no get-up library.

Graph (all float32, dynamic batch):

* input ``obs`` ``(batch, 884)``: 4 history frames x 221, oldest frame first (see ``policy.json``;
  another history ``h``, the trainer's ``env.history``, is ``(batch, h x 221)``: ``export(layout=...)``,
  the layout of a checkpoint from :func:`deploy_layout`);
* ``x = clip((obs - mean) / std, -obs_clip, obs_clip)``: the brax running-statistics
  normalization folded in as the first ``Sub`` / ``Div`` nodes, then a ``Clip`` node (output
  ``obs_clipped``) to +-``obs_clip`` (the trainer's ``ppo.obs_clip``, default 10);
* MoE: motion and recovery experts ``Gemm`` (+ ``Elu`` on hidden layers) on ``x``; the gate sees
  the proprio part of the 4 frames, ``Gather(x, idx, axis=1)`` with the 372 indices of
  ``networks.gate_obs_from_actor_obs``, then its ``Gemm``/``Elu`` layers, ``Div`` by tau and
  ``Softmax``; ``action_mean = w[:, 0:1] * mu_motion + w[:, 1:2] * mu_recovery`` (``Slice``,
  ``Mul``, ``Add``);
* the (blended) mean is clipped to +-``action_clip`` (the trainer's ``env.action_clip``, default
  5) by a last ``Clip`` node whose output is ``action_mean``;
* outputs ``action_mean`` ``(batch, 29)`` and, for the MoE actor, ``gate_weights``
  ``(batch, 2)`` (index 0 motion expert, 1 recovery expert).

Both clip bounds are also graph metadata (``obs_clip``, ``action_clip``) and fields of
``policy.json``. ``build_onnx`` refuses non-finite parameters or normalizer statistics (and a
non-positive std): an exported policy is finite by construction.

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

from stablemimic_jax.robots import DEFAULT_ROBOT, get_robot
from stablemimic_jax.learning import networks as N
from stablemimic_jax.envs.obs import LAYOUT, ObsLayout, make_layout
from stablemimic_jax.robots.spec import RobotSpec

OPSET = 17
IR_VERSION = 8
OBS_CLIP = 10.0     # default of the trainer's ppo.obs_clip (normalized observations)
ACTION_CLIP = 5.0   # default of the trainer's env.action_clip (raw action / action_mean)
OBS_CLIPPED = "obs_clipped"  # name of the clipped normalized observation in the graph


def deploy_clips(cfg: Any) -> tuple[float, float]:
    """``(obs_clip, action_clip)`` of a ``TrainConfig``; checkpoints written before the trainer
    had these fields get the defaults (10, 5)."""
    ppo, env = getattr(cfg, "ppo", None), getattr(cfg, "env", None)
    return float(getattr(ppo, "obs_clip", OBS_CLIP)), float(getattr(env, "action_clip", ACTION_CLIP))


def deploy_layout(cfg: Any, robot: RobotSpec | None = None) -> ObsLayout:
    """The observation layout a ``TrainConfig`` trained with (``obs.make_layout(robot,
    cfg.env.history)``, the robot the config names; configs without ``env.history`` get the default 4)."""
    env = getattr(cfg, "env", None)
    robot = robot or get_robot(getattr(env, "robot", DEFAULT_ROBOT))
    return make_layout(robot, int(getattr(env, "history", LAYOUT.history)))


def check_clip(name: str, value: float) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def check_finite(params: Mapping[str, Any], normalizer: Any = None, layout: ObsLayout = LAYOUT) -> None:
    """ValueError naming the first actor parameter / normalizer entry that is not finite (or a
    normalizer std <= 0); the normalizer has ``layout.actor_size`` entries."""
    import jax

    for kp, leaf in jax.tree_util.tree_flatten_with_path(actor_params_of(params))[0]:
        a = np.asarray(leaf)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"actor parameter {jax.tree_util.keystr(kp)} has {int(np.sum(~np.isfinite(a)))} "
                             "non-finite value(s): refusing to export")
    mean, std = normalizer_mean_std(normalizer, layout)
    for name, a in (("mean", mean), ("std", std)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"observation normalizer {name} has {int(np.sum(~np.isfinite(a)))} non-finite "
                             "value(s): refusing to export")
    if np.any(std <= 0.0):
        raise ValueError(f"observation normalizer std has {int(np.sum(std <= 0.0))} entries <= 0: refusing to export")


def normalizer_mean_std(normalizer: Any, layout: ObsLayout = LAYOUT) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) of the actor normalizer: a ``{"actor": state, ...}`` dict, a brax
    ``RunningStatisticsState`` / ``NestedMeanStd``, a ``{"mean", "std"}`` dict or ``None``
    (identity)."""
    n = layout.actor_size
    if normalizer is None:
        return np.zeros(n, np.float32), np.ones(n, np.float32)
    if isinstance(normalizer, Mapping) and "actor" in normalizer:
        normalizer = normalizer["actor"]
    if isinstance(normalizer, Mapping):
        mean, std = normalizer["mean"], normalizer["std"]
    else:
        mean, std = normalizer.mean, normalizer.std
    mean = np.asarray(mean, np.float32).reshape(-1)
    std = np.asarray(std, np.float32).reshape(-1)
    if mean.shape != (n,) or std.shape != (n,):
        raise ValueError(f"actor normalizer must have {n} entries, got {mean.shape}, {std.shape}")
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


def gate_indices(layout: ObsLayout = LAYOUT) -> np.ndarray:
    """Indices of the gate inputs (372: the proprio of the 4 frames, oldest first) in the actor obs."""
    return layout.gate_indices


def build_onnx(params: Mapping[str, Any], normalizer: Any = None, gate_tau: float = 1.0,
               kind: str | None = None, obs_clip: float = OBS_CLIP, action_clip: float = ACTION_CLIP,
               layout: ObsLayout = LAYOUT) -> onnx.ModelProto:
    """ONNX model of the deployable actor (see the module docstring) for an observation ``layout``."""
    ap = actor_params_of(params)
    kind = kind or kind_of(ap)
    if kind != kind_of(ap):
        raise ValueError(f"params are a {kind_of(ap)!r} actor, not {kind!r}")
    obs_clip, action_clip = check_clip("obs_clip", obs_clip), check_clip("action_clip", action_clip)
    check_finite(params, normalizer, layout)
    mean, std = normalizer_mean_std(normalizer, layout)
    b = _Builder()
    x = b.op("Sub", ["obs", b.const("obs_mean", mean[None])], "obs_centered")
    x = b.op("Div", [x, b.const("obs_std", std[None])], "obs_normalized")
    x = b.op("Clip", [x, b.const("obs_clip_lo", np.array(-obs_clip, np.float32)),
                      b.const("obs_clip_hi", np.array(obs_clip, np.float32))], "obs_clip", out=OBS_CLIPPED)
    outputs = [helper.make_tensor_value_info("action_mean", TensorProto.FLOAT, ["batch", layout.num_actions])]
    def reference_skip(mu: str) -> str:  # networks.ReferenceSkip: obs[idx] * scale + offset, added
        if not N.has_reference_skip(ap):
            return mu
        r = b.op("Gather", [x, b.const("skip_idx", np.asarray(N.reference_skip_indices(layout), np.int64))],
                 "reference_obs", axis=1)
        r = b.op("Mul", [r, b.const("skip_scale", np.asarray(ap["reference_skip"]["scale"], np.float32)[None])],
                 "reference_scaled")
        r = b.op("Add", [r, b.const("skip_offset", np.asarray(ap["reference_skip"]["offset"], np.float32)[None])],
                 "reference_action")
        if N.has_reference_skip_lead(ap):  # + obs[velocity idx] * velocity_scale (ppo.reference_skip_lead)
            v = b.op("Gather", [x, b.const("skip_vel_idx", np.asarray(N.reference_skip_velocity_indices(layout),
                                                                       np.int64))], "reference_vel_obs", axis=1)
            v = b.op("Mul", [v, b.const("skip_vel_scale", np.asarray(ap["reference_skip"]["velocity_scale"],
                                                                    np.float32)[None])], "reference_lead")
            r = b.op("Add", [r, v], "reference_action_led")
        return b.op("Add", [mu, r], "reference_skip")

    if kind == "mlp":
        mu = reference_skip(b.mlp(x, ap["policy"], "policy"))
    else:
        mu_m = reference_skip(b.mlp(x, ap["motion_expert"], "motion_expert"))
        mu_r = b.mlp(x, ap["recovery_expert"], "recovery_expert")
        g = b.op("Gather", [x, b.const("gate_idx", gate_indices(layout))], "gate_obs", axis=1)
        z = b.mlp(g, ap["gate"], "gate")
        z = b.op("Div", [z, b.const("gate_tau", np.array(gate_tau, np.float32))], "gate_logits")
        w = b.op("Softmax", [z], "gate", out="gate_weights", axis=-1)
        one = lambda v: b.const("i", np.array([v], np.int64))
        w_m = b.op("Slice", [w, one(N.GATE_MOTION), one(N.GATE_MOTION + 1), one(1)], "w_motion")
        w_r = b.op("Slice", [w, one(N.GATE_RECOVERY), one(N.GATE_RECOVERY + 1), one(1)], "w_recovery")
        a = b.op("Mul", [w_m, mu_m], "mix_motion")
        c = b.op("Mul", [w_r, mu_r], "mix_recovery")
        mu = b.op("Add", [a, c], "mix")
        outputs.append(helper.make_tensor_value_info("gate_weights", TensorProto.FLOAT, ["batch", 2]))
    b.op("Clip", [mu, b.const("action_clip_lo", np.array(-action_clip, np.float32)),
                  b.const("action_clip_hi", np.array(action_clip, np.float32))], "action_clip", out="action_mean")
    graph = helper.make_graph(
        b.nodes, f"stablemimic_{kind}_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", layout.actor_size])],
        outputs, initializer=b.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="stablemimic_jax")
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {"actor_kind": kind, "gate_tau": str(gate_tau), "obs_clip": str(obs_clip),
                                   "reference_skip": str(N.has_reference_skip(ap)).lower(),
                                   "reference_skip_lead": str(N.has_reference_skip_lead(ap)).lower(),
                                   "action_clip": str(action_clip),
                                   "obs_layout": f"{layout.history} x [" + " | ".join(
                                       f"{g} {layout.group_size(g)}" + ("" if any(
                                           b.actor for b in layout.frame_blocks if b.group == g) else " zeros")
                                       for g in layout.groups) + "], oldest first"})
    onnx.checker.check_model(model)
    return model


def policy_metadata(kind: str, gate_tau: float = 1.0, onnx_file: str | None = None,
                    obs_clip: float = OBS_CLIP, action_clip: float = ACTION_CLIP,
                    robot: RobotSpec | None = None, layout: ObsLayout = LAYOUT) -> dict:
    """Everything a deployment needs besides the network: joints, PD, rates, observation layout
    (all from ``robot``, default the G1, and ``layout``)."""
    L, r = layout, robot or get_robot()
    return {
        "format": "stablemimic_policy/1",
        "onnx": onnx_file,
        "actor_kind": kind,
        "gate_tau": gate_tau if kind == "moe" else None,
        "obs_clip": float(obs_clip),
        "action_clip": float(action_clip),
        "inputs": {"obs": ["batch", L.actor_size]},
        "outputs": ({"action_mean": ["batch", L.num_actions], "gate_weights": ["batch", 2]} if kind == "moe"
                    else {"action_mean": ["batch", L.num_actions]}),
        "gate_weights_order": ["motion_expert", "recovery_expert"] if kind == "moe" else None,
        "observation": {
            "size": L.actor_size, "history": L.history, "history_order": "oldest_first",
            "frame_size": L.frame_size, "frame_blocks": L.frame_metadata(),
            "history_init": f"at start the history holds the first frame repeated {L.history} times",
            "normalization": "folded into the ONNX graph: clip((obs - mean) / std, -obs_clip, obs_clip)",
            "command_advances": "one reference frame per control step (50 fps motions)",
        },
        "action": {
            "joint_target": "default_joint_pos + action_scale * action_mean",
            "clip": "action_mean is already clipped to [-action_clip, action_clip] in the ONNX graph",
            "deterministic": "use action_mean (no sampling)",
        },
        "joint_names": list(r.joint_names),
        "default_joint_pos": [float(v) for v in r.default_joint_pos],
        "action_scale": [float(v) for v in r.action_scale],
        "kp": [float(v) for v in r.kp],
        "kd": [float(v) for v in r.kd],
        "effort_limit": [float(v) for v in r.effort_limit],
        "armature": [float(v) for v in r.armature],
        "control_rate_hz": 1.0 / r.control_dt,
        "control_dt": r.control_dt,
        "physics_dt": r.sim_dt,
        "substeps": r.n_substeps,
        "key_bodies": list(r.key_bodies),
        "anchor_body": r.anchor_body,
        "root_body": r.root_body,
    }


def export(params: Mapping[str, Any], normalizer: Any, out: str | os.PathLike, gate_tau: float = 1.0,
           kind: str | None = None, obs_clip: float = OBS_CLIP, action_clip: float = ACTION_CLIP,
           layout: ObsLayout = LAYOUT) -> tuple[Path, Path]:
    """Write ``out`` (.onnx) and its metadata JSON next to it (``policy.onnx`` -> ``policy.json``);
    returns both paths. ``layout``: the observation layout the actor was trained with (a
    checkpoint's: :func:`deploy_layout` of its config). Nothing is written when the
    graph cannot be built (e.g. non-finite params, a normalizer of another size)."""
    out = Path(out)
    model = build_onnx(params, normalizer, gate_tau, kind, obs_clip, action_clip, layout)
    kind = model.graph.name.split("_")[1]
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(out))
    meta = out.with_suffix(".json")  # policy.onnx -> policy.json
    meta.write_text(json.dumps(policy_metadata(kind, gate_tau, out.name, obs_clip, action_clip, layout=layout),
                               indent=2) + "\n")
    return out, meta


def random_policy(kind: str = "moe", seed: int = 0, gate_tau: float = 1.0, layout: ObsLayout = LAYOUT):
    """(params, identity normalizer) of a randomly initialized actor for ``layout``, for tests and
    dry runs."""
    import jax

    nets = N.make_networks(kind, gate_tau=gate_tau, layout=layout)
    return nets.init(jax.random.PRNGKey(seed)), N.init_normalizer_params(layout=layout)


# ====================================================================== reading a policy file back
class PolicyFileError(ValueError):
    """A policy file that is not a deployable actor of this project (one-line message)."""


def _dims(value_info) -> list:
    t = value_info.type.tensor_type
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in t.shape.dim]


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return (text[:200] + "...") if len(text) > 200 else text


def _clip_bounds(graph, output: str) -> tuple[float, float] | None:
    """(lo, hi) of the ``Clip`` node producing ``output`` when its bounds are initializers."""
    inits = {t.name: t for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Clip" and output in node.output and len(node.input) == 3:
            lo, hi = (inits.get(n) for n in node.input[1:])
            if lo is not None and hi is not None:
                return float(numpy_helper.to_array(lo)), float(numpy_helper.to_array(hi))
    return None


def inspect_onnx(path: str | os.PathLike, metadata: str | os.PathLike | None = None,
                 robot: RobotSpec | None = None) -> dict:
    """Check that ``path`` is a deployable actor and return what the evaluator needs.

    Checks (each failure is a :class:`PolicyFileError` with a one-line message): the file parses
    as an ONNX model and passes ``onnx.checker``; exactly one graph input, float ``obs`` of shape
    ``(batch, h x 221)`` (``h`` history frames of the robot's frame; 884 for the default
    ``h = 4``); outputs ``action_mean`` ``(batch, 29)`` and, for a MoE actor only,
    ``gate_weights`` ``(batch, 2)``, nothing else; the metadata JSON (``metadata``, default the
    ``.json`` next to the ``.onnx`` when it exists) agrees: its ``observation.history`` /
    ``frame_size`` / ``size`` are consistent (``size = history x frame_size``), its
    ``inputs.obs`` is ``[batch, size]`` and the graph's input, its outputs and actor kind are the
    graph's, and its recorded clips are the graph's ``Clip`` bounds. Returns ``{"kind",
    "obs_clip", "action_clip", "layout", "metadata", "metadata_path"}``: ``layout`` is
    ``obs.make_layout(robot, h)`` with the history of the metadata (else of the graph's input);
    a clip is ``None`` when the graph has no such ``Clip`` node, as in files exported before
    clipping.
    """
    default = make_layout(robot)
    path = Path(path)
    g = _load_checked_graph(path)
    dims = _check_input(g, path, default)
    history = dims[1] // default.frame_size
    outs, kind = _check_outputs(g, path, default)
    obs_clip, act_clip = _graph_clips(g, path)
    meta_path = Path(metadata) if metadata is not None else path.with_suffix(".json")
    meta = None
    if metadata is not None or meta_path.is_file():
        meta = _read_metadata(meta_path)
        _check_metadata(meta, meta_path, path, robot, default.frame_size, dims, history, outs, kind,
                        obs_clip, act_clip)
    return {"kind": kind, "obs_clip": obs_clip, "action_clip": act_clip, "layout": make_layout(robot, history),
            "metadata": meta, "metadata_path": str(meta_path) if meta is not None else None}


# inspect_onnx phases --------------------------------------------------------
def _load_checked_graph(path: Path):
    """The graph of a file that parses as ONNX and passes ``onnx.checker``."""
    if not path.is_file():
        raise PolicyFileError(f"{path}: ONNX policy not found")
    try:
        model = onnx.load(str(path))
        onnx.checker.check_model(model)
    except Exception as e:  # noqa: BLE001 (protobuf / checker errors have many types)
        raise PolicyFileError(f"{path}: not a valid ONNX model ({type(e).__name__}: {_one_line(e)})") from None
    return model.graph


def _check_input(g, path: Path, default: ObsLayout) -> list:
    """The dims of the one float input ``obs`` [batch, h x frame]."""
    frame = default.frame_size
    init_names = {t.name for t in g.initializer}
    inputs = [i for i in g.input if i.name not in init_names]
    if len(inputs) != 1 or inputs[0].name != "obs":
        raise PolicyFileError(f"{path}: expected one input 'obs' of shape [batch, {default.actor_size}], got "
                              f"{[(i.name, _dims(i)) for i in inputs]}")
    obs = inputs[0]
    dims = _dims(obs)
    if (obs.type.tensor_type.elem_type != TensorProto.FLOAT or len(dims) != 2 or not isinstance(dims[1], int)
            or dims[1] <= 0 or dims[1] % frame):
        raise PolicyFileError(f"{path}: input 'obs' must be float32 [batch, {default.actor_size}] "
                              f"({default.history} history frames x {frame}; history h: [batch, h x {frame}]), got "
                              f"{TensorProto.DataType.Name(obs.type.tensor_type.elem_type)} {dims}")
    return dims


def _check_outputs(g, path: Path, default: ObsLayout) -> tuple[dict, str]:
    """``({name: dims}, actor kind)``: ``action_mean`` (+ ``gate_weights`` for a MoE)."""
    outs = {o.name: _dims(o) for o in g.output}
    if set(outs) not in ({"action_mean"}, {"action_mean", "gate_weights"}):
        raise PolicyFileError(f"{path}: outputs {sorted(outs)}; expected 'action_mean' (+ 'gate_weights' for a "
                              "MoE actor)")
    want = {"action_mean": default.num_actions, "gate_weights": 2}
    for name, d in outs.items():
        if len(d) != 2 or d[1] != want[name]:
            raise PolicyFileError(f"{path}: output {name!r} must be [batch, {want[name]}], got {d}")
    return outs, "moe" if "gate_weights" in outs else "mlp"


def _graph_clips(g, path: Path) -> tuple[float | None, float | None]:
    """The graph's observation and action ``Clip`` bounds (None where it has none)."""
    obs_b, act_b = _clip_bounds(g, OBS_CLIPPED), _clip_bounds(g, "action_mean")
    obs_clip = act_clip = None
    for name, bounds in (("obs", obs_b), ("action", act_b)):
        if bounds is not None and not (np.isfinite(bounds).all() and bounds[0] == -bounds[1] and bounds[1] > 0):
            raise PolicyFileError(f"{path}: {name} Clip bounds {bounds} are not a symmetric finite range")
    if obs_b is not None:
        obs_clip = obs_b[1]
    if act_b is not None:
        act_clip = act_b[1]
    return obs_clip, act_clip


def _read_metadata(meta_path: Path) -> dict:
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise PolicyFileError(f"{meta_path}: unreadable policy metadata ({_one_line(e)})") from None
    if not isinstance(meta, dict):
        raise PolicyFileError(f"{meta_path}: policy metadata is not a JSON object")
    return meta


def _check_metadata(meta: dict, meta_path: Path, path: Path, robot: RobotSpec | None, frame: int, dims: list,
                    history: int, outs: dict, kind: str, obs_clip, act_clip) -> None:
    """The policy JSON agrees with the graph: observation size, outputs, actor kind, clips."""
    m_hist, want_obs = _metadata_history(meta, meta_path, robot, frame)
    want_obs = dims[1] if want_obs is None else want_obs
    m_obs = (meta.get("inputs") or {}).get("obs")
    if not (isinstance(m_obs, list) and len(m_obs) == 2 and m_obs[1] == want_obs):
        raise PolicyFileError(f"{meta_path}: inputs.obs is {m_obs!r}, expected ['batch', {want_obs}]")
    if m_obs[1] != dims[1]:
        raise PolicyFileError(f"{path}: input [batch, {dims[1]}] is {history} history frames x {frame}, but "
                              f"{meta_path.name} records observation.history {m_hist} (inputs.obs {m_obs})")
    m_outs = meta.get("outputs")
    if not isinstance(m_outs, dict) or set(m_outs) != set(outs):
        raise PolicyFileError(f"{path}: outputs {sorted(outs)} disagree with {meta_path.name} "
                              f"{sorted(m_outs) if isinstance(m_outs, dict) else m_outs!r}")
    if meta.get("actor_kind") not in (None, kind):
        raise PolicyFileError(f"{path}: a {kind} graph, but {meta_path.name} says actor_kind "
                              f"{meta.get('actor_kind')!r}")
    for key, graph_value in (("obs_clip", obs_clip), ("action_clip", act_clip)):
        if key in meta and meta[key] is not None and (graph_value is None
                                                      or abs(float(meta[key]) - graph_value) > 1e-6):
            raise PolicyFileError(f"{path}: {meta_path.name} records {key} {meta[key]} but the graph's "
                                  f"Clip is {graph_value}")


def _metadata_history(meta: dict, meta_path: Path, robot: RobotSpec | None, frame: int
                      ) -> tuple[int | None, int | None]:
    """``(observation.history, observation size it implies)`` of a policy JSON (``(None, None)``
    without ``observation.history``), checked against its ``frame_size`` / ``size``."""
    ob = meta.get("observation")
    h = ob.get("history") if isinstance(ob, dict) else None
    if h is None:
        return None, None
    if isinstance(h, bool) or not isinstance(h, int) or h < 1:
        raise PolicyFileError(f"{meta_path}: observation.history is {h!r}, expected a number of frames >= 1")
    lay = make_layout(robot, h)
    if ob.get("frame_size", frame) != frame:
        raise PolicyFileError(f"{meta_path}: observation.frame_size is {ob['frame_size']!r}, expected {frame}")
    if ob.get("size", lay.actor_size) != lay.actor_size:
        raise PolicyFileError(f"{meta_path}: observation.size is {ob['size']!r}, expected {lay.actor_size} "
                              f"(observation.history {h} x {frame})")
    return h, lay.actor_size
