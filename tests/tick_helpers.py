"""Helpers for tests of the live tick path: load a bundled recording, take rows of
frames as B avatars, and run a solver tick by tick."""

from __future__ import annotations

import numpy as np

from avatar_server.offline import bundled_recordings_dir, solver_inputs
from avatar_server.recording.format import read_recording
from avatar_server.sensors import SensorFrames
from avatar_server.solvers.natural import NaturalSolver
from avatar_server.transforms import quat_from_matrix

RECORDINGS = ("cmu_131_01_walk_kneel.avrec", "cmu_139_16_get_up.avrec", "cmu_75_17_sit.avrec")
QUAT_STRIDE = 5


def load(name: str):
    rec = read_recording(bundled_recordings_dir() / name)
    skel, mounts = solver_inputs(rec.header)
    return rec.frames(), skel, mounts, rec.header.floor_y_m


def take(frames: SensorFrames, idx) -> SensorFrames:
    return SensorFrames(frames.t_s[idx], frames.position_m[idx], frames.orientation_wxyz[idx], frames.valid[idx],
                        frames.grip[idx])


def run(solver: NaturalSolver, ticks: list[SensorFrames], contexts: dict | None) -> dict[str, np.ndarray]:
    b = len(ticks[0])
    solver.reset(b)
    for i, ctx in (contexts or {}).items():
        solver.set_context(ctx, avatars=i, n_avatars=b)
    out = {k: [] for k in ("root", "posture", "style", "reached", "quat")}
    for i, fr in enumerate(ticks):
        pose = solver.solve(fr)
        out["root"].append(pose.root_pos_m.copy())
        out["posture"].append(pose.posture.copy())
        out["style"].append(pose.kneel_style.copy())
        out["reached"].append(pose.reached.copy())
        if i % QUAT_STRIDE == 0:
            out["quat"].append(quat_from_matrix(pose.local_rot))
    return {k: np.array(v) for k, v in out.items()}
