"""Mounting offsets between sensors and body segments, and calibration from a pose.

A sensor reports ``world_from_sensor``. It is strapped rigidly to a body segment
(head: skullbase joint frame; pelvis: humanoid_root; hands: the radiocarpal
(wrist) joint frame), so ``world_from_segment = world_from_sensor @ sensor_from_segment``
with a constant :class:`Mount` per sensor.

Segment frames follow the skeleton convention: identity orientation is the
H-Anim rest pose facing +Z. Calibration finds each mount from the user standing
in that rest pose (arms straight down, palms in, facing one way) for a moment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sensors import Role, SensorFrames
from .skeleton import BodyDimensions, Skeleton, build_skeleton
from .transforms import (
    matrix_from_quat,
    normalize,
    quat_from_matrix,
    quat_normalize,
)

SEGMENT_JOINT: dict[Role, str] = {
    Role.HEAD: "skullbase",
    Role.PELVIS: "humanoid_root",
    Role.LEFT_HAND: "l_radiocarpal",
    Role.RIGHT_HAND: "r_radiocarpal",
}
"""The joint whose frame each sensor's segment is."""


@dataclass(frozen=True)
class Mount:
    """Where a segment's joint frame sits relative to its sensor (``sensor_from_segment``).

    segment_in_sensor_m: (3,) position of the segment's joint in sensor coordinates, metres.
    sensor_from_segment_wxyz: (4,) rotation (w, x, y, z) of the segment frame in the sensor frame.
    """

    segment_in_sensor_m: np.ndarray
    sensor_from_segment_wxyz: np.ndarray

    @staticmethod
    def identity() -> Mount:
        return Mount(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))

    def to_dict(self) -> dict:
        return {
            "segment_in_sensor_m": [float(v) for v in self.segment_in_sensor_m],
            "sensor_from_segment_wxyz": [float(v) for v in self.sensor_from_segment_wxyz],
        }

    @classmethod
    def from_dict(cls, data: dict) -> Mount:
        p = np.asarray(data["segment_in_sensor_m"], dtype=float)
        q = np.asarray(data["sensor_from_segment_wxyz"], dtype=float)
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValueError("a mount needs a finite 3-vector and a finite (w, x, y, z) quaternion")
        return cls(p, quat_normalize(q))


# Typical sensor placement, segment frame coordinates (m): used when a user gives no
# mounts and as the starting point of calibration.
TYPICAL_SENSOR_IN_SEGMENT_M: dict[Role, np.ndarray] = {
    Role.HEAD: np.array([0.0, 0.08, 0.10]),  # HMD: in front of and above the skull base
    Role.PELVIS: np.array([0.0, 0.05, -0.12]),  # small of the back, behind the root
    Role.LEFT_HAND: np.array([0.025, -0.06, 0.0]),  # back of the hand (lateral at rest)
    Role.RIGHT_HAND: np.array([-0.025, -0.06, 0.0]),
}


def typical_mounts() -> dict[Role, Mount]:
    """Mounts for sensors worn as usual and aligned with their segments."""
    return {r: Mount(-TYPICAL_SENSOR_IN_SEGMENT_M[r], np.array([1.0, 0.0, 0.0, 0.0])) for r in Role}


def segment_frames(frames: SensorFrames, mounts: dict[Role, Mount]) -> tuple[np.ndarray, np.ndarray]:
    """World segment frames from sensor frames; mounts one per role, or one per role and
    avatar (:func:`stack_mounts`, for a batch of F avatars).

    Returns (world_from_segment rotations (F, 4, 3, 3), segment joint positions (F, 4, 3) m),
    indexed by :class:`Role`.
    """
    r_ws = matrix_from_quat(frames.orientation_wxyz)  # (F, 4, 3, 3)
    r_sg, p_sg = _mount_arrays(mounts)
    rot = r_ws @ r_sg
    if p_sg.ndim == 2:
        pos = frames.position_m + np.einsum("frij,rj->fri", r_ws, p_sg)
    else:  # one mount set per avatar (stack_mounts)
        pos = frames.position_m + np.einsum("frij,frj->fri", r_ws, p_sg)
    return rot, pos


def _mount_arrays(mounts: dict[Role, Mount]) -> tuple[np.ndarray, np.ndarray]:
    """sensor_from_segment rotations (4, 3, 3) and segment positions in the sensors (4, 3)
    of the mounts, by role ((B, 4, 3, 3) and (B, 4, 3) for stacked mounts); kept for the
    mounts last asked for (a solver asks with the same Mount objects every tick; a Mount's
    arrays are not changed in place)."""
    ms = tuple(mounts[r] for r in Role)
    key = tuple(map(id, ms))
    hit = _MOUNT_CACHE.get(key)
    if hit is None or any(a is not b for a, b in zip(hit[0], ms, strict=True)):
        if len(_MOUNT_CACHE) >= 32:
            _MOUNT_CACHE.clear()
        # (4, ...) by role; with one mount set per avatar (B, 4, ...), avatars first
        axis = np.ndim(ms[0].sensor_from_segment_wxyz) - 1
        hit = (ms, matrix_from_quat(np.stack([m.sensor_from_segment_wxyz for m in ms], axis=axis)),
               np.stack([np.asarray(m.segment_in_sensor_m, dtype=float) for m in ms], axis=axis))
        _MOUNT_CACHE[key] = hit  # holds the mounts: their ids stay theirs while cached
    return hit[1], hit[2]


_MOUNT_CACHE: dict[tuple[int, ...], tuple[tuple[Mount, ...], np.ndarray, np.ndarray]] = {}


@dataclass(frozen=True)
class Calibration:
    """What a calibration pose gives: a skeleton for the user and the four mounts."""

    skeleton: Skeleton
    mounts: dict[Role, Mount]
    heading_rad: float
    """The user's heading during calibration (about +Y, 0 = facing +Z)."""


def calibrate_from_pose(
    frames: SensorFrames,
    dims: BodyDimensions | None = None,
    floor_y_m: float = 0.0,
) -> Calibration:
    """Mounts (and height, arm length) from the user standing in the rest pose.

    frames: a short stretch of samples in the calibration pose (averaged).
    dims: known body dimensions; height and arm length are measured from the pose
    when not given, the rest come from the H-Anim proportions.

    Assumptions, stated so a user can meet them: the user stands upright on the
    floor (``floor_y_m``), arms straight down at the sides, palms facing the thighs.
    The pelvis sensor's position relative to the root is the typical one
    (:data:`TYPICAL_SENSOR_IN_SEGMENT_M`); the other sensors' offsets are measured.
    """
    if len(frames) == 0 or not np.all(frames.valid):
        raise ValueError("calibration needs valid samples of all four sensors")
    pos = frames.position_m.mean(axis=0)  # (4, 3)
    # average orientation: normalized sum after aligning signs with the first sample
    q = frames.orientation_wxyz
    q = np.where(np.sum(q * q[:1], axis=-1, keepdims=True) < 0, -q, q)
    q_mean = quat_normalize(q.mean(axis=0))
    r_ws = matrix_from_quat(q_mean)

    # Heading: the figure's +X (its left) points from the right hand to the left hand.
    left = pos[Role.LEFT_HAND] - pos[Role.RIGHT_HAND]
    left[1] = 0.0
    left = normalize(left)
    fwd = np.cross(left, np.array([0.0, 1.0, 0.0]))  # x cross y = z
    heading = float(np.arctan2(fwd[0], fwd[2]))
    world_from_avatar = np.stack([left, np.array([0.0, 1.0, 0.0]), fwd], axis=1)

    dims = dims or BodyDimensions()
    head_sensor_h = pos[Role.HEAD, 1] - floor_y_m
    if dims.height is None:
        # skullbase height is the head sensor height less the typical HMD rise,
        # and the skull top is a head-length above it (H-Anim proportions).
        rise = TYPICAL_SENSOR_IN_SEGMENT_M[Role.HEAD][1]
        skull_base = head_sensor_h - rise
        skel0 = build_skeleton(dims)
        height = skel0.dims.height
        # Given segment lengths do not scale with the height, so the skull base is
        # not proportional to it: repeat the proportional step until it is in place.
        for _ in range(20):
            y0 = skel0.rest_positions_m[skel0.index("skullbase"), 1]
            if abs(y0 - skull_base) < 1e-5:
                break
            height *= skull_base / y0
            skel0 = build_skeleton(BodyDimensions(**{**dims.to_dict(), "height": float(height)}))
        dims = BodyDimensions(**{**dims.to_dict(), "height": float(height)})
    if dims.upper_arm is None and dims.forearm is None:
        skel0 = build_skeleton(dims)
        rest0 = skel0.rest_positions_m
        shoulder_y = rest0[skel0.index("l_shoulder"), 1] + floor_y_m
        hand_rise = -TYPICAL_SENSOR_IN_SEGMENT_M[Role.LEFT_HAND][1]
        wrist_y = 0.5 * (pos[Role.LEFT_HAND, 1] + pos[Role.RIGHT_HAND, 1]) + hand_rise
        arm = shoulder_y - wrist_y
        u0, l0 = skel0.dims.upper_arm, skel0.dims.forearm
        # The rest arm is not quite vertical: compare drops, which scale with the lengths.
        drop0 = rest0[skel0.index("l_shoulder"), 1] - rest0[skel0.index("l_radiocarpal"), 1]
        if 0.6 * drop0 < arm < 1.4 * drop0:
            k = arm / drop0
            dims = BodyDimensions(**{**dims.to_dict(), "upper_arm": u0 * k, "forearm": l0 * k})
    skel = build_skeleton(dims)

    # Place the rest skeleton: its root sits where the typical pelvis mount says.
    rest = skel.rest_positions_m
    root_world = pos[Role.PELVIS] - world_from_avatar @ TYPICAL_SENSOR_IN_SEGMENT_M[Role.PELVIS]
    root_world = root_world.copy()
    root_world[1] = rest[0, 1] + floor_y_m
    mounts = {}
    for role in Role:
        joint_world = root_world + world_from_avatar @ (rest[skel.index(SEGMENT_JOINT[role])] - rest[0])
        r_sw = r_ws[role].T
        seg_in_sensor = r_sw @ (joint_world - pos[role])
        sensor_from_segment = r_sw @ world_from_avatar
        mounts[role] = Mount(seg_in_sensor, quat_from_matrix(sensor_from_segment))
    return Calibration(skel, mounts, heading)


def stack_mounts(mounts: list[dict[Role, Mount]]) -> dict[Role, Mount]:
    """B avatars' mounts as one per role with a leading avatar axis ((B, 3) positions,
    (B, 4) (w, x, y, z) rotations): what :func:`segment_frames` takes to give each avatar
    of a batch its own mounts."""
    if not mounts:
        raise ValueError("stacking mounts needs at least one avatar's")
    return {r: Mount(np.stack([m[r].segment_in_sensor_m for m in mounts]),
                     np.stack([m[r].sensor_from_segment_wxyz for m in mounts])) for r in Role}
