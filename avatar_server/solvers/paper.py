"""``--solver paper``: the original avatar driver, as the paper describes it.

Root from the pelvis sensor; head and spine by an even spread (straightened, and
turned at vl5, where it falls short of the head); arms by two-bone
IK with elevation/azimuth and a constant 45-degree elbow swivel (a clavicle turns
only for a hand beyond the straight arm); legs by the natural stance and the
kneeling state machine, whose pins follow a user who moves about on their knees;
fingers relaxed, curled by grip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..calibration import Mount, segment_frames
from ..sensors import Role, SensorFrames
from ..skeleton import Skeleton
from .arms import ArmGeometry, clavicle_for_reach, shoulder_position, solve_arm_paper
from .fingers import BothHands, HandGeometry, solve_both_hands
from .inputs import HeldSamples, hold_invalid
from .legs import KneelParams, LegGeometry, PaperLegs
from .pose import KneelStyle, Pose
from .spine import SpineGeometry, solve_spine_paper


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
    reach_clavicle_deg: float = 45.0  # how far a clavicle may turn to reach a hand beyond the arm (0: at rest)
    spine_reach: bool = True  # straighten an evenly bent spine that falls short of the head (False: as it falls)
    name: str = "paper"

    def __post_init__(self) -> None:
        self.spine = SpineGeometry(self.skeleton)
        self.arms = (ArmGeometry(self.skeleton, "l"), ArmGeometry(self.skeleton, "r"))
        self.hands = BothHands((HandGeometry(self.skeleton, "l"), HandGeometry(self.skeleton, "r")))
        self.legs = PaperLegs(LegGeometry(self.skeleton), self.kneel)
        self._held = HeldSamples()

    def reset(self, n_avatars: int = 1) -> None:
        self.legs.reset(n_avatars)
        self._held.reset()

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
            self.spine, root_rot, pose.root_pos_m, seg_rot[:, Role.HEAD], seg_pos[:, Role.HEAD], local,
            reach=self.spine_reach)
        for k, (arm, role) in enumerate(zip(self.arms, (Role.LEFT_HAND, Role.RIGHT_HAND), strict=True)):
            clavicle = None
            if self.reach_clavicle_deg:
                wrist = np.einsum("bji,bj->bi", vt1_rot, seg_pos[:, role] - vt1_pos)
                clavicle = clavicle_for_reach(arm, wrist, np.radians(self.reach_clavicle_deg))
                if clavicle is not None:
                    local[:, arm.joints[0]] = clavicle
            sh_pos, parent_rot = shoulder_position(arm, vt1_rot, vt1_pos, clavicle)
            pose.reached[:, k] = solve_arm_paper(arm, parent_rot, sh_pos, seg_pos[:, role], seg_rot[:, role], local)
        solve_both_hands(self.hands, frames.grip, local)

    # --- public API -------------------------------------------------------------

    def solve(self, frames: SensorFrames) -> Pose:
        """One tick for B avatars (frames' leading axis). Invalid samples hold the last good one."""
        merged = self._held.update(frames)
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


def paper_as_written(skeleton: Skeleton, mounts: dict[Role, Mount], floor_y_m: float = 0.0) -> PaperSolver:
    """``--solver paper-as-written``: the paper's driver without this project's fixes for the
    gaps the paper names (docs/solvers.md): the pins hold wherever the user moves on their
    knees, the thigh turns by arcsin(K/u) alone, the clavicles stay at rest and the evenly
    bent spine stays short where it falls short."""
    return PaperSolver(skeleton, mounts, floor_y_m, KneelParams(follow_m=float("inf"), thigh_to_hip_height=False),
                       reach_clavicle_deg=0.0, spine_reach=False, name="paper-as-written")
