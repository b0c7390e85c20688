"""``--solver paper``: the original avatar driver, as the paper describes it.

Root from the pelvis sensor; head and spine by an even spread; arms by two-bone
IK with elevation/azimuth and a constant 45-degree elbow swivel; legs by the
natural stance and the kneeling state machine; fingers relaxed, curled by grip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..calibration import Mount, segment_frames
from ..sensors import Role, SensorFrames
from ..skeleton import Skeleton
from .arms import ArmGeometry, shoulder_position, solve_arm_paper
from .fingers import HandGeometry, solve_fingers
from .legs import KneelParams, LegGeometry, PaperLegs
from .pose import KneelStyle, Pose
from .spine import SpineGeometry, solve_spine_paper


def hold_invalid(frames: SensorFrames) -> SensorFrames:
    """Replace invalid or non-finite samples by the last good one of the same sensor
    (before the first good one, by the first good one). Raises ValueError when a
    sensor never has a good sample."""
    pos = frames.position_m.copy()
    ori = frames.orientation_wxyz.copy()
    good = frames.valid & np.all(np.isfinite(pos), axis=-1) & np.all(np.isfinite(ori), axis=-1)
    good &= np.linalg.norm(np.nan_to_num(ori), axis=-1) > 1e-6
    n = len(frames)
    for r in Role:
        g = good[:, r]
        if g.all():
            continue
        if not g.any():
            raise ValueError(f"the {r.label} sensor has no valid sample")
        idx = np.where(g, np.arange(n), -1)
        idx = np.maximum.accumulate(idx)
        idx[idx < 0] = np.argmax(g)
        pos[:, r] = pos[idx, r]
        ori[:, r] = ori[idx, r]
    return SensorFrames(frames.t_s, pos, ori, good, np.nan_to_num(frames.grip))


@dataclass
class PaperSolver:
    """The paper's driver for one skeleton, with per-avatar leg state.

    ``solve(frames)`` treats the leading axis of ``frames`` as B avatars at one
    tick (the daemon's use); ``solve_sequence(frames)`` solves F consecutive
    frames of one avatar (offline use), batching all stateless stages.
    """

    skeleton: Skeleton
    mounts: dict[Role, Mount]
    floor_y_m: float = 0.0
    kneel: KneelParams = field(default_factory=KneelParams)
    name: str = "paper"

    def __post_init__(self) -> None:
        self.spine = SpineGeometry(self.skeleton)
        self.arms = (ArmGeometry(self.skeleton, "l"), ArmGeometry(self.skeleton, "r"))
        self.hands = (HandGeometry(self.skeleton, "l"), HandGeometry(self.skeleton, "r"))
        self.legs = PaperLegs(LegGeometry(self.skeleton), self.kneel)
        self._last_good: SensorFrames | None = None

    def reset(self, n_avatars: int = 1) -> None:
        self.legs.reset(n_avatars)
        self._last_good = None

    # --- stages ---------------------------------------------------------------
    # The legs run first: in the kneeling states they recompute the root so the
    # pinned toes stay put, and the spine and arms then hang from that root.

    def _segments(self, frames: SensorFrames) -> tuple[np.ndarray, np.ndarray]:
        return segment_frames(frames, self.mounts)

    def _new_pose(self, b: int) -> Pose:
        local = np.broadcast_to(np.eye(3), (b, self.skeleton.n_joints, 3, 3)).copy()
        return Pose(np.zeros((b, 3)), local, np.zeros(b, dtype=np.int64),
                    np.full(b, KneelStyle.MEDICAL, dtype=np.int64), np.zeros((b, 2), dtype=bool))

    def _write_legs(self, pose: Pose, sol, posture: np.ndarray) -> None:
        joints = self.legs.geom.joints  # (2, 6)
        for k in range(2):
            pose.local_rot[:, joints[k]] = sol.local[:, k]
        pose.root_pos_m[:] = sol.root_pos
        pose.posture[:] = posture

    def _upper_body(self, pose: Pose, frames: SensorFrames, seg_rot: np.ndarray, seg_pos: np.ndarray) -> None:
        """Root rotation, spine, arms and fingers, hanging from ``pose.root_pos_m``."""
        local = pose.local_rot
        root_rot = seg_rot[:, Role.PELVIS]
        local[:, 0] = root_rot
        vt1_rot, vt1_pos = solve_spine_paper(
            self.spine, root_rot, pose.root_pos_m, seg_rot[:, Role.HEAD], seg_pos[:, Role.HEAD], local
        )
        for k, (arm, role) in enumerate(zip(self.arms, (Role.LEFT_HAND, Role.RIGHT_HAND), strict=True)):
            sh_pos, parent_rot = shoulder_position(arm, vt1_rot, vt1_pos)
            pose.reached[:, k] = solve_arm_paper(arm, parent_rot, sh_pos, seg_pos[:, role], seg_rot[:, role], local)
            solve_fingers(self.hands[k], frames.grip[:, k], local)

    # --- public API -------------------------------------------------------------

    def solve(self, frames: SensorFrames) -> Pose:
        """One tick for B avatars (frames' leading axis). Invalid samples hold the last good one."""
        if self._last_good is not None and len(self._last_good) == len(frames):
            merged = _merge_valid(frames, self._last_good)
        else:
            merged = frames
        merged = hold_invalid(merged)
        self._last_good = merged
        seg_rot, seg_pos = self._segments(merged)
        pose = self._new_pose(len(frames))
        sol = self.legs.solve(seg_rot[:, Role.PELVIS], seg_pos[:, Role.PELVIS], self.floor_y_m)
        self._write_legs(pose, sol, self.legs.state.posture)
        self._upper_body(pose, merged, seg_rot, seg_pos)
        return pose

    def solve_sequence(self, frames: SensorFrames) -> Pose:
        """F consecutive frames of one avatar, from a fresh state."""
        self.reset(1)
        frames = hold_invalid(frames)
        seg_rot, seg_pos = self._segments(frames)
        pose = self._new_pose(len(frames))
        sol, posture = self.legs.solve_sequence(seg_rot[:, Role.PELVIS], seg_pos[:, Role.PELVIS], self.floor_y_m)
        self._write_legs(pose, sol, posture)
        self._upper_body(pose, frames, seg_rot, seg_pos)
        return pose


def _merge_valid(new: SensorFrames, last: SensorFrames) -> SensorFrames:
    """Per sensor: the new sample where it is good, else the last good one."""
    good = new.valid & np.all(np.isfinite(new.position_m), axis=-1) & np.all(np.isfinite(new.orientation_wxyz), axis=-1)
    pos = np.where(good[..., None], new.position_m, last.position_m)
    ori = np.where(good[..., None], new.orientation_wxyz, last.orientation_wxyz)
    grip = np.where(np.isfinite(new.grip), new.grip, last.grip)
    return SensorFrames(new.t_s, pos, ori, np.ones_like(new.valid), grip)
