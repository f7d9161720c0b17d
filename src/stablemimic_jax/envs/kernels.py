"""The successor-state Gaussian kernel K of the paper: error families, kernel, pose similarity.

Each of the six error families compares the robot's key bodies (a `features.robot_view`) with a
reference frame; the kernel is

  K = sum_i w_i exp(-e_i / sigma_i^2)      (weights and sigmas in `config.KernelConfig`)

Body positions and orientations are compared in relative reference frames: the reference key
bodies are moved to the robot's anchor (xy, yaw) with the reference height, so a horizontally
offset or yawed reference is tracked in the robot's own frame. The recovery kernel
(`height_only`) keeps only the root height for the root position, so a horizontally translated
get-up is equally valid. The pose similarity is the weighted mean of the four pose families only
(velocities left out), in [0, 1]: the recovery target error and terminal similarity of the env
(``env.regime.recovery_similarity="posture"`` leaves out the body orientations too).

Pure functions of jnp arrays, shared by the env (`env.G1Env`), the plain-MuJoCo evaluator and
the renderer.
"""

from __future__ import annotations

import jax.numpy as jnp

from stablemimic_jax import math as M
from stablemimic_jax.config import KernelConfig

# The six error families, in the order of `config.KernelConfig` and of the env's `info["k_<name>"]`.
KERNEL_TERMS = ("root_pos", "root_ori", "body_pos", "body_ori", "body_lin_vel", "body_ang_vel")


def relative_ref_positions(view: dict, ref: dict, anchor: int):
    """Reference key bodies moved to the robot's anchor (xy, yaw) with the reference height."""
    d_yaw = M.yaw_quat(M.quat_mul(view["quat"][anchor], M.quat_conj(ref["quat"][anchor])))
    base = jnp.concatenate([view["pos"][anchor, :2], ref["pos"][anchor, 2:3]])
    return base + M.quat_rotate(d_yaw[None], ref["pos"] - ref["pos"][anchor])


def relative_ref_quats(view: dict, ref: dict, anchor: int):
    d_yaw = M.yaw_quat(M.quat_mul(view["quat"][anchor], M.quat_conj(ref["quat"][anchor])))
    return M.quat_mul(d_yaw[None], ref["quat"])


def kernel_errors(view: dict, ref: dict, anchor: int, height_only: bool) -> dict:
    """The six error families (squared; body families averaged over the key bodies)."""
    dp = ref["pos"][anchor] - view["pos"][anchor]
    root_pos = jnp.square(dp[2]) if height_only else jnp.sum(jnp.square(dp))
    root_ori = jnp.square(M.quat_error_angle(ref["quat"][anchor], view["quat"][anchor]))
    body_pos = jnp.mean(jnp.sum(jnp.square(relative_ref_positions(view, ref, anchor) - view["pos"]), -1))
    body_ori = jnp.mean(jnp.square(M.quat_error_angle(relative_ref_quats(view, ref, anchor), view["quat"])))
    lin = jnp.mean(jnp.sum(jnp.square(ref["lin_vel"] - view["lin_vel"]), -1))
    ang = jnp.mean(jnp.sum(jnp.square(ref["ang_vel"] - view["ang_vel"]), -1))
    return dict(root_pos=root_pos, root_ori=root_ori, body_pos=body_pos, body_ori=body_ori,
                body_lin_vel=lin, body_ang_vel=ang)


def kernel_from_errors(err: dict, kc: KernelConfig):
    """K = sum_i w_i exp(-e_i / sigma_i^2); returns K and the per-family exp terms."""
    terms = {n: jnp.exp(-err[n] / getattr(kc, f"sigma_{n}") ** 2) for n in KERNEL_TERMS}
    k = sum(getattr(kc, f"w_{n}") * terms[n] for n in KERNEL_TERMS)
    return k, terms


POSE_TERMS = ("root_pos", "root_ori", "body_pos", "body_ori")
# The pose families each reading of the recovery similarity averages (`config.RegimeConfig.
# recovery_similarity`): "pose" the four (the paper's pose similarity, literal), "posture" all
# but the 14 key bodies' orientations. A robot standing in the G1's default pose scores a median
# 0.66 "pose" against the last frame of the 87 LAFAN1 get-up segments (5 of 87 reach the terminal
# 0.75; the body orientations' term alone is 0.12: the subject's hands and feet), 0.93 "posture"
# (`docs/cpu_dance64/getup_reach.py`).
SIMILARITY_FAMILIES = {"pose": POSE_TERMS, "posture": ("root_pos", "root_ori", "body_pos")}


def pose_similarity(terms: dict, kc: KernelConfig, families: tuple[str, ...] = POSE_TERMS):
    """Weighted mean of the pose families' kernel terms, in [0, 1] (velocities left out);
    ``families``: a subset of `POSE_TERMS` (`SIMILARITY_FAMILIES`)."""
    total = sum(getattr(kc, f"w_{n}") for n in families)
    return sum(getattr(kc, f"w_{n}") * terms[n] for n in families) / total


def tracking_kernel(view: dict, ref: dict, kc: KernelConfig, anchor: int, height_only: bool):
    """Gaussian-kernel similarity to a reference. `height_only`: the recovery kernel (root height
    only for position, so a horizontally translated get-up is equally valid)."""
    return kernel_from_errors(kernel_errors(view, ref, anchor, height_only), kc)
