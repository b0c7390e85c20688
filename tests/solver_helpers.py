"""Helpers for solver tests: sensor frames that put the body's segments exactly where a pose has them."""

from __future__ import annotations

import numpy as np

from avatar_server.calibration import SEGMENT_JOINT, Mount
from avatar_server.sensors import Role, SensorFrames
from avatar_server.skeleton import Skeleton, forward_kinematics
from avatar_server.transforms import matrix_from_quat, quat_from_matrix


def frames_from_segments(mounts: dict[Role, Mount], seg_rot: np.ndarray, seg_pos: np.ndarray,
                         dt: float = 1 / 60) -> SensorFrames:
    """Sensor frames (F) whose mounted segments have world rotations seg_rot (F, 4, 3, 3)
    and joint positions seg_pos (F, 4, 3), indexed by Role."""
    n = len(seg_pos)
    pos = np.zeros((n, 4, 3))
    ori = np.zeros((n, 4, 4))
    for r in Role:
        m = mounts[r]
        r_ws = seg_rot[:, r] @ matrix_from_quat(m.sensor_from_segment_wxyz).T
        pos[:, r] = seg_pos[:, r] - np.einsum("fij,j->fi", r_ws, m.segment_in_sensor_m)
        ori[:, r] = quat_from_matrix(r_ws)
    return SensorFrames(np.arange(n) * dt, pos, ori, np.ones((n, 4), dtype=bool))


def frames_from_pose(skel: Skeleton, mounts: dict[Role, Mount], local_rot: np.ndarray,
                     root_pos: np.ndarray) -> SensorFrames:
    """Sensor frames of a body in the given poses (F, J, 3, 3), (F, 3)."""
    world_rot, world_pos = forward_kinematics(skel, local_rot, root_pos)
    idx = [skel.index(SEGMENT_JOINT[r]) for r in Role]
    return frames_from_segments(mounts, world_rot[:, idx], world_pos[:, idx])


def rest_frames(skel: Skeleton, mounts: dict[Role, Mount], n: int = 1) -> SensorFrames:
    local = np.broadcast_to(np.eye(3), (n, skel.n_joints, 3, 3)).copy()
    return frames_from_pose(skel, mounts, local, np.tile(skel.offsets_m[0], (n, 1)))


def rotation_steps_deg(local_rot: np.ndarray) -> np.ndarray:
    """(F-1, J) angle in degrees each joint's local rotation turns between frames."""
    rel = np.swapaxes(local_rot[:-1], -1, -2) @ local_rot[1:]
    tr = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(tr))
