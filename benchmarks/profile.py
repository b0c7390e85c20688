"""Where one live tick's time goes, stage by stage, for B avatars.

    python benchmarks/profile.py [--batches 1 8 100] [--ticks 200] [--hetero]

B avatars replay the bundled 120 Hz walk-and-kneel recording at different offsets
(``--hetero``: each avatar with its own skeleton, a spread of heights, solved in one
call) and go through the daemon's path: parse (samples into the newest-sample holders,
then stacked into the tick's frames), solve (``NaturalSolver.solve``, split into
calibrate and offset, legs, spine, arms, fingers and the rest), forward kinematics,
encode (every avatar in one ``BatchEncoder.encode`` call) and send (the frame message assembled). The
solver's stages are timed by wrapping the functions ``NaturalSolver.solve`` calls, so
the table follows the real code. Prints ms per tick and µs per avatar frame per stage,
and per avatar frame the ratio against B = 1 measured in the same run.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.calibration import stack_mounts  # noqa: E402
from avatar_server.daemon.scene import LatestInput  # noqa: E402
from avatar_server.offline import bundled_recordings_dir, solver_inputs  # noqa: E402
from avatar_server.recording.format import read_recording  # noqa: E402
from avatar_server.sensors import Role, SensorFrames, SensorSample  # noqa: E402
from avatar_server.skeleton import BodyDimensions, build_skeleton, forward_kinematics  # noqa: E402
from avatar_server.solvers import natural as natural_mod  # noqa: E402
from avatar_server.solvers.batch import SkeletonBatch  # noqa: E402
from avatar_server.solvers.natural import NaturalSolver  # noqa: E402
from avatar_server.wire import BatchEncoder, assemble_frame_message  # noqa: E402

RECORDING = "cmu_131_01_walk_kneel.avrec"
# functions of avatar_server.solvers.natural timed as stages (name in that module -> stage)
SOLVER_STAGES = {
    "segment_frames": "calibrate+offset",
    "segment_frames_batch": "calibrate+offset",
    "_merge_valid": "calibrate+offset",
    "hold_invalid": "calibrate+offset",
    "solve_spine_natural": "spine",
    "solve_arm_natural": "arms",
    "solve_arms_natural": "arms",
    "solve_fingers": "fingers",
    "solve_both_hands": "fingers",
}
ORDER = ("parse", "calibrate+offset", "legs", "spine", "arms", "fingers", "solve other", "forward kinematics",
         "encode", "send")


class Timers:
    def __init__(self) -> None:
        self.s: dict[str, float] = defaultdict(float)

    def wrap(self, stage: str, fn):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.s[stage] += time.perf_counter() - t0
        return timed


def install(timers: Timers, solver: NaturalSolver) -> None:
    for name, stage in SOLVER_STAGES.items():
        if hasattr(natural_mod, name):
            setattr(natural_mod, name, timers.wrap(stage, getattr(natural_mod, name)))
    solver.legs.solve = timers.wrap("legs", solver.legs.solve)


def uninstall(saved: dict) -> None:
    for name, fn in saved.items():
        setattr(natural_mod, name, fn)


def samples_of(frames: SensorFrames, i: int) -> list[SensorSample]:
    return [SensorSample(r, frames.position_m[i, r], frames.orientation_wxyz[i, r], float(frames.t_s[i]),
                         bool(frames.valid[i, r]), float(frames.grip[i, r - 2]) if r >= 2 else None)
            for r in Role]


def stack(lat: list[LatestInput]) -> SensorFrames:
    b = len(lat)
    return SensorFrames(np.array([x.newest_t_s for x in lat]), np.stack([x.position_m for x in lat]),
                        np.stack([x.orientation_wxyz for x in lat]), np.stack([x.valid for x in lat]).reshape(b, 4),
                        np.stack([x.grip for x in lat]).reshape(b, 2))


def profile(b: int, ticks: int, hetero: bool) -> dict[str, float]:
    """Seconds per tick of each stage."""
    rec = read_recording(bundled_recordings_dir() / RECORDING)
    frames = rec.frames()
    skel, mounts = solver_inputs(rec.header)
    if hetero:
        skels = [build_skeleton(replace(rec.header.body or BodyDimensions(), height=1.5 + 0.4 * k / max(b - 1, 1)))
                 for k in range(b)]
        solver = NaturalSolver(SkeletonBatch(skels), stack_mounts([mounts] * b), rec.header.floor_y_m)
    else:
        skels = [skel] * b
        solver = NaturalSolver(skel, mounts, rec.header.floor_y_m)
    n = len(frames)
    starts = [(37 * k) % n for k in range(b)]
    lat = [LatestInput() for _ in range(b)]
    encoder = BatchEncoder(skel.parents)
    for k in range(b):
        encoder.add(k, skels[k])
    saved = {k: getattr(natural_mod, k) for k in SOLVER_STAGES if hasattr(natural_mod, k)}
    timers = Timers()
    warm = 20
    prev_sections: list | None = None
    try:
        install(timers, solver)
        for tick in range(warm + ticks):
            if tick == warm:
                timers.s.clear()
            idx = [(s + tick) % n for s in starts]
            samples = [samples_of(frames, i) for i in idx]  # what the sources deliver (not timed)
            t0 = time.perf_counter()
            for x, ss in zip(lat, samples, strict=True):
                for s in ss:
                    x.update(s)
            fr = stack(lat)
            t1 = time.perf_counter()
            pose = solver.solve(fr)
            t2 = time.perf_counter()
            if hetero:
                for k in range(b):
                    forward_kinematics(skels[k], pose.local_rot[k], pose.root_pos_m[k])
            else:
                forward_kinematics(skel, pose.local_rot, pose.root_pos_m)
            t3 = time.perf_counter()
            sections = encoder.encode(range(b), pose.local_quat(), pose.root_pos_m, fr.t_s, fr.t_s, pose.posture,
                                      pose.kneel_style, fr.valid)
            t4 = time.perf_counter()
            last = None if prev_sections is None else sections[0].frame - 1
            assemble_frame_message(tick, 0.0, [s.bytes_for(last) for s in sections])
            prev_sections = sections
            t5 = time.perf_counter()
            for stage, dt in (("parse", t1 - t0), ("solve", t2 - t1), ("forward kinematics", t3 - t2),
                              ("encode", t4 - t3), ("send", t5 - t4)):
                timers.s[stage] += dt
    finally:
        uninstall(saved)
    out = {k: v / ticks for k, v in timers.s.items()}
    inner = sum(out.get(k, 0.0) for k in ("calibrate+offset", "legs", "spine", "arms", "fingers"))
    out["solve other"] = out.pop("solve") - inner
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 100])
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--hetero", action="store_true", help="a different skeleton per avatar, one call")
    args = ap.parse_args(argv)
    batches = sorted(set([1, *args.batches]))
    res = {b: profile(b, max(10, args.ticks if b <= 100 else args.ticks // 5), args.hetero) for b in batches}
    head = f"{'stage':<20}" + "".join(f"{f'B={b} ms/tick':>15}{'us/avatar':>11}" for b in batches)
    print(f"one live tick, {'one skeleton per avatar' if args.hetero else 'one skeleton'}, bundled {RECORDING}")
    print(head)
    print("-" * len(head))
    for stage in ORDER:
        print(f"{stage:<20}" + "".join(f"{res[b].get(stage, 0.0) * 1e3:>15.3f}{res[b].get(stage, 0.0) * 1e6 / b:>11.1f}"
                                        for b in batches))
    totals = {b: sum(res[b].values()) for b in batches}
    solve = {b: sum(res[b].get(s, 0.0) for s in ORDER[1:7]) for b in batches}
    print("-" * len(head))
    print(f"{'solve total':<20}" + "".join(f"{solve[b] * 1e3:>15.3f}{solve[b] * 1e6 / b:>11.1f}" for b in batches))
    print(f"{'tick total':<20}" + "".join(f"{totals[b] * 1e3:>15.3f}{totals[b] * 1e6 / b:>11.1f}" for b in batches))
    print("per avatar frame vs B=1 (same run): " + ", ".join(
        f"B={b} x{(totals[1]) / (totals[b] / b):.1f} faster ({b / totals[b]:.0f} avatar frames/s)" for b in batches))
    return 0


if __name__ == "__main__":
    sys.exit(main())
