"""What both saved forms of a run (``runs.checkpoint``, ``runs.artifact``) share: the errors,
one-line reasons, atomic text writes, the finiteness check of a training state, and the
deployable part (actor params, normalizer) read leaf by leaf from a config's network shapes."""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp

from stablemimic_jax.learning.state import all_finite

# Fields whose float leaves must be finite before anything is saved.
# (the world-model learner's state adds the online actor, the model and its statistics)
FINITE_FIELDS = ("params", "opt_state", "normalizer", "sampler", "lr", "actor", "model", "model_stats")


class NonFiniteStateError(ValueError):
    """The training state holds NaN/Inf; it is never written."""


class CheckpointError(ValueError):
    """A checkpoint or artifact that cannot be read (the message names the file)."""


class StructureError(CheckpointError):
    """The saved leaf layout differs from this trainer's TrainingState."""


def short_reason(e: BaseException, limit: int = 240) -> str:
    """One line from an exception chain: the innermost cause's first line (tensorstore errors
    carry a page-long spec after the useful part)."""
    x = e
    while x.__cause__ is not None or (x.__context__ is not None and not x.__suppress_context__):
        x = x.__cause__ or x.__context__
    text = (str(x) or type(x).__name__).strip().splitlines()[0].split(" See full TensorStore details")[0]
    text = f"{type(x).__name__}: {text}" if type(x).__name__ not in ("Exception", "ValueError") else text
    return text if len(text) <= limit else text[:limit - 3] + "..."


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``path`` through a hidden tmp file + os.replace; errors name ``path`` itself."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(3)}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        if e.errno is None:
            raise OSError(f"cannot write {path}: {e}") from None
        raise type(e)(e.errno, f"cannot write {path}: {e.strerror or e}") from None


# ====================================================================== finiteness
@jax.jit
def _finite_flags(groups: dict) -> dict:
    return {k: all_finite(v) for k, v in groups.items()}


def nonfinite_fields(ts) -> list[str]:
    """Names of the TrainingState fields (of ``FINITE_FIELDS``) holding a NaN/Inf; one jitted
    all-finite reduction per field, one small device->host transfer."""
    groups = {k: getattr(ts, k) for k in FINITE_FIELDS if hasattr(ts, k)}
    flags = jax.device_get(_finite_flags(groups))
    return [k for k in groups if not bool(flags[k])]


def check_finite(ts, what: str) -> None:
    bad = nonfinite_fields(ts)
    if bad:
        raise NonFiniteStateError(f"{what}: the training state at iteration {int(jax.device_get(ts.iteration))} "
                                  f"has non-finite values in {', '.join(bad)}; not saved")


ACTORS = ("ema", "online")


def check_actor(actor: str) -> None:
    """ValueError unless ``actor`` names one of a run's actors (``ACTORS``)."""
    if actor not in ACTORS:
        raise ValueError(f"actor {actor!r}: expected one of {', '.join(ACTORS)}")


def deployable_from_lookup(cfg, lookup: Callable[[str], Any], where: Path, actor: str = "ema"):
    """``(actor kind, params, normalizer, gate tau)`` of a config, each leaf read by its path
    (``.params['actor']...``) through ``lookup``; a missing or mis-shaped leaf: StructureError.
    Shared by the checkpoint and the artifact (``artifact.deployable_from_artifact``) readers.
    ``actor``: "ema" (``params['actor']``: PPO's one actor, the world-model learner's EMA, the one
    evaluated and exported) or "online" (the world-model learner's online actor, ``.actor``, the one
    that collected and was updated; its EMA can differ from it, see the README's fifth GPU stretch)."""
    check_actor(actor)
    if actor == "online":
        if getattr(cfg, "learner", "ppo") != "wm":
            raise StructureError(f"{where}: a {getattr(cfg, 'learner', 'ppo')} run has one actor; "
                                 "the online actor is the world-model learner's (--learner wm)")
        inner = lookup
        ema_prefix = ".params['actor']"
        lookup = lambda key: inner(".actor" + key[len(ema_prefix):] if key.startswith(ema_prefix) else key)  # noqa: E731
    out = {}
    for field_name, tree in _deployable_shapes(cfg).items():
        flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
        leaves = []
        for kp, x in flat:
            key = f".{field_name}{jax.tree_util.keystr(kp)}"
            a = lookup(key)
            if a is None or tuple(a.shape) != tuple(x.shape):
                raise StructureError(f"{where}: {key} is missing or has shape "
                                     f"{None if a is None else tuple(a.shape)}, expected {tuple(x.shape)}")
            leaves.append(jnp.asarray(a, x.dtype))
        out[field_name] = jax.tree.unflatten(treedef, leaves)
    return cfg.actor, out["params"], out["normalizer"], cfg.ppo.gate_tau


def _deployable_shapes(cfg) -> dict:
    from stablemimic_jax.learning import networks as N
    from stablemimic_jax.envs import obs as O

    from stablemimic_jax.robots import get_robot

    robot = get_robot(cfg.env.robot)
    layout = O.make_layout(robot, history=cfg.env.history)
    nets = N.make_networks(cfg.actor, gate_tau=cfg.ppo.gate_tau, init_std=cfg.ppo.init_std, layout=layout,
                           reference_skip=cfg.ppo.reference_skip, robot=robot,
                           reference_skip_lead=cfg.ppo.reference_skip_lead)
    return {"params": jax.eval_shape(nets.init, jax.random.PRNGKey(0)),
            "normalizer": jax.eval_shape(lambda: N.init_normalizer_params(
                std_eps=cfg.ppo.normalizer_std_eps, layout=layout))}
