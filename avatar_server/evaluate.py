"""Evaluate a solver on a motion-capture clip against the clip's own joints.

The clip becomes a virtual actor (four synthesized sensors, body dimensions,
mounts, floor), the solver solves it, and the solved joints are compared with
the clip's joints in the shared world frame, with no alignment. See
docs/evaluation.md for every reported number.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .calibration import SEGMENT_JOINT
from .evaluation.metrics import (
    EvaluationReport,
    bone_direction_error_deg,
    foot_contact_mask,
    foot_skating_cm_s,
    group_errors_cm,
    jitter_m_s3,
    mpjpe_cm,
    point_errors_m,
    rotation_error_deg,
)
from .evaluation.penetration import NEEDED, PenetrationCounts, count_penetrations, foot_points_from_pose
from .mocap.actor import EVAL_POINTS, OUR_JOINT, VirtualActor
from .sensors import Role
from .skeleton import Skeleton, build_skeleton
from .solvers import make_solver
from .solvers.pose import Pose
from .transforms import frame_from_axes

GROUPS: dict[str, tuple[str, ...]] = {
    "pelvis": ("pelvis",),
    "head_neck": ("head", "neck"),
    "shoulders": ("l_shoulder", "r_shoulder"),
    "elbows": ("l_elbow", "r_elbow"),
    "wrists": ("l_wrist", "r_wrist"),
    "hips": ("l_hip", "r_hip"),
    "knees": ("l_knee", "r_knee"),
    "ankles": ("l_ankle", "r_ankle"),
    "toes": ("l_toe", "r_toe"),
}
"""Joint groups reported per clip; "spine" is added from the clip's spine joints."""

GROUP_ORDER = ("pelvis", "head_neck", "spine", "shoulders", "elbows", "wrists", "hips", "knees", "ankles", "toes")

BONES = [("pelvis", "neck"), ("neck", "head")] + [
    (f"{s}_{a}", f"{s}_{b}") for s in "lr"
    for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("hip", "knee"), ("knee", "ankle"), ("ankle", "toe"))
]

TRIVIAL = "trivial"


@dataclass
class Solved:
    """Solved points of a clip: (F, P, 3) for EVAL_POINTS and (F, S, 3) on the spine."""

    points: np.ndarray
    spine: np.ndarray
    thorax_rot: np.ndarray  # (F, 3, 3) geometric thorax frame
    segment_rot: np.ndarray  # (F, 4, 3, 3) head, pelvis, hands
    solve_s: float
    pose: Pose | None = None


def _thorax(points: np.ndarray) -> np.ndarray:
    """Geometric thorax frame from shoulders, pelvis and neck points (F, P, 3)."""
    ix = {n: i for i, n in enumerate(EVAL_POINTS)}
    lateral = points[:, ix["l_shoulder"]] - points[:, ix["r_shoulder"]]
    up = points[:, ix["neck"]] - points[:, ix["pelvis"]]
    return frame_from_axes(lateral, up)


def solved_points(skel: Skeleton, pose: Pose, fractions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Our points, spine points at the clip's fractions, and segment rotations, from a pose."""
    world_rot, world_pos = pose.world(skel)
    cols = []
    for name in EVAL_POINTS:
        if name == "pelvis":
            cols.append(0.5 * (world_pos[:, skel.index("l_hip")] + world_pos[:, skel.index("r_hip")]))
        else:
            cols.append(world_pos[:, skel.index(OUR_JOINT[name])])
    points = np.stack(cols, axis=1)
    chain_names = ("vl5", "vl4", "vl3", "vl2", "vl1") + tuple(f"vt{i}" for i in range(12, 0, -1)) + ("vc7",)
    chain = np.concatenate([points[:, :1], world_pos[:, skel.indices(*chain_names)]], axis=1)
    spine = spine_at_fractions(chain, fractions)
    seg = np.stack([world_rot[:, skel.index(SEGMENT_JOINT[r])] for r in Role], axis=1)
    return points, spine, seg


def spine_at_fractions(chain: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Points at arc-length fractions along polylines chain (F, K, 3) -> (F, S, 3)."""
    seg = np.linalg.norm(np.diff(chain, axis=1), axis=-1)  # (F, K-1)
    cum = np.concatenate([np.zeros((len(chain), 1)), np.cumsum(seg, axis=1)], axis=1)
    total = np.maximum(cum[:, -1:], 1e-9)
    out = np.empty((len(chain), len(fractions), 3))
    for s, f in enumerate(fractions):
        target = f * total[:, 0]
        k = np.clip((cum < target[:, None]).sum(axis=1) - 1, 0, chain.shape[1] - 2)
        rows = np.arange(len(chain))
        a, b = chain[rows, k], chain[rows, k + 1]
        t = (target - cum[rows, k]) / np.maximum(seg[rows, k], 1e-9)
        out[:, s] = a + np.clip(t, 0, 1)[:, None] * (b - a)
    return out


def solve_actor(actor: VirtualActor, solver_name: str) -> Solved:
    """Solve a virtual actor's sensor streams with a named solver."""
    skel = build_skeleton(actor.body)
    solver = make_solver(solver_name, skel, actor.mounts, actor.floor_y_m)
    t0 = time.perf_counter()
    pose = solver.solve_sequence(actor.frames)
    solve_s = time.perf_counter() - t0
    points, spine, seg = solved_points(skel, pose, actor.truth.spine_fraction)
    return Solved(points, spine, _thorax(points), seg, solve_s, pose)


def trivial_baseline(actor: VirtualActor) -> Solved:
    """The clip's first pose carried rigidly by the pelvis sensor, with the head and
    wrists put exactly where their sensors say (what a driver that knows nothing
    about bodies would show)."""
    truth = actor.truth
    pelvis_rot = truth.segment_rot[:, Role.PELVIS]
    origin = truth.point("pelvis")
    rel = np.einsum("ji,pj->pi", pelvis_rot[0], truth.points[0] - origin[0])  # in the pelvis frame
    points = origin[:, None] + np.einsum("fij,pj->fpi", pelvis_rot, rel)
    for name in ("head", "l_wrist", "r_wrist"):
        points[:, EVAL_POINTS.index(name)] = truth.point(name)
    rel_sp = np.einsum("ji,pj->pi", pelvis_rot[0], truth.spine[0] - origin[0])
    spine = origin[:, None] + np.einsum("fij,pj->fpi", pelvis_rot, rel_sp)
    seg = truth.segment_rot.copy()
    return Solved(points, spine, _thorax(points), seg, 0.0)


def evaluate_actor(
    actor: VirtualActor, solver_name: str, clip_name: str | None = None
) -> tuple[EvaluationReport, dict]:
    """Solve and compare; returns (report, per-group error over time in cm for plots)."""
    solved = trivial_baseline(actor) if solver_name == TRIVIAL else solve_actor(actor, solver_name)
    truth = actor.truth
    dt = truth.frame_time_s
    ix = {n: i for i, n in enumerate(EVAL_POINTS)}
    groups = {g: [ix[n] for n in names] for g, names in GROUPS.items()}
    groups_cm = group_errors_cm(solved.points, truth.points, groups)
    series = {g: 100 * point_errors_m(solved.points[:, idx], truth.points[:, idx]).mean(axis=1)
              for g, idx in groups.items()}
    if truth.spine.shape[1]:
        groups_cm["spine"] = mpjpe_cm(solved.spine, truth.spine)
        series["spine"] = 100 * point_errors_m(solved.spine, truth.spine).mean(axis=1)
    groups_cm = {g: groups_cm[g] for g in GROUP_ORDER if g in groups_cm}
    feet = [ix["l_toe"], ix["r_toe"]]
    contact = foot_contact_mask(truth.points[:, feet], dt, truth.floor_y_m)
    true_rot = np.concatenate([truth.segment_rot, _thorax(truth.points)[:, None]], axis=1)
    solved_rot = np.concatenate([solved.segment_rot, solved.thorax_rot[:, None]], axis=1)
    n = len(truth.points)
    report = EvaluationReport(
        clip=clip_name or actor.name,
        solver=solver_name,
        frames=n,
        fps=1.0 / dt,
        mpjpe_cm=mpjpe_cm(solved.points, truth.points),
        groups_cm=groups_cm,
        rotation_error_deg=rotation_error_deg(solved_rot, true_rot),
        bone_direction_error_deg=bone_direction_error_deg(
            solved.points, truth.points, [(ix[a], ix[b]) for a, b in BONES]),
        jitter_solved_m_s3=jitter_m_s3(solved.points, dt),
        jitter_true_m_s3=jitter_m_s3(truth.points, dt),
        foot_skating_cm_s=foot_skating_cm_s(solved.points[:, feet], contact, dt),
        foot_skating_true_cm_s=foot_skating_cm_s(truth.points[:, feet], contact, dt),
        solve_ms_per_frame=1e3 * solved.solve_s / n,
    )
    if solved.pose is not None:
        report.extra["knee_down_fraction"] = float(np.mean(solved.pose.posture > 0))
    return report, series


def penetrations(actor: VirtualActor, solved: Solved | None = None) -> PenetrationCounts:
    """Frames with an arm inside the torso or a foot below the floor (evaluation/penetration.py)
    of a solve, or with ``solved`` None of the clip's own truth, on the actor's body; a
    solve's feet come from its pose, the truth's from its ankle and toe points."""
    skel = build_skeleton(actor.body)
    pts, seg = (actor.truth.points, actor.truth.segment_rot) if solved is None else (solved.points, solved.segment_rot)
    named = {n: pts[:, EVAL_POINTS.index(n)] for n in NEEDED}
    hands = {"l": seg[:, Role.LEFT_HAND], "r": seg[:, Role.RIGHT_HAND]}
    feet = None if solved is None or solved.pose is None else foot_points_from_pose(skel, *solved.pose.world(skel))
    return count_penetrations(skel, named, hands, actor.floor_y_m, feet)
