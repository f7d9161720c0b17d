"""`ObsLayout`: the observation as one table of named blocks; every size, slice and noise scale
derives from it (env, networks, export metadata, the evaluator's frame, the dry-run printout).

A history *frame* is the blocks with ``history=True``, in table order, grouped
``[command | getup | proprio]``; the actor observation is ``history`` frames, oldest first. The
actor sees a frame with its ``actor=False`` blocks (the hidden get-up reference) zeroed and its
``noise`` blocks corrupted (``NoiseConfig.<noise>``, uniform); the gate sees the ``gate=True``
blocks of every frame (the proprio); the critic sees the clean frames with every block filled,
then the ``history=False`` blocks (privileged extras).

Each block names its producer (``Block.produce``, a function of `features`): the frame and the
critic extras are built from the table (`ObsLayout.frame_from`, `ObsLayout.critic_extras_from`),
so a block's place and its content cannot drift apart.

For the G1 (29 joints, 14 key bodies, 17 collision geoms) with a history of 4:
frame 221 = command 64 + get-up 64 + proprio 93; actor 884, gate 372, critic 1428.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import cached_property

import numpy as np

from stablemimic_jax.envs import features as F
from stablemimic_jax.envs.regimes import REGIME_NAMES
from stablemimic_jax.robots.spec import RobotSpec

GROUP_NOTES = {
    "command": "the live command (reference) in the robot's frame",
    "getup": "get-up slots: always zero for the actor (filled for the critic)",
    "proprio": "the robot's own state",
}
CRITIC_HISTORY = "history_with_getup"  # name of the critic's first block (its history frames)
KEY_BODY_FEATURES = 36  # per key body: robot pos 3, ori 6D, lin vel 3, ang vel 3 | cmd pos 3, ori 6D, lin vel 3 | get-up pos 3, ori 6D
RANDOMIZATION_FEATURES = 6  # friction, mean kp scale, mean kd scale, torso COM 3
# base lin vel 3, root height 1, command anchor pos 3, get-up anchor pos 3, regime one-hot,
# transition alpha 1, recovery error timer 1, get-up phase 1, command phase 1
REGIME_AND_TIMER_FEATURES = 3 + 1 + 3 + 3 + len(REGIME_NAMES) + 4


@dataclasses.dataclass(frozen=True)
class Block:
    name: str
    size: int
    group: str                  # "command" / "getup" / "proprio" (frame blocks) or "critic"
    produce: Callable           # fills the block from the observation inputs (`features` producers)
    noise: str | None = None    # NoiseConfig field with the uniform noise half-width (actor only)
    actor: bool = True          # filled in the actor's frame (False: zeros there)
    gate: bool = False          # part of the gate input
    history: bool = True        # part of each history frame (False: a critic-only extra)
    label: str = ""             # short text for the dry-run printout
    unit: str | None = None
    note: str | None = None


@dataclasses.dataclass(frozen=True)
class ObsLayout:
    blocks: tuple[Block, ...]
    history: int
    num_actions: int

    def __post_init__(self):
        if self.history < 1:
            raise ValueError(f"observation history must be >= 1, got {self.history}")
        names = [b.name for b in self.blocks]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate observation block names: {names}")
        missing = [b.name for b in self.blocks if not callable(b.produce)]
        if missing:
            raise ValueError(f"observation blocks without a producer: {missing}")

    # ------------------------------------------------------------------ frame
    @cached_property
    def frame_blocks(self) -> tuple[Block, ...]:
        return tuple(b for b in self.blocks if b.history)

    @cached_property
    def critic_extra_blocks(self) -> tuple[Block, ...]:
        return tuple(b for b in self.blocks if not b.history)

    @cached_property
    def frame_size(self) -> int:
        return sum(b.size for b in self.frame_blocks)

    @cached_property
    def groups(self) -> tuple[str, ...]:
        out: list[str] = []
        for b in self.frame_blocks:
            if b.group not in out:
                out.append(b.group)
        return tuple(out)

    def group_size(self, group: str) -> int:
        return sum(b.size for b in self.frame_blocks if b.group == group)

    def group_slice(self, group: str) -> slice:
        idx = [i for i, g in enumerate(self._frame_owner) if g.group == group]
        return slice(idx[0], idx[-1] + 1)

    @cached_property
    def _frame_owner(self) -> tuple[Block, ...]:
        return tuple(b for b in self.frame_blocks for _ in range(b.size))

    def frame_slice(self, name: str) -> slice:
        start = 0
        for b in self.frame_blocks:
            if b.name == name:
                return slice(start, start + b.size)
            start += b.size
        raise KeyError(f"no frame block {name!r}")

    def frame_from(self, inputs: dict, actor: bool = False):
        """One frame, each block filled by its producer from ``inputs`` (see `features`);
        ``actor=True``: the actor's hidden blocks are zeros (not produced)."""
        import jax.numpy as jnp

        return jnp.concatenate([jnp.zeros(b.size) if actor and not b.actor else _produce(b, inputs)
                                for b in self.frame_blocks])

    def critic_extras_from(self, inputs: dict):
        """The critic's privileged extras (the ``history=False`` blocks, table order)."""
        import jax.numpy as jnp

        return jnp.concatenate([_produce(b, inputs) for b in self.critic_extra_blocks])

    def noise_scale(self, noise_cfg) -> np.ndarray:
        """(frame_size,) uniform-noise half-widths of the actor frame (0 where no noise)."""
        return np.concatenate([np.full(b.size, getattr(noise_cfg, b.noise) if b.noise else 0.0, np.float32)
                               for b in self.frame_blocks]).astype(np.float32)

    @cached_property
    def actor_mask(self) -> np.ndarray:
        """(frame_size,) 1 where the actor's frame is filled, 0 for hidden blocks."""
        return np.concatenate([np.full(b.size, float(b.actor), np.float32) for b in self.frame_blocks])

    # ------------------------------------------------------------------ actor / gate / critic
    @cached_property
    def actor_size(self) -> int:
        return self.history * self.frame_size

    @cached_property
    def gate_frame_indices(self) -> np.ndarray:
        """Indices of the gate inputs inside one frame."""
        return np.array([i for i, b in enumerate(self._frame_owner) if b.gate], np.int64)

    @cached_property
    def gate_frame_size(self) -> int:
        return len(self.gate_frame_indices)

    @cached_property
    def gate_size(self) -> int:
        return self.history * self.gate_frame_size

    @cached_property
    def gate_indices(self) -> np.ndarray:
        """Indices of the gate inputs in the flattened actor observation (oldest frame first)."""
        return np.concatenate([f * self.frame_size + self.gate_frame_indices for f in range(self.history)]
                              ).astype(np.int64)

    @cached_property
    def critic_layout(self) -> tuple[tuple[str, int], ...]:
        """(name, size) of the critic's parts in order: its history frames, then the extras."""
        return ((CRITIC_HISTORY, self.actor_size),) + tuple((b.name, b.size) for b in self.critic_extra_blocks)

    @cached_property
    def critic_size(self) -> int:
        return sum(n for _, n in self.critic_layout)

    def critic_size_of(self, name: str) -> int:
        return dict(self.critic_layout)[name]

    # ------------------------------------------------------------------ text / metadata
    def describe(self) -> str:
        """The dry-run printout of the three observations."""
        lines = [f"actor obs {self.actor_size} = {self.history} history frames (oldest first) x {self.frame_size}:"]
        for g in self.groups:
            s = self.group_slice(g)
            parts = ", ".join(f"{b.label or b.name} {b.size}" for b in self.frame_blocks if b.group == g)
            hidden = not any(b.actor for b in self.frame_blocks if b.group == g)
            lines.append(f"  [{s.start:>3}:{s.stop:>3})  {g} {s.stop - s.start}: "
                         + (GROUP_NOTES["getup"] if hidden else parts))
        gate_groups = sorted({b.group for b in self.frame_blocks if b.gate})
        lines.append(f"gate obs {self.gate_size} = the {'+'.join(gate_groups)} {self.gate_frame_size} of each of the "
                     f"{self.history} frames")
        lines.append(f"critic obs {self.critic_size}:")
        start = 0
        for name, n in self.critic_layout:
            lines.append(f"  [{start:>4}:{start + n:>4})  {name} {n}")
            start += n
        return "\n".join(lines)

    def frame_metadata(self) -> list[dict]:
        """The actor frame as ``policy.json`` describes it: groups with their parts."""
        out = []
        for g in self.groups:
            blocks = [b for b in self.frame_blocks if b.group == g]
            if not any(b.actor for b in blocks):
                parts = [{"name": "zeros", "size": self.group_size(g), "note": "always zero at deployment"}]
            else:
                parts = [{"name": b.name, "size": b.size, **({"unit": b.unit} if b.unit else {}),
                          **({"note": b.note} if b.note else {})} for b in blocks]
            out.append({"name": g, "size": self.group_size(g), "parts": parts})
        return out


def _produce(b: Block, inputs: dict):
    out = b.produce(inputs)
    if out.shape != (b.size,):
        raise ValueError(f"observation block {b.name!r}: its producer gave shape {out.shape}, the layout says ({b.size},)")
    return out


def _reference_blocks(prefix: str, group: str, j: int, actor: bool, ori_noise: str | None) -> tuple[Block, ...]:
    return (
        Block(f"{prefix}joint_pos", j, group, F.RefFeature(group, "joint_pos"), actor=actor, label="ref joint pos",
              unit="rad"),
        Block(f"{prefix}joint_vel", j, group, F.RefFeature(group, "joint_vel"), actor=actor, label="ref joint vel",
              unit="rad/s"),
        Block(f"{prefix}anchor_ori_6d_in_robot_anchor_frame", 6, group, F.RefFeature(group, "anchor_ori_6d"),
              noise=ori_noise, actor=actor, label="ref anchor orientation (6D)",
              note="first two columns of R(q_robot_torso^-1 q_ref_torso), row-major"),
    )


def make_layout(robot: RobotSpec | None = None, history: int = 4) -> ObsLayout:
    """The StableMimic observation table for ``robot`` (default the G1) and a history length."""
    if robot is None:
        from stablemimic_jax.robots import get_robot

        robot = get_robot()
    j, k, g = robot.num_joints, robot.num_key_bodies, robot.num_collision_geoms
    blocks = (
        *_reference_blocks("ref_", "command", j, True, "anchor_ori"),
        *_reference_blocks("getup_", "getup", j, False, None),
        Block("base_ang_vel_body", 3, "proprio", F.base_ang_vel, noise="ang_vel", gate=True, label="base ang vel",
              unit="rad/s", note="pelvis frame (qvel[3:6])"),
        Block("projected_gravity", 3, "proprio", F.projected_gravity, noise="gravity", gate=True,
              label="projected gravity", note="world (0,0,-1) in the pelvis frame"),
        Block("joint_pos_minus_default", j, "proprio", F.joint_pos_rel, noise="joint_pos", gate=True,
              label="joint pos", unit="rad"),
        Block("joint_vel", j, "proprio", F.joint_vel, noise="joint_vel", gate=True, label="joint vel", unit="rad/s"),
        Block("last_action", j, "proprio", F.last_action, gate=True, label="last action",
              note="previous raw action (policy output)"),
        # critic-only extras (privileged, uncorrupted)
        Block("key_bodies", k * KEY_BODY_FEATURES, "critic", F.key_bodies, actor=False, history=False),
        Block("floor_contact", g, "critic", F.floor_contact, actor=False, history=False,
              note="each robot collision geom within 1 cm of the floor"),
        Block("randomization", RANDOMIZATION_FEATURES, "critic", F.randomization, actor=False, history=False),
        Block("regime_and_timers", REGIME_AND_TIMER_FEATURES, "critic", F.regime_and_timers, actor=False,
              history=False),
    )
    return ObsLayout(blocks, history, j)


LAYOUT = make_layout()  # the G1 with a history of 4: 884 / 372 / 1428
