"""The paper's arm solver: two-bone analytic IK with azimuth and elevation.

Steps (docs/solvers.md, "Hands and arms"), in the frame of the shoulder joint's
parent (the acromioclavicular joint, parallel to the torso at rest):
1. w = shoulder-to-wrist-target vector, D = |w|.
2. Elbow flexion from the law of cosines (exact for the skeleton's slightly
   non-collinear rest bones; the paper's formula when they are collinear).
3. The compensating shoulder rotation brings the wrist back onto the rest
   shoulder-wrist axis, so the bend only shortens the arm.
4. A rotation about that axis (the paper: a constant 45 degrees) swings the
   elbow out away from the body.
5. Elevation and azimuth, in the paper's shoulder frame (x forward, y to the
   figure's right, z down the limb): elevation = atan2(wx, wz) about y,
   azimuth = atan2(-wy, sqrt(wx^2 + wz^2)), R = Ry(elevation) Rx(azimuth).
6. The wrist joint takes the rotation that gives the hand the sensor's
   orientation exactly: world_hand = world_forearm @ wrist_local.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..skeleton import Skeleton
from ..transforms import axis_rotation, cross, matrix_from_rotvec, norm, normalize, rotation_between
from .chains import bone_end, hinge, hinge_angle_for_reach, reach_turn, smooth_ramp, smoothstep

ELBOW_SIGN = -1.0  # elbow flexion is a negative rotation about +X (forearm swings to +Z)
PAPER_SWIVEL_RAD = np.radians(45.0)
CLAVICLE_SOFT_RAD = np.radians(3.0)


@dataclass(frozen=True)
class ArmGeometry:
    """Rest geometry of one arm of a skeleton."""

    skeleton: Skeleton
    side: str  # "l" or "r"

    @cached_property
    def joints(self) -> np.ndarray:
        """Indices of sternoclavicular, acromioclavicular, shoulder, elbow, radiocarpal."""
        s = self.side
        return self.skeleton.indices(
            f"{s}_sternoclavicular", f"{s}_acromioclavicular", f"{s}_shoulder", f"{s}_elbow", f"{s}_radiocarpal"
        )

    @cached_property
    def upper(self) -> np.ndarray:
        return self.skeleton.offsets_m[self.joints[3]]

    @cached_property
    def lower(self) -> np.ndarray:
        return self.skeleton.offsets_m[self.joints[4]]

    @cached_property
    def rest_axis(self) -> np.ndarray:
        """Unit rest shoulder-to-wrist direction in the shoulder's parent frame (about -Y)."""
        return normalize(self.upper + self.lower)

    @cached_property
    def outward(self) -> float:
        """+1 for the left arm (its outside is +X), -1 for the right."""
        return 1.0 if self.side == "l" else -1.0

    @cached_property
    def mirror(self) -> np.ndarray:
        """(3,) multiplier into "left space": identity for the left arm, x -> -x for the right."""
        return np.array([self.outward, 1.0, 1.0])

    @cached_property
    def clavicle_offsets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rest offsets of the sternoclavicular (from vt1), acromioclavicular and shoulder joints."""
        off = self.skeleton.offsets_m
        return off[self.joints[0]], off[self.joints[1]], off[self.joints[2]]

    @cached_property
    def rest_shoulder(self) -> np.ndarray:
        """The shoulder joint's rest position in vt1's frame."""
        return sum(self.clavicle_offsets)

    @cached_property
    def length(self) -> float:
        """Upper arm plus forearm, m."""
        return float(np.linalg.norm(self.upper) + np.linalg.norm(self.lower))

    @cached_property
    def paper_frame(self) -> np.ndarray:
        """Columns: the paper's shoulder axes x (forward), y (figure's right), z (down the
        limb) in our shoulder-parent frame."""
        z = self.rest_axis
        x = normalize(np.array([0.0, 0.0, 1.0]) - z[2] * z)
        y = np.cross(z, x)
        return np.stack([x, y, z], axis=1)


def shoulder_position(geom: ArmGeometry, vt1_rot: np.ndarray, vt1_pos: np.ndarray,
                      clavicle_rot: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World position (B, 3) of the shoulder joint and world rotation (B, 3, 3) of its
    parent (acromioclavicular), from vt1's world frame and optional sternoclavicular
    local rotations (B, 3, 3) (identity in the paper)."""
    sc, ac, sh = (o[..., None] for o in geom.clavicle_offsets)  # (3,) or (B, 3) offsets
    r_sc = vt1_rot if clavicle_rot is None else vt1_rot @ clavicle_rot
    return vt1_pos + (vt1_rot @ sc)[..., 0] + (r_sc @ (ac + sh))[..., 0], r_sc


def clavicle_for_reach(geom: ArmGeometry, wrist_in_vt1: np.ndarray, max_rad: float,
                       soft_rad: float = CLAVICLE_SOFT_RAD) -> np.ndarray | None:
    """Sternoclavicular local rotations (B, 3, 3) that bring the shoulder towards a wrist
    target the straight arm cannot reach from the rest clavicle; identity while it can
    (None when every target is in reach).

    wrist_in_vt1: (B, 3) targets in vt1's frame (m). The clavicle turns about the axis
    (clavicle x shoulder-to-target) that moves the shoulder most directly towards the
    target, by the angle that puts the target at the arm's full length (the shoulder's
    circle against the sphere of that radius about the target), through a ramp that is
    zero up to full extension and has no kink (``soft_rad``), and a soft cap at
    ``max_rad``. It fades out where the clavicle points along the arm (no axis there).
    """
    sc, ac, sh = geom.clavicle_offsets
    v = np.broadcast_to(ac + sh, wrist_in_vt1.shape)  # sternoclavicular -> shoulder at rest
    p = wrist_in_vt1 - sc
    to_target = p - v
    dist = norm(to_target)
    if (dist <= geom.length).all():
        return None
    n = to_target / np.maximum(dist, 1e-12)[:, None]
    vv = np.sum(v * v, axis=-1)
    vn, pv, pn, pp = (np.sum(a * b, axis=-1) for a, b in ((v, n), (p, v), (p, n), (p, p)))
    need, lever = reach_turn(vv, vn, pv, pn, pp, geom.length)
    turn = max_rad - smooth_ramp(max_rad - smooth_ramp(need, soft_rad), soft_rad)
    turn = turn * smoothstep(lever / np.sqrt(vv), 0.05, 0.2)
    axis = cross(v, n) / np.maximum(lever, 1e-12)[:, None]
    return matrix_from_rotvec(axis * turn[:, None])


def elevation_azimuth(geom: ArmGeometry, w: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotation taking the rest limb axis to direction w (shoulder-parent frame),
    by the paper's elevation and azimuth angles."""
    p = geom.paper_frame
    wp = w @ p  # components in the paper frame
    elevation = np.arctan2(wp[:, 0], wp[:, 2])
    azimuth = np.arctan2(-wp[:, 1], np.hypot(wp[:, 0], wp[:, 2]))
    r_paper = axis_rotation("y", elevation) @ axis_rotation("x", azimuth)
    return p @ r_paper @ p.T


def solve_arm_paper(
    geom: ArmGeometry,
    parent_rot: np.ndarray,
    shoulder_pos: np.ndarray,
    wrist_target: np.ndarray,
    hand_rot: np.ndarray,
    local_rot: np.ndarray,
    swivel_rad: float | np.ndarray = PAPER_SWIVEL_RAD,
) -> np.ndarray:
    """Fill shoulder, elbow and wrist local rotations of one arm in ``local_rot`` (B, J, 3, 3).

    parent_rot: (B, 3, 3) world rotation of the acromioclavicular joint.
    shoulder_pos, wrist_target: (B, 3) world positions (m). hand_rot: (B, 3, 3) world
    rotation the hand must have. swivel_rad: elbow rotation about the shoulder-wrist
    axis, positive = elbow out away from the body.
    Returns (B,) bool: whether the wrist target was within reach.
    """
    w = np.einsum("bji,bj->bi", parent_rot, wrist_target - shoulder_pos)
    dist = np.linalg.norm(w, axis=-1)
    flex, reached = hinge_angle_for_reach(geom.upper, geom.lower, dist, ELBOW_SIGN)
    flex = flex * (dist > 1e-9)
    w0 = bone_end(geom.upper, geom.lower, flex, ELBOW_SIGN)
    comp = rotation_between(w0, np.broadcast_to(geom.rest_axis, w0.shape))
    swivel = matrix_from_rotvec(geom.rest_axis * (geom.outward * np.asarray(swivel_rad))[..., None]
                                * np.ones((len(w), 1)))
    direction = np.where(dist[:, None] > 1e-9, w, geom.rest_axis)
    shoulder_local = elevation_azimuth(geom, direction) @ swivel @ comp
    elbow_local = hinge(flex, ELBOW_SIGN)
    _, _, sh, el, wr = geom.joints
    local_rot[:, sh] = shoulder_local
    local_rot[:, el] = elbow_local
    forearm_world = parent_rot @ shoulder_local @ elbow_local
    local_rot[:, wr] = np.swapaxes(forearm_world, -1, -2) @ hand_rot
    return reached
