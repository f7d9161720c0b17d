"""The deployed policy of the evaluation: an exported ONNX actor, a checkpoint's flax actor, or a
builtin test policy (``zero``, ``random-moe`` / ``random-mlp``), all called as
``policy(obs (B, 884)) -> (action mean, gate weights | None)`` (:func:`load_policy`).

Each policy carries the observation layout it was trained with (``policy.layout``, an
``obs.ObsLayout``: ``obs (B, history x 221)``): an ONNX file's from its ``policy.json`` /
graph input (``export.inspect_onnx``), a checkpoint's from its config (``env.history``,
``export.deploy_layout``); the evaluator builds its history of that length
(:func:`policy_layout`)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stablemimic_jax.learning import networks as N
from stablemimic_jax.evaluation.protocol import ROBOT
from stablemimic_jax.deploy.export import (ACTION_CLIP, OBS_CLIP, PolicyFileError, actor_params_of, deploy_clips,
                                    deploy_layout, inspect_onnx, kind_of, normalizer_mean_std)
from stablemimic_jax.envs.obs import LAYOUT, ObsLayout


class OnnxPolicy:
    """onnxruntime session of an exported actor; ``__call__(obs (B, 884)) -> (mean, gate | None)``.

    The file is checked first (``export.inspect_onnx``: a parseable model, input ``obs``
    ``(batch, history x 221)``, ``layout`` its history's, outputs ``action_mean`` (+ ``gate_weights`` for MoE), agreement with its
    metadata JSON) and run once on a zero batch; any failure is a ``PolicyFileError`` with a
    one-line message. The graph is used as it is (its own clips, ``obs_clip``/``action_clip``;
    ``None`` for a graph exported before clipping)."""

    def __init__(self, path: str | os.PathLike, threads: int = 1, metadata: str | os.PathLike | None = None):
        import onnxruntime as ort

        info = inspect_onnx(path, metadata)
        self.layout: ObsLayout = info["layout"]
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3  # errors only: failures are raised, not printed
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
            self.outputs = [o.name for o in self.session.get_outputs()]
            probe = dict(zip(self.outputs, self.session.run(None, {"obs": np.zeros((2, self.layout.actor_size),
                                                                                       np.float32)})))
        except Exception as e:  # noqa: BLE001 (onnxruntime raises its own exception types)
            raise PolicyFileError(f"{path}: onnxruntime cannot run it ({type(e).__name__}: "
                                  f"{' '.join(str(e).split())[:200]})") from None
        for name, width in (("action_mean", self.layout.num_actions), ("gate_weights", 2)):
            if name in probe and probe[name].shape != (2, width):
                raise PolicyFileError(f"{path}: output {name!r} has shape {probe[name].shape} for a batch of 2, "
                                      f"expected (2, {width})")
        self.kind = info["kind"]
        self.obs_clip, self.action_clip = info["obs_clip"], info["action_clip"]
        self.metadata_path = info["metadata_path"]
        self.path = str(Path(path).resolve())
        self.name = f"onnx:{Path(path).name}"

    def __call__(self, obs: np.ndarray):
        res = dict(zip(self.outputs, self.session.run(None, {"obs": np.asarray(obs, np.float32)})))
        return res["action_mean"], res.get("gate_weights")


class JaxPolicy:
    """The flax actor with its observation normalizer, jitted; same call as ``OnnxPolicy``.
    Deployed as exported: ``clip((obs - mean) / std, +-obs_clip)`` in, the mean clipped to
    +-``action_clip`` out. ``layout``: the observation layout it was trained with (default the
    G1 with a history of 4)."""

    def __init__(self, kind: str, params: Mapping[str, Any], normalizer: Any = None, gate_tau: float = 1.0,
                 name: str = "jax", obs_clip: float = OBS_CLIP, action_clip: float = ACTION_CLIP,
                 layout: ObsLayout = LAYOUT):
        ap = actor_params_of(params)
        self.kind = kind or kind_of(ap)
        self.obs_clip, self.action_clip = float(obs_clip), float(action_clip)
        self.layout = layout
        nets = N.make_networks(self.kind, gate_tau=gate_tau, layout=layout,
                               reference_skip=N.has_reference_skip(ap),  # its params come with it
                               # any lead > 0 builds the velocity term; its value comes with the params
                               reference_skip_lead=float(N.has_reference_skip_lead(ap)))
        mean, std = normalizer_mean_std(normalizer, layout)
        mean, std = jnp.asarray(mean), jnp.asarray(std)
        actor = {"actor": ap}
        oc, ac = self.obs_clip, self.action_clip

        @jax.jit
        def apply(obs):
            m, _, aux = nets.actor_apply(actor, jnp.clip((obs - mean) / std, -oc, oc))
            return jnp.clip(m, -ac, ac), aux.get("gate_weights", jnp.zeros(obs.shape[:-1] + (0,)))

        self._apply = apply
        self.name = name

    def __call__(self, obs: np.ndarray):
        m, g = self._apply(jnp.asarray(obs, jnp.float32))
        return np.asarray(m), (np.asarray(g) if self.kind == "moe" else None)


class ZeroPolicy:
    """Always action 0: PD holding the default pose (a reference baseline, used by tests)."""

    kind = "zero"
    name = "zero"

    def __init__(self, robot=None):
        self.num_joints = (robot or ROBOT).num_joints

    def __call__(self, obs: np.ndarray):
        return np.zeros((len(obs), self.num_joints), np.float32), None


def _is_checkpoint_dir(p: Path) -> bool:
    return p.is_dir() and ((p / "checkpoints").is_dir() or p.name.startswith("ckpt_"))


def resolve_policy(spec: str | os.PathLike) -> tuple[str, str]:
    """``(form, spec)`` of a ``--policy`` argument, without loading it.

    * ``zero``, ``random-moe[:SEED]``, ``random-mlp[:SEED]`` -> ``("builtin", spec)``;
    * an ``.onnx`` file -> ``("onnx", path)``;
    * a training run folder (it has ``checkpoints/``) or a checkpoint dir (``ckpt_<it>``) ->
      ``("checkpoint", path)`` (read by ``checkpoint.load_checkpoint_params``);
    * a policy folder, any other folder with exactly one ``*.onnx`` file in it (e.g.
      ``policies/moe_lafan/`` with ``policy.onnx`` + ``policy.json``) -> ``("onnx", that file)``.

    Anything else is a ``PolicyFileError`` (missing path, a file that is not ``.onnx``, a folder
    with no or several ``.onnx`` files and no ``checkpoints/``)."""
    s = str(spec)
    if s == "zero" or s.startswith("random-"):
        return "builtin", s
    p = Path(s)
    if not p.exists():
        raise PolicyFileError(f"{p}: no such policy (expected an .onnx file, a policy folder, a run dir or a "
                              "checkpoint)")
    if p.is_file():
        if p.suffix.lower() != ".onnx":
            raise PolicyFileError(f"{p}: not an .onnx file (a policy is an .onnx file, a policy folder, a run dir "
                                  "or a checkpoint)")
        return "onnx", str(p)
    if _is_checkpoint_dir(p):
        return "checkpoint", str(p)
    found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() == ".onnx")
    if len(found) == 1:
        return "onnx", str(found[0])
    if not found:
        raise PolicyFileError(f"{p}: a folder with no .onnx file and no checkpoints/ (expected a policy folder "
                              "with one policy.onnx, or a training run folder)")
    raise PolicyFileError(f"{p}: {len(found)} .onnx files ({', '.join(q.name for q in found)}); pass the one to "
                          "evaluate")


def load_policy(path: str | os.PathLike):
    """A policy from an ``.onnx`` file, a policy folder, a training run dir / checkpoint, or a
    test spec (see :func:`resolve_policy`).

    * ``*.onnx`` -> :class:`OnnxPolicy` (checked; the graph as it is);
    * a run dir or checkpoint -> ``stablemimic_jax.runs.checkpoint.load_checkpoint_params(path)``
      (``(kind, params, normalizer_params[, gate_tau])``) -> :class:`JaxPolicy` with the clips of
      the checkpoint's config (``export.deploy_clips``: ``ppo.obs_clip``, ``env.action_clip``,
      defaults 10 / 5 for configs without them);
    * ``zero`` -> :class:`ZeroPolicy`; ``random-moe`` / ``random-mlp`` (``random-moe:SEED``) ->
      a randomly initialized actor with an identity normalizer and the default clips.

    The policy's ``layout`` is the one it was trained with: an ONNX file's from its metadata /
    graph, a checkpoint's from its config's ``env.history`` (``export.deploy_layout``).
    """
    form, spec = resolve_policy(path)
    if form == "builtin":
        if spec == "zero":
            return ZeroPolicy()
        kind, _, seed = spec[len("random-"):].partition(":")
        from stablemimic_jax.deploy.export import random_policy

        params, norm = random_policy(kind, int(seed or 0))
        return JaxPolicy(kind, params, norm, name=spec)
    p = Path(spec)
    if form == "onnx":
        return OnnxPolicy(p)
    from stablemimic_jax.runs.checkpoint import load_checkpoint_params, resume_config  # checkpoint I/O, not the trainer

    out = load_checkpoint_params(p)
    kind, params, norm = out[:3]
    tau = float(out[3]) if len(out) > 3 else 1.0
    cfg = resume_config(p)  # the clips and the observation history it trained with
    obs_clip, action_clip = deploy_clips(cfg)
    return JaxPolicy(kind, params, norm, gate_tau=tau, name=f"checkpoint:{p.name}", obs_clip=obs_clip,
                     action_clip=action_clip, layout=deploy_layout(cfg))


def policy_layout(policy, default: ObsLayout | None = None) -> ObsLayout:
    """The observation layout ``policy`` takes (its ``layout``; ``default``, else the G1 with a
    history of 4, for a policy object without one)."""
    return getattr(policy, "layout", None) or default or LAYOUT


def describe_policy(policy) -> dict:
    """What a summary should record about the deployed policy (kind, file, clips, observation)."""
    lay = policy_layout(policy)
    return {"name": getattr(policy, "name", None), "kind": getattr(policy, "kind", None),
            "file": getattr(policy, "path", None), "metadata": getattr(policy, "metadata_path", None),
            "obs_clip": getattr(policy, "obs_clip", None), "action_clip": getattr(policy, "action_clip", None),
            "obs_history": lay.history, "obs_size": lay.actor_size}
