"""``--solver natural`` (the default): the paper's driver made to look like people.

Head and spine follow the real spine's distribution and put the skull base on its
target; clavicles and elbows follow the hand; the legs step, crouch and kneel
(medical or firing, by context) with blended state changes. Each rule and what it
bought on the dev clips: docs/solvers.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..calibration import Mount, segment_frames
from ..sensors import Role, SensorFrames
from ..skeleton import Skeleton
from .arms import ArmGeometry
from .batch import SkeletonBatch
from .fingers import BothHands, HandGeometry, solve_both_hands
from .inputs import HeldSamples, hold_invalid
from .legs import LegGeometry
from .natural_arms import ArmRows, NaturalArmParams, arm_rows, solve_arms_natural
from .natural_legs import NaturalLegParams, NaturalLegs
from .natural_spine import NaturalSpineParams, SpineModel, solve_spine_natural
from .pose import KneelStyle, Pose

NO_CONTEXT = -1
CONTEXT_FLAGS = ("casualty_nearby", "weapon_drawn")


def kneel_style_from_context(context: dict) -> int:
    """The kneel a virtual environment's context asks for: a casualty nearby means the
    medical kneel, a drawn weapon the firing kneel (the casualty wins when both are set);
    no flag set: NO_CONTEXT (the legs choose)."""
    unknown = set(context) - set(CONTEXT_FLAGS)
    if unknown:
        raise ValueError(f"unknown context {sorted(unknown)}; known: {', '.join(CONTEXT_FLAGS)}")
    if context.get("casualty_nearby"):
        return int(KneelStyle.MEDICAL)
    if context.get("weapon_drawn"):
        return int(KneelStyle.FIRING)
    return NO_CONTEXT


@dataclass
class NaturalSolver:
    """The natural driver, with per-avatar leg state; same API as PaperSolver.

    For one skeleton, any number of avatars per tick. Given a
    :class:`~avatar_server.solvers.batch.SkeletonBatch` of B skeletons, mounts with one
    row per avatar (:func:`~avatar_server.calibration.stack_mounts`) and floor heights
    (B,), it solves exactly those B avatars of different bodies in one call per tick.
    """

    skeleton: Skeleton | SkeletonBatch
    mounts: dict[Role, Mount]
    floor_y_m: float | np.ndarray = 0.0
    spine_params: NaturalSpineParams = field(default_factory=NaturalSpineParams)
    arm_params: NaturalArmParams = field(default_factory=NaturalArmParams)
    leg_params: NaturalLegParams = field(default_factory=NaturalLegParams)
    name: str = "natural"

    def __post_init__(self) -> None:
        self.spine = SpineModel(self.skeleton, self.spine_params)
        self.arms = (ArmGeometry(self.skeleton, "l"), ArmGeometry(self.skeleton, "r"))
        self.hands = BothHands((HandGeometry(self.skeleton, "l"), HandGeometry(self.skeleton, "r")))
        self.legs = NaturalLegs(LegGeometry(self.skeleton), self.leg_params)
        self._held = HeldSamples()
        self._context: np.ndarray | None = None
        self._arm_rows: dict[int, ArmRows] = {}

    def arm_rows(self, b: int) -> ArmRows:
        """Both arms' rest geometry as 2B rows (built once per batch size)."""
        if b not in self._arm_rows:
            self._arm_rows[b] = arm_rows(self.skeleton, self.arm_params, b)
        return self._arm_rows[b]

    def reset(self, n_avatars: int = 1) -> None:
        self.legs.reset(n_avatars)
        self._held.reset()

    def set_context(self, context: dict, avatars: slice | np.ndarray | int = slice(None), n_avatars: int = 1) -> None:
        """Apply a context message ({"casualty_nearby": bool, "weapon_drawn": bool})."""
        if self._context is None or len(self._context) != n_avatars:
            self._context = np.full(n_avatars, NO_CONTEXT)
        self._context[avatars] = kneel_style_from_context(context)

    def _context_for(self, b: int) -> np.ndarray:
        if self._context is None or len(self._context) != b:
            return np.full(b, NO_CONTEXT)
        return self._context

    def _new_pose(self, b: int) -> Pose:
        local = np.broadcast_to(np.eye(3), (b, self.skeleton.n_joints, 3, 3)).copy()
        return Pose(np.zeros((b, 3)), local, np.zeros(b, dtype=np.int64),
                    np.full(b, KneelStyle.MEDICAL, dtype=np.int64), np.zeros((b, 2), dtype=bool))

    def _finish(self, pose: Pose, frames: SensorFrames, seg_rot: np.ndarray, seg_pos: np.ndarray, sol,
                posture: np.ndarray, style: np.ndarray) -> Pose:
        joints = self.legs.geom.joints
        for k in range(2):
            pose.local_rot[:, joints[k]] = sol.local[:, k]
        pose.root_pos_m[:] = sol.root_pos
        pose.posture[:] = posture
        pose.kneel_style[:] = style
        root_rot = seg_rot[:, Role.PELVIS]
        pose.local_rot[:, 0] = root_rot
        hands = [Role.LEFT_HAND, Role.RIGHT_HAND]
        vt1_rot, vt1_pos = solve_spine_natural(self.spine, root_rot, pose.root_pos_m, seg_rot[:, Role.HEAD],
                                               seg_pos[:, Role.HEAD], pose.local_rot, seg_pos[:, hands])
        pose.reached[:] = solve_arms_natural(self.arm_rows(len(frames)), vt1_rot, vt1_pos, seg_pos[:, hands],
                                             seg_rot[:, hands], pose.local_rot, self.arm_params)
        solve_both_hands(self.hands, frames.grip, pose.local_rot)
        return pose

    def solve(self, frames: SensorFrames) -> Pose:
        """One tick for B avatars (frames' leading axis; a skeleton batch's B)."""
        b = len(frames)
        if isinstance(self.skeleton, SkeletonBatch) and b != len(self.skeleton):
            raise ValueError(f"this solver's skeleton batch has {len(self.skeleton)} avatars; got {b} frames")
        merged = self._held.update(frames)
        seg_rot, seg_pos = segment_frames(merged, self.mounts)
        floor = np.asarray(self.floor_y_m, dtype=float)
        if floor.ndim:
            # per-avatar floors: solve every avatar over a floor at 0, then put it back on its own
            seg_pos[..., 1] -= floor[:, None]
        pose = self._new_pose(b)
        sol, posture, style = self.legs.solve(seg_rot[:, Role.PELVIS], seg_pos[:, Role.PELVIS],
                                              0.0 if floor.ndim else float(floor), merged.t_s, self._context_for(b))
        pose = self._finish(pose, merged, seg_rot, seg_pos, sol, posture, style)
        if floor.ndim:
            pose.root_pos_m[:, 1] += floor
        return pose

    def solve_sequence(self, frames: SensorFrames, context: np.ndarray | None = None) -> Pose:
        """F consecutive frames of one avatar from a fresh state; context (F,) kneel style per
        frame (NO_CONTEXT = none). One skeleton only."""
        if isinstance(self.skeleton, SkeletonBatch):
            raise ValueError("solve_sequence solves one avatar's frames: give the solver one skeleton")
        self.reset(1)
        frames = hold_invalid(frames)
        seg_rot, seg_pos = segment_frames(frames, self.mounts)
        n = len(frames)
        ctx = np.full(n, NO_CONTEXT) if context is None else np.asarray(context)
        pose = self._new_pose(n)
        sol, posture, style = self.legs.solve_sequence(seg_rot[:, Role.PELVIS], seg_pos[:, Role.PELVIS],
                                                       self.floor_y_m, frames.t_s, ctx)
        return self._finish(pose, frames, seg_rot, seg_pos, sol, posture, style)
