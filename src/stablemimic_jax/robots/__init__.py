"""The robot description: `RobotSpec` (spec.py), the G1's spec (g1.py), and the robots by name.

Everything robot-specific outside this package comes from a `RobotSpec`: the env, the motion
pipeline, the evaluator and checkpoint I/O take one (default `get_robot()`, the G1), and a run's
config names its robot (``env.robot``), so a checkpoint is read back with its own robot's sizes.
A new robot: a spec + its MJCF, then `register(spec)`.
"""

from __future__ import annotations

from stablemimic_jax.robots.spec import RobotSpec

DEFAULT_ROBOT = "g1_29dof"  # = g1.SPEC.name; the robot of configs written before ``env.robot`` existed
_REGISTRY: dict[str, RobotSpec] = {}


def register(spec: RobotSpec) -> RobotSpec:
    """Make ``spec`` known by its name (``env.robot`` of a config)."""
    _REGISTRY[spec.name] = spec
    return spec


def get_robot(name: str = DEFAULT_ROBOT) -> RobotSpec:
    """The spec registered as ``name`` (the G1 is always known)."""
    if name == DEFAULT_ROBOT and name not in _REGISTRY:
        from stablemimic_jax.robots import g1

        register(g1.SPEC)
    if name not in _REGISTRY:
        raise ValueError(f"unknown robot {name!r}; known: {', '.join(sorted(_REGISTRY) or [DEFAULT_ROBOT])}")
    return _REGISTRY[name]
