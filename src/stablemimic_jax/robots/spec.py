"""`RobotSpec`: everything the env, the evaluator, export and render need to know about one robot.

A spec is plain data: joint order, the key bodies (rewards, critic features, metrics), the anchor
/ root / end-effector / feet bodies, the actuation (kp, kd, action scale, effort, armature), the
default pose, the stand height, the control and physics rates and where the MJCF comes from.
Observation sizes follow from it (`obs.make_layout(spec, history)`); nothing else in the package
writes a robot size. Adding a robot = a spec (like `g1.SPEC`) + its MJCF.

The MJCF is a scene (robot + a geom named ``floor``). ``scene_xml`` returns its path (resolved
when called, so an environment variable can redirect it); ``model_fn``, when given, builds the
`mujoco.MjModel` instead (e.g. an `mujoco.MjSpec` edit of another robot, see the tests).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np

FLOOR_GEOM = "floor"


@dataclasses.dataclass(frozen=True, eq=False)
class RobotSpec:
    name: str
    joint_names: tuple[str, ...]          # actuated joints, = MJCF joint order after the free joint
    key_bodies: tuple[str, ...]           # rewards, critic features, evaluation metrics
    anchor_body: str                      # the body commands are expressed relative to (torso)
    root_body: str                        # the floating base (pelvis)
    end_effectors: tuple[str, ...]        # tracking termination on their heights
    feet: tuple[str, ...]                 # the end effectors that are feet (the rest are hands)
    default_joint_pos: np.ndarray         # (J,) rad
    kp: np.ndarray                        # (J,)
    kd: np.ndarray                        # (J,)
    action_scale: np.ndarray              # (J,) joint target = default + scale * action
    effort_limit: np.ndarray              # (J,) N m
    armature: np.ndarray                  # (J,) kg m^2
    stand_height: float                   # root height of the default pose, soles on the floor
    control_dt: float                     # policy period (s)
    sim_dt: float                         # physics timestep (s), = the MJCF's opt.timestep
    n_substeps: int                       # physics steps per control step
    num_collision_geoms: int              # robot collision geoms (all geoms but the floor)
    scene_xml: Callable[[], Path]         # path of the scene MJCF (robot + floor)
    model_fn: Callable[[], mujoco.MjModel] | None = None  # builds the model instead of scene_xml
    floor_geom: str = FLOOR_GEOM

    def __post_init__(self):
        j = len(self.joint_names)
        for f in ("default_joint_pos", "kp", "kd", "action_scale", "effort_limit", "armature"):
            a = np.asarray(getattr(self, f), np.float32)
            if a.shape != (j,):
                raise ValueError(f"RobotSpec {self.name}: {f} has shape {a.shape}, expected ({j},)")
            object.__setattr__(self, f, a)
        missing = [b for b in (self.anchor_body, self.root_body, *self.end_effectors) if b not in self.key_bodies]
        if missing:
            raise ValueError(f"RobotSpec {self.name}: bodies {missing} must be key bodies")
        if not set(self.feet) <= set(self.end_effectors):
            raise ValueError(f"RobotSpec {self.name}: feet {self.feet} must be end effectors")
        if abs(self.n_substeps * self.sim_dt - self.control_dt) > 1e-9:
            raise ValueError(f"RobotSpec {self.name}: {self.n_substeps} x {self.sim_dt} s != {self.control_dt} s")

    # ------------------------------------------------------------------ derived
    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_key_bodies(self) -> int:
        return len(self.key_bodies)

    @property
    def anchor_key(self) -> int:
        """Index of the anchor body among the key bodies."""
        return self.key_bodies.index(self.anchor_body)

    @property
    def root_key(self) -> int:
        return self.key_bodies.index(self.root_body)

    @property
    def ee_keys(self) -> np.ndarray:
        return np.array([self.key_bodies.index(n) for n in self.end_effectors])

    @property
    def hands(self) -> tuple[str, ...]:
        return tuple(e for e in self.end_effectors if e not in self.feet)

    @property
    def limbs(self) -> tuple[str, ...]:
        """Hands then feet (the evaluator's limb-speed columns)."""
        return self.hands + tuple(self.feet)

    @property
    def limb_keys(self) -> tuple[int, ...]:
        return tuple(self.key_bodies.index(n) for n in self.limbs)

    @property
    def control_hz(self) -> float:
        return 1.0 / self.control_dt

    def mj_model(self, explicit_pairs: bool = True) -> mujoco.MjModel:
        """The scene model (robot + floor). ``explicit_pairs=False``: without the MJCF's
        ``<contact><pair>`` entries (the G1's 9 self-collision pairs), a cheaper collision pass."""
        if explicit_pairs:
            return self.model_fn() if self.model_fn is not None else mujoco.MjModel.from_xml_path(str(self.scene_xml()))
        if self.model_fn is not None:
            raise ValueError(f"{self.name}: explicit_pairs=False rebuilds the scene from scene_xml, "
                             "but this robot's model comes from model_fn")
        spec = mujoco.MjSpec.from_file(str(self.scene_xml()))
        for pair in list(spec.pairs):
            spec.delete(pair)
        return spec.compile()

    def check_model(self, m: mujoco.MjModel) -> None:
        """ValueError unless ``m`` is this robot: joint order, bodies, timestep, geom count."""
        names = tuple(m.joint(i).name for i in range(1, m.njnt))
        if names != self.joint_names:
            raise ValueError(f"{self.name}: model joints {names} are not the spec's {self.joint_names}")
        if m.nu != self.num_joints:
            raise ValueError(f"{self.name}: model has {m.nu} actuators, the spec {self.num_joints} joints")
        for b in self.key_bodies:
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) < 0:
                raise ValueError(f"{self.name}: key body {b!r} not in the model")
        if abs(m.opt.timestep - self.sim_dt) > 1e-12:
            raise ValueError(f"{self.name}: model timestep {m.opt.timestep}, the spec's sim_dt {self.sim_dt}")
        n = count_collision_geoms(m, self.floor_geom)
        if n != self.num_collision_geoms:
            raise ValueError(f"{self.name}: model has {n} robot collision geoms, the spec {self.num_collision_geoms}")


def count_collision_geoms(m: mujoco.MjModel, floor: str = FLOOR_GEOM) -> int:
    """Robot collision geoms of a scene: every geom but the floor."""
    return m.ngeom - (1 if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, floor) >= 0 else 0)


def joint_subset(spec: RobotSpec, keep: tuple[str, ...], name: str | None = None) -> RobotSpec:
    """The same robot with only the joints ``keep`` actuated (the others removed from the MJCF with
    `mujoco.MjSpec`: their bodies are welded to the parent at the joint's zero angle)."""
    idx = [spec.joint_names.index(j) for j in keep]
    drop = [j for j in spec.joint_names if j not in keep]

    def model_fn():
        s = mujoco.MjSpec.from_file(str(spec.scene_xml()))
        for act in list(s.actuators):
            if act.target in drop:
                s.delete(act)
        for j in drop:
            s.delete(s.joint(j))
        for key in list(s.keys):  # keyframes have the old qpos size
            s.delete(key)
        return s.compile()

    pick = lambda a: np.asarray(a)[idx]
    return dataclasses.replace(
        spec, name=name or f"{spec.name}_{len(keep)}dof", joint_names=tuple(keep),
        default_joint_pos=pick(spec.default_joint_pos), kp=pick(spec.kp), kd=pick(spec.kd),
        action_scale=pick(spec.action_scale), effort_limit=pick(spec.effort_limit), armature=pick(spec.armature),
        model_fn=model_fn)
