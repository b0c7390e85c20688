"""Frames where the body goes through itself or the floor: arms inside the torso, feet
below the floor. Pure (numpy).

It works on the evaluated points (docs/evaluation.md) and the hands' orientations, so a
solve and the motion-capture truth are counted the same way; the truth's own count is
the reference (a real body does not go through itself, so what the truth shows is the
error of this measure: markers, bone lengths, the capsule's fit to that performer).

- **Torso**: the natural arm solver's capsule without its flesh margin (the body mesh's
  torso, :func:`avatar_server.mesh.torso.rest_torso`), carried rigidly by the thorax
  frame of the points (x from the right to the left shoulder, y from the hip-joint
  midpoint to the base of the neck) from its rest place on the skeleton. Tested: both
  elbows, wrists and hand centres (halfway from the wrist to the middle knuckle, turned
  by the hand's orientation).
- **Floor**: per foot, the sole under the ankle and the toe tip (the sole's points of
  the body mesh), counted when more than ``floor_tolerance_m`` below the floor. A solve
  places them exactly from its pose (:func:`foot_points_from_pose`); the truth, which
  has no toe joint rotation, by a rigid foot through its ankle and ball of the foot
  (:func:`foot_points`), so its toe tips are too low while the toes bend.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..mesh.torso import rest_torso
from ..skeleton import Skeleton
from ..solvers.natural_arms import torso_depth
from ..transforms import cross, frame_from_axes, normalize

ARM_POINTS = ("l_elbow", "r_elbow", "l_wrist", "r_wrist", "l_hand", "r_hand")
FOOT_POINTS = ("l_sole", "r_sole", "l_toe_tip", "r_toe_tip")
NEEDED = ("pelvis", "neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
          "l_ankle", "r_ankle", "l_toe", "r_toe")
"""The evaluated points the counter reads (pelvis = the hip-joint midpoint, toe = the ball of the foot)."""


@dataclass
class PenetrationCounts:
    """Frames with a penetration, out of ``frames``; per point, and the deepest one.

    torso_depth: the deepest point inside the torso, as a fraction of the capsule's
    semi-axes (0 on the surface, 1 on its axis). floor_depth_m: the deepest foot point
    below the floor (m, 0 if none).
    """

    frames: int
    torso: int
    floor: int
    torso_by_point: dict[str, int] = field(default_factory=dict)
    floor_by_point: dict[str, int] = field(default_factory=dict)
    torso_depth: float = 0.0
    floor_depth_m: float = 0.0

    @property
    def torso_fraction(self) -> float:
        return self.torso / max(self.frames, 1)

    @property
    def floor_fraction(self) -> float:
        return self.floor / max(self.frames, 1)


def _rest_points(skeleton: Skeleton) -> dict[str, np.ndarray]:
    rest = skeleton.rest_positions_m
    at = {n: rest[skeleton.index(n)] for n in skeleton.names}
    return {"pelvis": 0.5 * (at["l_hip"] + at["r_hip"]), "neck": at["vc7"],
            "l_shoulder": at["l_shoulder"], "r_shoulder": at["r_shoulder"]}


def _thorax(p: dict[str, np.ndarray]) -> np.ndarray:
    return frame_from_axes(p["l_shoulder"] - p["r_shoulder"], p["neck"] - p["pelvis"])


def _foot_frame(forward: np.ndarray) -> np.ndarray:
    """(..., 3, 3) columns: along the foot, its level lateral axis, their normal."""
    a = normalize(forward)
    lateral = cross(np.array([0.0, 1.0, 0.0]), a)
    flat = np.linalg.norm(lateral, axis=-1, keepdims=True) < 1e-6  # the foot points straight up or down
    lateral = normalize(np.where(flat, np.array([1.0, 0.0, 0.0]), lateral))
    return np.stack([a, lateral, cross(a, lateral)], axis=-1)


def hand_centres(skeleton: Skeleton, wrist: np.ndarray, hand_rot: np.ndarray, side: str) -> np.ndarray:
    """(F, 3) halfway from the wrist to the middle knuckle; hand_rot (F, 3, 3) the hand
    segment's world rotation (identity = rest, docs/conventions.md section 3)."""
    rest = skeleton.rest_positions_m
    half = 0.5 * (rest[skeleton.index(f"{side}_metacarpophalangeal_3")] - rest[skeleton.index(f"{side}_radiocarpal")])
    return wrist + np.einsum("fij,j->fi", hand_rot, half)


def _sole_under_ankle(skeleton: Skeleton, side: str) -> np.ndarray:
    rest = skeleton.rest_positions_m
    a0 = rest[skeleton.index(f"{side}_talocrural")]
    sole_y = min(rest[skeleton.index(f"{side}_{n}"), 1] for n in ("metatarsophalangeal", "tarsometatarsal"))
    return np.array([a0[0], sole_y, a0[2]])


def foot_points(skeleton: Skeleton, ankle: np.ndarray, ball: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) sole under the ankle and toe tip from the ankle and ball positions (F, 3):
    the skeleton's rest foot, turned so its ankle-to-ball line matches, lateral axis level."""
    rest = skeleton.rest_positions_m
    a0, b0 = rest[skeleton.index(f"{side}_talocrural")], rest[skeleton.index(f"{side}_metatarsophalangeal")]
    tip0 = rest[skeleton.index(f"{side}_tarsal_interphalangeal")]
    rot = _foot_frame(ball - ankle) @ _foot_frame(b0 - a0).T
    sole = ankle + np.einsum("fij,j->fi", rot, _sole_under_ankle(skeleton, side) - a0)
    return sole, ankle + np.einsum("fij,j->fi", rot, tip0 - a0)


def foot_points_from_pose(skeleton: Skeleton, world_rot: np.ndarray, world_pos: np.ndarray) -> dict[str, np.ndarray]:
    """:data:`FOOT_POINTS` (F, 3) of a posed skeleton (world frames from forward kinematics):
    the sole point under each ankle carried by the ankle, the toe tip joint."""
    out = {}
    for s in "lr":
        a = skeleton.index(f"{s}_talocrural")
        rel = _sole_under_ankle(skeleton, s) - skeleton.rest_positions_m[a]
        out[f"{s}_sole"] = world_pos[:, a] + np.einsum("fij,j->fi", world_rot[:, a], rel)
        out[f"{s}_toe_tip"] = world_pos[:, skeleton.index(f"{s}_tarsal_interphalangeal")]
    return out


def count_penetrations(skeleton: Skeleton, points: dict[str, np.ndarray], hand_rot: dict[str, np.ndarray],
                       floor_y_m: float, feet: dict[str, np.ndarray] | None = None,
                       floor_tolerance_m: float = 0.01) -> PenetrationCounts:
    """Count the frames with an arm point inside the torso or a foot point below the floor.

    points: name -> (F, 3) world positions of :data:`NEEDED`; hand_rot: "l" / "r" ->
    (F, 3, 3) the hands' world rotations; feet: :data:`FOOT_POINTS` (F, 3), else placed
    from the ankles and balls by :func:`foot_points`. The skeleton gives the rest
    geometry (the body the points belong to)."""
    n = len(points["pelvis"])
    arm = {name: points[name] for name in ARM_POINTS[:4]}
    for s in "lr":
        arm[f"{s}_hand"] = hand_centres(skeleton, points[f"{s}_wrist"], hand_rot[s], s)
    if feet is None:
        feet = {}
        for s in "lr":
            feet[f"{s}_sole"], feet[f"{s}_toe_tip"] = foot_points(skeleton, points[f"{s}_ankle"], points[f"{s}_toe"], s)
    # arm points into the rest frame of the thorax, where the capsule is
    rest = _rest_points(skeleton)
    rest_from_world = _thorax(rest) @ np.swapaxes(_thorax(points), -1, -2)  # (F, 3, 3)
    torso = rest_torso(skeleton)
    inside, depth_max = {}, 0.0
    for name, p in arm.items():
        local = rest["neck"] + np.einsum("fij,fj->fi", rest_from_world, p - points["neck"])
        depth = torso_depth(torso, local)[0]
        inside[name] = depth > 0
        depth_max = max(depth_max, float(depth.max(initial=0.0)))
    below = {name: p[:, 1] < floor_y_m - floor_tolerance_m for name, p in feet.items()}
    lowest = min((float(p[:, 1].min()) for p in feet.values()), default=floor_y_m)
    any_in = np.any(np.stack(list(inside.values())), axis=0)
    any_below = np.any(np.stack(list(below.values())), axis=0)
    return PenetrationCounts(
        frames=n, torso=int(any_in.sum()), floor=int(any_below.sum()),
        torso_by_point={k: int(v.sum()) for k, v in inside.items()},
        floor_by_point={k: int(v.sum()) for k, v in below.items()},
        torso_depth=depth_max, floor_depth_m=max(0.0, floor_y_m - lowest),
    )
