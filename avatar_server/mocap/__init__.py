"""Motion capture input: BVH clips (:mod:`.bvh`) and joint-name mapping (:mod:`.names`).

Lengths come out in metres and rotations as matrices acting on column vectors,
in the clip file's own world frame (Y up for every clip we use).
"""

from .bvh import (
    BvhClip,
    bvh_forward_kinematics,
    detect_scale_to_m,
    end_site_positions,
    load_bvh,
    parse_bvh,
)
from .names import POINTS, JointMap, map_joints, tip_positions

__all__ = [
    "POINTS",
    "BvhClip",
    "JointMap",
    "bvh_forward_kinematics",
    "detect_scale_to_m",
    "end_site_positions",
    "load_bvh",
    "map_joints",
    "parse_bvh",
    "tip_positions",
]
