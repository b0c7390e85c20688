"""The natural arm solver: clavicles that follow the hand, an elbow swivel that
follows where the hand is and how it is turned, never inside the torso.

(Scaffold: delegates to the paper's arm until the natural rules land.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .arms import ArmGeometry, shoulder_position, solve_arm_paper


@dataclass(frozen=True)
class NaturalArmParams:
    """Named parameters of the natural arm rules (documented in docs/solvers.md)."""


def solve_arm_natural(
    geom: ArmGeometry,
    vt1_rot: np.ndarray,
    vt1_pos: np.ndarray,
    wrist_target: np.ndarray,
    hand_rot: np.ndarray,
    local_rot: np.ndarray,
    params: NaturalArmParams = NaturalArmParams(),
) -> np.ndarray:
    """Fill the clavicle (sternoclavicular), shoulder, elbow and wrist local rotations of
    one arm in ``local_rot`` (B, J, 3, 3). vt1_rot/vt1_pos: world frame of vt1 (where the
    clavicle hangs); wrist_target (B, 3) m and hand_rot (B, 3, 3): the hand segment's
    world frame from its sensor. Returns (B,) bool: wrist target reached."""
    sh_pos, parent_rot = shoulder_position(geom, vt1_rot, vt1_pos)
    return solve_arm_paper(geom, parent_rot, sh_pos, wrist_target, hand_rot, local_rot)
