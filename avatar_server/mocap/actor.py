"""Virtual actors: the four sensor streams a live user would produce, synthesized
from a motion-capture clip, plus the clip's ground truth for evaluation.

From a clip we take only what a live session has: the world frames of four
sensors rigidly strapped to the head, the small of the back and the backs of
the hands (with realistic mounting offsets), the body's dimensions (measured
from the clip's own bones) and the floor height. The clip's joint positions
are kept separately as ground truth and never enter a recording.

Segment orientations in our convention (identity = H-Anim rest pose) are
defined per clip at its most upright frame: there the pelvis and head are taken
as level and facing the way the hips face, and the hand's long axis as pointing
from the wrist to the fingers with its +X towards the figure's left; at every
other frame each segment is carried rigidly by its BVH joint's rotation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..calibration import Mount
from ..sensors import Role, SensorFrames
from ..skeleton import BodyDimensions, build_skeleton
from ..transforms import axis_rotation, frame_from_axes, normalize, quat_from_matrix
from .bvh import BvhClip, bvh_forward_kinematics
from .names import JointMap, map_joints, tip_positions

EVAL_POINTS = (
    "pelvis", "neck", "head", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
    "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe",
)
"""Anatomical points compared in evaluation; "pelvis" is the midpoint of the hip joints."""

OUR_JOINT = {
    "neck": "vc7", "head": "skullbase",
    **{f"{s}_{p}": f"{s}_{j}" for s in "lr" for p, j in (
        ("shoulder", "shoulder"), ("elbow", "elbow"), ("wrist", "radiocarpal"), ("hip", "hip"),
        ("knee", "knee"), ("ankle", "talocrural"), ("toe", "metatarsophalangeal"))},
}
"""Our skeleton's joint at each evaluated point (pelvis: midpoint of l_hip and r_hip)."""

# Where each sensor sits on its segment (segment frame, metres) and how it is turned.
# The turns are deliberately not identity: a real sensor is never aligned with the bone.
SENSOR_PLACEMENT: dict[Role, tuple[np.ndarray, np.ndarray]] = {
    Role.HEAD: (np.array([0.0, 0.08, 0.10]), axis_rotation("x", np.radians(-10.0))),
    Role.PELVIS: (np.array([0.0, 0.04, -0.12]), axis_rotation("y", np.pi)),
    Role.LEFT_HAND: (np.array([0.03, -0.06, 0.0]), axis_rotation("z", np.radians(90.0))),
    Role.RIGHT_HAND: (np.array([-0.03, -0.06, 0.0]), axis_rotation("z", np.radians(-90.0))),
}


def mount_from_placement(sensor_in_segment_m: np.ndarray, segment_from_sensor: np.ndarray) -> Mount:
    """The :class:`Mount` (sensor_from_segment) of a sensor placed at a point of its segment."""
    r_sf = segment_from_sensor.T
    return Mount(-r_sf @ sensor_in_segment_m, quat_from_matrix(r_sf))


@dataclass
class MocapTruth:
    """Ground truth of a clip, world frame of the file (Y up), metres.

    points: (F, P) positions of :data:`EVAL_POINTS`. spine: (F, S, 3) spine joints
    low to high, with ``spine_fraction`` (S,) their place along pelvis->neck.
    segment_rot: (F, 4, 3, 3) head, pelvis and hand orientations in our convention.
    """

    points: np.ndarray
    spine: np.ndarray
    spine_fraction: np.ndarray
    segment_rot: np.ndarray
    head_top: np.ndarray | None
    frame_time_s: float
    floor_y_m: float
    upright_frame: int
    scheme: str
    first_frame: int  # index in the clip of truth frame 0 (1 when a converter T-pose was dropped)

    def point(self, name: str) -> np.ndarray:
        return self.points[:, EVAL_POINTS.index(name)]


@dataclass
class VirtualActor:
    """Everything a clip gives: sensor streams, body, mounts, floor, and ground truth."""

    name: str
    frames: SensorFrames
    body: BodyDimensions
    mounts: dict[Role, Mount]
    floor_y_m: float
    truth: MocapTruth


def has_converter_tpose(world_pos: np.ndarray, jm: JointMap) -> bool:
    """True when frame 0 is an artificial T-pose (both arms straight out to the sides at
    shoulder height) that the next frame leaves abruptly, as CMU's converters add."""
    if len(world_pos) < 3:
        return False
    p = jm.points

    def arm_out(f: int) -> bool:
        ok = True
        for s in "lr":
            sh, wr = world_pos[f, p[f"{s}_shoulder"]], world_pos[f, p[f"{s}_wrist"]]
            v = wr - sh
            ok &= abs(v[1]) < 0.25 * np.linalg.norm(v)
        return bool(ok)

    jump = np.linalg.norm(world_pos[1] - world_pos[0], axis=-1).max()
    step = np.linalg.norm(world_pos[2] - world_pos[1], axis=-1).max()
    return arm_out(0) and not arm_out(1) and jump > 5 * max(step, 1e-3)


def _base_of_neck(world_pos: np.ndarray, jm: JointMap, spine: list[int]) -> tuple[int, list[int]]:
    """The joint at the base of the neck: the lowest of the neck joints that is not
    below the shoulders (CMU's ``lowerneck`` sits in the upper thorax, level with the
    clavicles' roots; its ``Neck``/``Neck1`` is the true base). Skipped neck joints
    join the spine; joints at the same place as their neighbour are dropped."""
    p = jm.points
    up = int(np.argmax(world_pos[:, p["head"], 1] - world_pos[:, p["l_toe"], 1]))
    shoulder_y = 0.5 * (world_pos[up, p["l_shoulder"], 1] + world_pos[up, p["r_shoulder"], 1])
    candidates = [p["neck"], *jm.neck_chain]
    chosen = candidates[0]
    for j in candidates:
        chosen = j
        if world_pos[up, j, 1] >= shoulder_y - 0.03:
            break
    chain = [*spine, *candidates[: candidates.index(chosen)]]
    kept: list[int] = []
    for j in chain:
        prev = world_pos[up, kept[-1]] if kept else None
        if prev is None or np.linalg.norm(world_pos[up, j] - prev) > 1e-3:
            kept.append(j)
    if kept and np.linalg.norm(world_pos[up, kept[-1]] - world_pos[up, chosen]) < 1e-3:
        kept.pop()
    return chosen, kept


def _upright_frame(pts: dict[str, np.ndarray]) -> int:
    return int(np.argmax(pts["head"][:, 1] - 0.5 * (pts["l_toe"][:, 1] + pts["r_toe"][:, 1])))


def _floor(pts: dict[str, np.ndarray]) -> float:
    low = np.minimum(pts["l_toe"][:, 1], pts["r_toe"][:, 1])
    return float(np.percentile(low, 2.0))


def _heading_frame(pts: dict[str, np.ndarray], f: int) -> np.ndarray:
    """Level frame at frame f: x towards the figure's left (from the hips), y up."""
    left = pts["l_hip"][f] - pts["r_hip"][f]
    left[1] = 0.0
    return frame_from_axes(normalize(left), np.array([0.0, 1.0, 0.0]))


def measure_body(pts: dict[str, np.ndarray], f: int, floor_y: float, head_top: np.ndarray | None,
                 hand_tip: dict[str, np.ndarray | None]) -> BodyDimensions:
    """Body dimensions (m) from the clip's points at frame f (its most upright frame)."""

    def d(a: str, b: str) -> float:
        return float(np.mean([np.linalg.norm(pts[a.replace("*", s)][f] - pts[b.replace("*", s)][f]) for s in "lr"]))

    hipmid = 0.5 * (pts["l_hip"][f] + pts["r_hip"][f])
    neck = pts["neck"][f]
    level = _heading_frame(pts, f)

    def forward(v: np.ndarray) -> float:
        return float(np.dot(v, level[:, 2]))
    ankle_h = float(np.mean([pts[f"{s}_ankle"][f, 1] - pts[f"{s}_toe"][f, 1] for s in "lr"]))
    shoulder_y = 0.5 * (pts["l_shoulder"][f, 1] + pts["r_shoulder"][f, 1])
    tips = [np.linalg.norm(t[f] - pts[f"{s}_wrist"][f]) for s, t in hand_tip.items() if t is not None]
    return BodyDimensions(
        upper_arm=d("*_shoulder", "*_elbow"),
        forearm=d("*_elbow", "*_wrist"),
        hand=float(np.mean(tips)) * 0.9 if tips else None,
        thigh=d("*_hip", "*_knee"),
        shank=d("*_knee", "*_ankle"),
        foot=d("*_ankle", "*_toe"),
        ankle_height=float(np.clip(ankle_h, 0.03, 0.12)),
        shoulder_width=float(np.linalg.norm(pts["l_shoulder"][f] - pts["r_shoulder"][f])),
        shoulder_drop=float(np.clip(neck[1] - shoulder_y, 0.0, 0.2)) or None,
        hip_width=float(np.linalg.norm(pts["l_hip"][f] - pts["r_hip"][f])),
        pelvis_to_neck=float(np.linalg.norm(neck - hipmid)),
        neck=float(np.linalg.norm(pts["head"][f] - neck)),
        head=float(np.linalg.norm(head_top[f] - pts["head"][f])) if head_top is not None else None,
        neck_forward=float(np.clip(forward(neck - hipmid), -0.25, 0.25)),
        head_forward=float(np.clip(forward(pts["head"][f] - neck), -0.25, 0.25)),
        shoulder_forward=float(np.clip(
            forward(0.5 * (pts["l_shoulder"][f] + pts["r_shoulder"][f]) - neck), -0.25, 0.25)),
    )


def actor_from_clip(clip: BvhClip, name: str | None = None) -> VirtualActor:
    """Synthesize the four sensors, the body and the ground truth from a BVH clip."""
    jm = map_joints(clip)
    world_rot, world_pos = bvh_forward_kinematics(clip)
    first = 1 if has_converter_tpose(world_pos, jm) else 0
    world_rot, world_pos = world_rot[first:], world_pos[first:]
    p = dict(jm.points)
    spine_idx = list(jm.spine)
    p["neck"], spine_idx = _base_of_neck(world_pos, jm, spine_idx)
    pts = {k: world_pos[:, v] for k, v in p.items()}
    pts["pelvis"] = 0.5 * (pts["l_hip"] + pts["r_hip"])
    tips = tip_positions(clip, jm, world_rot, world_pos)
    head_top = tips.get("head_top")
    hand_tip = {s: tips.get(f"{s}_hand_tip") for s in "lr"}
    floor_y = _floor(pts)
    up = _upright_frame(pts)
    body = measure_body(pts, up, floor_y, head_top, hand_tip)
    skel = build_skeleton(body)

    # Our segment orientations: defined at the upright frame, carried by the BVH joints.
    level = _heading_frame(pts, up)
    goal = {Role.PELVIS: level, Role.HEAD: level}
    for role, s in ((Role.LEFT_HAND, "l"), (Role.RIGHT_HAND, "r")):
        tip = hand_tip[s]
        wrist = pts[f"{s}_wrist"][up]
        along = (tip[up] - wrist) if tip is not None else (wrist - pts[f"{s}_elbow"][up])
        along = normalize(along)
        hint = level[:, 0] if abs(np.dot(level[:, 0], along)) < 0.9 else level[:, 2]
        goal[role] = frame_from_axes(hint, -along)
    bvh_joint = {Role.HEAD: p["head"], Role.PELVIS: p["pelvis"],
                 Role.LEFT_HAND: p["l_wrist"], Role.RIGHT_HAND: p["r_wrist"]}
    n = len(world_pos)
    seg_rot = np.empty((n, 4, 3, 3))
    for role in Role:
        r = world_rot[:, bvh_joint[role]]
        correction = r[up].T @ goal[role]
        seg_rot[:, role] = r @ correction

    rest = skel.rest_positions_m
    root_from_hipmid = rest[0] - 0.5 * (rest[skel.index("l_hip")] + rest[skel.index("r_hip")])
    seg_pos = np.empty((n, 4, 3))
    seg_pos[:, Role.HEAD] = pts["head"]
    seg_pos[:, Role.PELVIS] = pts["pelvis"] + np.einsum("fij,j->fi", seg_rot[:, Role.PELVIS], root_from_hipmid)
    seg_pos[:, Role.LEFT_HAND] = pts["l_wrist"]
    seg_pos[:, Role.RIGHT_HAND] = pts["r_wrist"]

    mounts = {}
    sensor_pos = np.empty((n, 4, 3))
    sensor_q = np.empty((n, 4, 4))
    for role in Role:
        offset, seg_from_sensor = SENSOR_PLACEMENT[role]
        mounts[role] = mount_from_placement(offset, seg_from_sensor)
        r_ws = seg_rot[:, role] @ seg_from_sensor
        sensor_pos[:, role] = seg_pos[:, role] + np.einsum("fij,j->fi", seg_rot[:, role], offset)
        sensor_q[:, role] = quat_from_matrix(r_ws)
    frames = SensorFrames(np.arange(n) * clip.frame_time_s, sensor_pos, sensor_q, np.ones((n, 4), dtype=bool))

    spine = world_pos[:, spine_idx] if spine_idx else np.zeros((n, 0, 3))
    chain = [pts["pelvis"][up]] + [world_pos[up, j] for j in spine_idx] + [pts["neck"][up]]
    seglen = np.linalg.norm(np.diff(np.array(chain), axis=0), axis=-1)
    frac = (np.cumsum(seglen) / max(seglen.sum(), 1e-9))[:-1]
    truth = MocapTruth(
        points=np.stack([pts[k] for k in EVAL_POINTS], axis=1),
        spine=spine, spine_fraction=frac, segment_rot=seg_rot, head_top=head_top,
        frame_time_s=clip.frame_time_s, floor_y_m=floor_y, upright_frame=up, scheme=jm.scheme,
        first_frame=first,
    )
    return VirtualActor(name or clip.source, frames, body, mounts, floor_y, truth)
