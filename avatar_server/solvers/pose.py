"""Solver output: a batch of full-body poses, and the posture states."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from ..skeleton import Skeleton, forward_kinematics
from ..transforms import quat_from_matrix


class Posture(IntEnum):
    """Leg state of the kneeling state machine; the values are wire ids."""

    STANDING = 0
    KNEE_BENDING = 1
    KNEE_ON_GROUND = 2


class KneelStyle(IntEnum):
    """Which kneel the avatar performs; the values are wire ids."""

    MEDICAL = 0  # both knees down, beside a casualty
    FIRING = 1  # one knee down, the other foot planted


@dataclass
class Pose:
    """B solved poses.

    root_pos_m: (B, 3) world position of humanoid_root.
    local_rot: (B, J, 3, 3) local joint rotations (column vectors; identity = rest).
    posture: (B,) :class:`Posture` values.
    kneel_style: (B,) :class:`KneelStyle` values.
    reached: (B, 2) whether each wrist reached its target (left, right).
    """

    root_pos_m: np.ndarray
    local_rot: np.ndarray
    posture: np.ndarray
    kneel_style: np.ndarray
    reached: np.ndarray

    def __len__(self) -> int:
        return len(self.root_pos_m)

    def local_quat(self) -> np.ndarray:
        """(B, J, 4) local rotations as (w, x, y, z) quaternions."""
        return quat_from_matrix(self.local_rot)

    def world(self, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
        """World joint frames: (rotations (B, J, 3, 3), positions (B, J, 3) m)."""
        return forward_kinematics(skeleton, self.local_rot, self.root_pos_m)

    @staticmethod
    def concat(poses: list[Pose]) -> Pose:
        return Pose(*(np.concatenate([getattr(p, f) for p in poses]) for f in
                      ("root_pos_m", "local_rot", "posture", "kneel_style", "reached")))
