"""Joint-name mapping ("retargeting"): which BVH joint is which anatomical point.

Each naming scheme (see ../shared/mocap/README.md, "Joint-name mapping") is
data: a table from anatomical point to joint name. "Shoulder" is the clavicle
in some schemes and the glenohumeral joint in others, so the scheme is chosen
from the whole set of names, never from one name.

Names are matched after dropping a namespace prefix (``mixamorig:Hips`` ->
``Hips``); exact case first, then case-insensitively.

Pure: a BvhClip in, indices out. Positions come from
:func:`avatar_server.mocap.bvh.bvh_forward_kinematics` (metres, file world frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import RetargetError
from .bvh import BvhClip

POINTS: tuple[str, ...] = (
    "pelvis",
    "neck",
    "head",
    "l_clavicle",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "l_hip",
    "l_knee",
    "l_ankle",
    "l_toe",
    "r_clavicle",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "r_hip",
    "r_knee",
    "r_ankle",
    "r_toe",
)
"""Anatomical points every JointMap provides. ``neck`` is the base of the neck
(about vc7), ``l_shoulder`` the glenohumeral joint, ``l_toe`` the ball of the foot."""

_LIMB_POINTS = ("clavicle", "shoulder", "elbow", "wrist", "hip", "knee", "ankle", "toe")


@dataclass(frozen=True)
class JointMap:
    """Where each anatomical point is in a BvhClip (joint indices).

    points: every name in POINTS -> joint index (the joint's *position* is the point).
    spine: joints strictly between pelvis and neck, low -> high (may be empty).
    head_top: joint marking the top of the head, or None.
    hand_tip: "l"/"r" -> joint marking the hand's end, or None. It is the
        knuckles for CMU (``LFingers``) and Mixamo (``LeftHandMiddle1``), the
        hand tip for ACCAD (the wrist's End Site); None for Bandai and MMVR,
        whose End Sites are zero.
    neck_chain: joints strictly between neck and head, low -> high (CMU's upper neck).

    The point a tip joint marks (see :func:`tip_positions`): when ``head_top`` is
    the head joint itself (or ``hand_tip[s]`` the wrist), its End Site; otherwise
    the tip joint's own position (CMU ``LFingers``, Mixamo ``HeadTop_End``).
    """

    scheme: str
    points: dict[str, int]
    spine: tuple[int, ...]
    head_top: int | None
    hand_tip: dict[str, int | None]
    neck_chain: tuple[int, ...] = field(default=())

    def index_array(self) -> np.ndarray:
        """(len(POINTS),) int64 joint indices in POINTS order."""
        return np.array([self.points[p] for p in POINTS], dtype=np.int64)


@dataclass(frozen=True)
class _Scheme:
    name: str
    points: dict[str, str]
    spine: tuple[str, ...]
    neck_chain: tuple[str, ...] = ()
    # per side: where the hand ends, tried in order: a joint name (its position)
    # or "<end>" (the wrist's own End Site, when it is not a zero placeholder)
    hand_tip: dict[str, tuple[str, ...]] = field(default_factory=dict)
    head_top: tuple[str, ...] = ("<end>",)

    def required(self) -> tuple[str, ...]:
        """Every name the scheme maps; a file is in the scheme when it has all of them."""
        return tuple(dict.fromkeys((*self.points.values(), *self.spine, *self.neck_chain)))


def _sides(pelvis: str, neck: str, head: str, left: dict[str, str], right: dict[str, str]) -> dict[str, str]:
    out = {"pelvis": pelvis, "neck": neck, "head": head}
    for side, names in (("l", left), ("r", right)):
        for part in _LIMB_POINTS:
            out[f"{side}_{part}"] = names[part]
    return out


def _limbs(template: dict[str, str], left: str, right: str) -> tuple[dict[str, str], dict[str, str]]:
    return (
        {k: v.format(s=left) for k, v in template.items()},
        {k: v.format(s=right) for k, v in template.items()},
    )


_BANDAI = _limbs(
    {
        "clavicle": "Shoulder_{s}",
        "shoulder": "UpperArm_{s}",
        "elbow": "LowerArm_{s}",
        "wrist": "Hand_{s}",
        "hip": "UpperLeg_{s}",
        "knee": "LowerLeg_{s}",
        "ankle": "Foot_{s}",
        "toe": "Toes_{s}",
    },
    "L",
    "R",
)
# MotionBuilder-style limb names: CMU MB, ACCAD and Mixamo share them.
_MB = _limbs(
    {
        "clavicle": "{s}Shoulder",
        "shoulder": "{s}Arm",
        "elbow": "{s}ForeArm",
        "wrist": "{s}Hand",
        "hip": "{s}UpLeg",
        "knee": "{s}Leg",
        "ankle": "{s}Foot",
        "toe": "{s}ToeBase",
    },
    "Left",
    "Right",
)
# Collar/Shoulder/Elbow/Wrist limb names: CMU 3ds Max and MMVR (Xsens) share them.
_COLLAR = _limbs(
    {
        "clavicle": "{s}Collar",
        "shoulder": "{s}Shoulder",
        "elbow": "{s}Elbow",
        "wrist": "{s}Wrist",
        "hip": "{s}Hip",
        "knee": "{s}Knee",
        "ankle": "{s}Ankle",
        "toe": "{s}Toe",
    },
    "Left",
    "Right",
)

SCHEMES: tuple[_Scheme, ...] = (
    _Scheme(
        "bandai",
        _sides("Hips", "Neck", "Head", *_BANDAI),
        spine=("Spine", "Chest"),
        # End Sites are zero in most Bandai files; the few with non-zero ones hold
        # round placeholders (10 cm head, 5 cm hands), not measured points
        head_top=(),
    ),
    _Scheme(
        "cmu_motionbuilder",
        _sides("Hips", "Neck", "Head", *_MB),
        spine=("LowerBack", "Spine", "Spine1"),
        neck_chain=("Neck1",),
        # LFingers (or LeftHandIndex1 in other releases) sits at the knuckles;
        # LeftFingerBase has a zero offset and sits on the wrist
        hand_tip={
            "l": ("LFingers", "LeftHandIndex1", "LeftFingerBase", "<end>"),
            "r": ("RFingers", "RightHandIndex1", "RightFingerBase", "<end>"),
        },
    ),
    _Scheme(
        "cmu_3dsmax",
        _sides("Hips", "lowerneck", "Head", *_COLLAR),
        spine=("lowerback", "Chest", "Chest2"),
        neck_chain=("Neck",),
        # lhand has a zero offset (on the wrist); LFingers, below it, is at the knuckles
        hand_tip={"l": ("LFingers", "lhand", "<end>"), "r": ("RFingers", "rhand", "<end>")},
    ),
    _Scheme(
        "accad",
        _sides("Hips", "Neck", "Head", *_MB),
        spine=("ToSpine", "Spine", "Spine1"),
        hand_tip={"l": ("<end>",), "r": ("<end>",)},
    ),
    _Scheme(
        "mmvr",
        _sides("Hips", "Neck", "Head", *_COLLAR),
        spine=("Chest", "Chest2", "Chest3", "Chest4"),
        hand_tip={"l": ("<end>",), "r": ("<end>",)},
    ),
    _Scheme(
        "mixamo",
        _sides("Hips", "Neck", "Head", *_MB),
        spine=("Spine", "Spine1", "Spine2"),
        hand_tip={"l": ("LeftHandMiddle1", "<end>"), "r": ("RightHandMiddle1", "<end>")},
        head_top=("HeadTop_End", "<end>"),
    ),
)
SCHEME_NAMES: tuple[str, ...] = tuple(s.name for s in SCHEMES)


def _bare(name: str) -> str:
    """The name without a namespace prefix: "mixamorig:Hips" -> "Hips"."""
    return name.rsplit(":", 1)[-1].rsplit("|", 1)[-1].strip()


class _Lookup:
    def __init__(self, names: tuple[str, ...]):
        self.exact: dict[str, int] = {}
        self.folded: dict[str, int] = {}
        for i, n in enumerate(names):
            b = _bare(n)
            self.exact.setdefault(b, i)
            self.folded.setdefault(b.casefold(), i)

    def get(self, name: str) -> int | None:
        i = self.exact.get(name)
        return i if i is not None else self.folded.get(name.casefold())


def _is_ancestor(parents: np.ndarray, a: int, b: int) -> bool:
    """True when joint a is b itself or one of its ancestors."""
    while b >= 0:
        if b == a:
            return True
        b = int(parents[b])
    return False


_MIN_TIP_M = 0.01  # a tip closer than this to its joint is a placeholder, not a point


def _has_end_site(clip: BvhClip, j: int) -> bool:
    e = clip.end_sites.get(j)
    return e is not None and float(np.linalg.norm(e)) * clip.scale_to_m >= _MIN_TIP_M


def _path_length_m(clip: BvhClip, ancestor: int, j: int) -> float:
    """Sum of OFFSET lengths from ``ancestor`` down to ``j``, metres."""
    total = 0.0
    while j != ancestor and j >= 0:
        total += float(np.linalg.norm(clip.offsets[j]))
        j = int(clip.parents[j])
    return total * clip.scale_to_m


def _tip(clip: BvhClip, look: _Lookup, candidates: tuple[str, ...], own: int) -> int | None:
    """First usable candidate: "<end>" is ``own``'s End Site, a name is a joint
    below ``own`` that is not at the same place (CMU's LeftFingerBase and lhand
    have zero offsets, so they sit on the wrist)."""
    for c in candidates:
        if c == "<end>":
            if _has_end_site(clip, own):
                return own
            continue
        j = look.get(c)
        if j is not None and j != own and _is_ancestor(clip.parents, own, j):
            if _path_length_m(clip, own, j) >= _MIN_TIP_M:
                return j
    return None


def _check_structure(
    clip: BvhClip, scheme: str, pts: dict[str, int], spine: tuple[int, ...], neck_chain: tuple[int, ...]
) -> None:
    """Raise RetargetError when the mapped joints are not chained as a body is."""
    chains = [(pts["pelvis"], *spine, pts["neck"], *neck_chain, pts["head"])]
    for s in "lr":
        chains.append(tuple(pts[f"{s}_{k}"] for k in ("clavicle", "shoulder", "elbow", "wrist")))
        chains.append((pts["pelvis"], *(pts[f"{s}_{k}"] for k in ("hip", "knee", "ankle", "toe"))))
        chains.append((pts["pelvis"], pts[f"{s}_clavicle"]))
    problems = []
    for chain in chains:
        for a, b in zip(chain, chain[1:], strict=False):
            if a == b or not _is_ancestor(clip.parents, a, b):
                problems.append(f"{clip.names[a]} is not above {clip.names[b]}")
    if problems:
        raise RetargetError(
            f"{clip.source}: the joint names look like the {scheme!r} scheme but the hierarchy "
            f"does not: " + "; ".join(dict.fromkeys(problems))
        )


def map_joints(clip: BvhClip) -> JointMap:
    """Detect the clip's naming scheme and map every POINTS entry to a joint index.

    Raises RetargetError listing the joints found, the known schemes and what
    the closest scheme was missing.
    """
    look = _Lookup(clip.names)
    matches: list[_Scheme] = []
    missing_by_scheme: dict[str, list[str]] = {}
    for s in SCHEMES:
        missing = [n for n in s.required() if look.get(n) is None]
        missing_by_scheme[s.name] = missing
        if not missing:
            matches.append(s)
    if not matches:
        closest = min(SCHEMES, key=lambda s: len(missing_by_scheme[s.name]) / len(s.required()))
        raise RetargetError(
            f"{clip.source}: unknown joint naming scheme. Joints found: {', '.join(clip.names)}. "
            f"Known schemes: {', '.join(SCHEME_NAMES)}. Closest is {closest.name!r}, which also needs "
            f"{', '.join(missing_by_scheme[closest.name])}"
        )
    # a file can satisfy two schemes only if it has the names of both; the one
    # asking for more names is the more specific
    scheme = max(matches, key=lambda s: len(s.required()))
    pts = {p: look.get(n) for p, n in scheme.points.items()}
    spine = tuple(look.get(n) for n in scheme.spine)
    neck_chain = tuple(look.get(n) for n in scheme.neck_chain)
    _check_structure(clip, scheme.name, pts, spine, neck_chain)

    head_top = _tip(clip, look, scheme.head_top, pts["head"])
    hand_tip = {s: _tip(clip, look, scheme.hand_tip.get(s, ()), pts[f"{s}_wrist"]) for s in "lr"}
    return JointMap(
        scheme=scheme.name,
        points=pts,
        spine=spine,
        head_top=head_top,
        hand_tip=hand_tip,
        neck_chain=neck_chain,
    )


def tip_positions(
    clip: BvhClip, jmap: JointMap, world_rot: np.ndarray, world_pos_m: np.ndarray
) -> dict[str, np.ndarray]:
    """World positions (..., 3), metres, of "head_top", "l_hand_tip" and
    "r_hand_tip", for those the map has. Inputs are FK outputs (..., J, 3, 3)
    and (..., J, 3); see JointMap for which point a tip joint marks."""
    wanted = {
        "head_top": (jmap.head_top, jmap.points["head"]),
        "l_hand_tip": (jmap.hand_tip.get("l"), jmap.points["l_wrist"]),
        "r_hand_tip": (jmap.hand_tip.get("r"), jmap.points["r_wrist"]),
    }
    out = {}
    for key, (j, own) in wanted.items():
        if j is None:
            continue
        pos = world_pos_m[..., j, :]
        if j == own:
            e = clip.end_sites[j] * clip.scale_to_m
            pos = pos + np.einsum("...ij,j->...i", world_rot[..., j, :, :], e)
        out[key] = pos
    return out
