"""The live tick path's reference results on the bundled recordings, for
tests/test_batching.py: ``python tests/tick_reference.py`` records
tests/data/tick_reference.npz (done once before the batching work, with the solver as
it was; re-record only for a documented change of results).

Scenarios (each solved tick by tick through ``NaturalSolver.solve``):
- each bundled recording alone (B = 1), every frame;
- the walk-and-kneel recording as B = 3 avatars of one skeleton, started 0, 150 and 300
  frames in, the third with the firing-kneel context, for 400 ticks.
Stored per tick: root position, posture, kneel style, reached; local rotations as
quaternions every ``QUAT_STRIDE`` ticks (keeps the file small)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avatar_server.offline import bundled_recordings_dir, solver_inputs
from avatar_server.recording.format import read_recording
from avatar_server.sensors import SensorFrames
from avatar_server.solvers.natural import NaturalSolver
from avatar_server.transforms import quat_from_matrix

REFERENCE = Path(__file__).resolve().parent / "data" / "tick_reference.npz"
RECORDINGS = ("cmu_131_01_walk_kneel.avrec", "cmu_139_16_get_up.avrec", "cmu_75_17_sit.avrec")
QUAT_STRIDE = 5
BATCH_STARTS = (0, 150, 300)
BATCH_TICKS = 400


def load(name: str):
    rec = read_recording(bundled_recordings_dir() / name)
    skel, mounts = solver_inputs(rec.header)
    return rec.frames(), skel, mounts, rec.header.floor_y_m


def take(frames: SensorFrames, idx) -> SensorFrames:
    return SensorFrames(frames.t_s[idx], frames.position_m[idx], frames.orientation_wxyz[idx], frames.valid[idx],
                        frames.grip[idx])


def scenarios():
    """Yields (name, solver, list of per-tick frame batches)."""
    for name in RECORDINGS:
        frames, skel, mounts, floor = load(name)
        yield name, NaturalSolver(skel, mounts, floor), [take(frames, [i]) for i in range(len(frames))], None
    frames, skel, mounts, floor = load(RECORDINGS[0])
    ticks = [take(frames, [s + i for s in BATCH_STARTS]) for i in range(BATCH_TICKS)]
    yield "batch3", NaturalSolver(skel, mounts, floor), ticks, {2: {"weapon_drawn": True}}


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


def record() -> None:
    data = {}
    for name, solver, ticks, ctx in scenarios():
        for k, v in run(solver, ticks, ctx).items():
            data[f"{name}/{k}"] = v
    REFERENCE.parent.mkdir(exist_ok=True)
    np.savez_compressed(REFERENCE, **data)
    print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    record()
