"""Solve a recording offline (``avatar-server solve`` and ``demo``)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from .calibration import calibrate_from_pose, typical_mounts
from .errors import RecordingError
from .recording.format import RecordingHeader, read_recording
from .recording.frames import frames_from_samples
from .sensors import SensorFrames
from .skeleton import Skeleton, build_skeleton
from .solvers import make_solver
from .solvers.pose import Pose, Posture
from .transforms import rotvec_from_matrix

DEFAULT_RECORDING = "cmu_131_01_walk_kneel.avrec"


@dataclass
class SolveResult:
    header: RecordingHeader
    frames: SensorFrames
    skeleton: Skeleton
    pose: Pose
    frame_time_s: float
    solver: str
    warnings: list[str]


def bundled_recordings_dir() -> Path:
    """The folder of recordings shipped with the package (or the repository's)."""
    packaged = resources.files("avatar_server").joinpath("_recordings")
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parent.parent / "recordings"


def default_recording() -> Path:
    path = bundled_recordings_dir() / DEFAULT_RECORDING
    if not path.is_file():
        raise RecordingError(f"the bundled recording {path} is missing; reinstall or pass a recording path")
    return path


def solver_inputs(header: RecordingHeader) -> tuple[Skeleton, dict]:
    """The skeleton and sensor mounts a recording implies: its mounts, else a
    calibration from its calibration samples, else typical mounts."""
    if header.mounts is not None and len(header.mounts) == 4:
        return build_skeleton(header.body), header.mounts
    if header.calibration:
        frames = frames_from_samples(header.calibration)
        calib = calibrate_from_pose(frames, header.body, header.floor_y_m)
        return calib.skeleton, calib.mounts
    return build_skeleton(header.body), typical_mounts()


def solve_recording(path: Path, solver_name: str) -> SolveResult:
    rec = read_recording(path)
    frames = rec.frames()
    if len(frames) == 0:
        raise RecordingError(f"{path}: the recording has no samples")
    skel, mounts = solver_inputs(rec.header)
    solver = make_solver(solver_name, skel, mounts, rec.header.floor_y_m)
    pose = solver.solve_sequence(frames)
    dt = float(np.median(np.diff(frames.t_s))) if len(frames) > 1 else 1 / 60
    return SolveResult(rec.header, frames, skel, pose, dt, solver_name, list(rec.warnings))


def summarize(result: SolveResult, elapsed_s: float) -> str:
    """A per-joint summary: how far each joint turned from rest and how far it travelled."""
    skel, pose = result.skeleton, result.pose
    angles = np.degrees(np.linalg.norm(rotvec_from_matrix(pose.local_rot), axis=-1))  # (F, J)
    _, world = pose.world(skel)
    travel = np.linalg.norm(np.diff(world, axis=0), axis=-1).sum(axis=0) if len(world) > 1 else np.zeros(skel.n_joints)
    n = len(pose)
    lines = [
        f"{n} frames, {n * result.frame_time_s:.2f} s at {1 / result.frame_time_s:.1f} fps; "
        f"body height {skel.dims.height:.2f} m; solver {result.solver}",
        "posture: " + ", ".join(f"{p.name.lower()} {100 * np.mean(pose.posture == p):.0f}%" for p in Posture),
        f"solve time {1e3 * elapsed_s / n:.3f} ms per frame (whole recording, one process)",
        "",
        f"{'joint':<38} {'mean deg':>8} {'max deg':>8} {'travel m':>9}",
    ]
    for j, name in enumerate(skel.names):
        lines.append(f"{name:<38} {angles[:, j].mean():8.1f} {angles[:, j].max():8.1f} {travel[j]:9.2f}")
    lines.extend(f"warning: {w}" for w in result.warnings)
    return "\n".join(lines)
