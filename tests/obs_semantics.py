"""What each observation block must hold, written out independently of the producers in
`features` (the tests compare the layout-built frame with it, block by block, by name)."""

from __future__ import annotations

import numpy as np


def _mat(q):
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def expected_frame_blocks(inputs: dict) -> dict[str, np.ndarray]:
    """Block name -> the vector the block must hold, from the producers' inputs."""
    view, a = inputs["view"], inputs["anchor"]
    r_robot = _mat(np.asarray(view["quat"][a]))
    out = {}
    for prefix, src in (("ref_", "command"), ("getup_", "getup")):
        if src not in inputs:
            continue
        ref = inputs[src]
        rel = r_robot.T @ _mat(np.asarray(ref["quat"][a]))
        out[f"{prefix}joint_pos"] = np.asarray(ref["joint_pos"])
        out[f"{prefix}joint_vel"] = np.asarray(ref["joint_vel"])
        out[f"{prefix}anchor_ori_6d_in_robot_anchor_frame"] = rel[:, :2].reshape(6)
    out["base_ang_vel_body"] = np.asarray(view["root_ang_vel_b"])
    out["projected_gravity"] = _mat(np.asarray(view["root_quat"])).T @ np.array([0.0, 0.0, -1.0])
    out["joint_pos_minus_default"] = np.asarray(view["joint_pos"]) - np.asarray(inputs["default_joint_pos"])
    out["joint_vel"] = np.asarray(view["joint_vel"])
    out["last_action"] = np.asarray(inputs["last_action"])
    return out


def check_frame(layout, frame, inputs: dict, actor: bool = False) -> None:
    """AssertionError naming the first block whose slice of ``frame`` is not what its name says
    (``actor``: hidden blocks must be zeros)."""
    want = expected_frame_blocks(inputs)
    frame = np.asarray(frame)
    assert frame.shape == (layout.frame_size,), frame.shape
    for b in layout.frame_blocks:
        got = frame[layout.frame_slice(b.name)]
        exp = np.zeros(b.size) if actor and not b.actor else want[b.name]
        assert np.allclose(got, exp, atol=2e-5, rtol=1e-5), f"block {b.name}: {got[:4]} ... != {exp[:4]} ..."
