"""Crowds of virtual actors: avatar frames per second solved and encoded, by crowd size.

    python benchmarks/crowd.py [--sizes 1 10 100 1000] [--seconds 2]

The actors replay the bundled 120 Hz walk-and-kneel recording (``avatar_server.offline``)
at different offsets, so they share a skeleton and are solved in one batched
``NaturalSolver.solve`` call per tick; all avatars of the tick are then encoded in one
``BatchEncoder.encode`` call (keyframe and delta each, as the daemon does). Prints per crowd size the
solve and encode cost per avatar frame, avatar frames per second (solve + encode, one
core), the ratio against B = 1 measured in the same run, and checks that the batched
results equal solving each of a few actors alone (1e-9) over the ticks run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.offline import bundled_recordings_dir, solver_inputs  # noqa: E402
from avatar_server.recording.format import read_recording  # noqa: E402
from avatar_server.sensors import SensorFrames  # noqa: E402
from avatar_server.solvers.natural import NaturalSolver  # noqa: E402
from avatar_server.wire import BatchEncoder  # noqa: E402

RECORDING = "cmu_131_01_walk_kneel.avrec"


def take(frames: SensorFrames, idx) -> SensorFrames:
    return SensorFrames(frames.t_s[idx], frames.position_m[idx], frames.orientation_wxyz[idx], frames.valid[idx],
                        frames.grip[idx])


def crowd(b: int, seconds: float, check: int) -> dict:
    rec = read_recording(bundled_recordings_dir() / RECORDING)
    frames = rec.frames()
    skel, mounts = solver_inputs(rec.header)
    n = len(frames)
    starts = np.array([(37 * k) % n for k in range(b)])
    solver = NaturalSolver(skel, mounts, rec.header.floor_y_m)
    encoder = BatchEncoder(skel.parents)
    for k in range(b):
        encoder.add(k, skel)
    t_solve = t_enc = 0.0
    ticks = 0
    kept = []
    t_end = time.perf_counter() + seconds
    while ticks < 3 or time.perf_counter() < t_end:
        fr = take(frames, (starts + ticks) % n)
        t0 = time.perf_counter()
        pose = solver.solve(fr)
        t1 = time.perf_counter()
        encoder.encode(range(b), pose.local_quat(), pose.root_pos_m, fr.t_s, fr.t_s, pose.posture, pose.kneel_style,
                       fr.valid)
        t2 = time.perf_counter()
        t_solve += t1 - t0
        t_enc += t2 - t1
        kept.append(pose.local_rot[:check].copy())
        ticks += 1
    # the same ticks, each checked actor alone
    err = 0.0
    for k in range(min(check, b)):
        alone = NaturalSolver(skel, mounts, rec.header.floor_y_m)
        for i in range(ticks):
            p = alone.solve(take(frames, [(starts[k] + i) % n]))
            err = max(err, float(np.abs(p.local_rot[0] - kept[i][k]).max()))
    frames_done = ticks * b
    return {"ticks": ticks, "solve_us": t_solve / frames_done * 1e6, "encode_us": t_enc / frames_done * 1e6,
            "tick_ms": (t_solve + t_enc) / ticks * 1e3, "fps": frames_done / (t_solve + t_enc), "err": err}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 100, 1000])
    ap.add_argument("--seconds", type=float, default=2.0, help="time spent per crowd size")
    ap.add_argument("--check", type=int, default=3, help="actors re-solved alone for the equality check")
    args = ap.parse_args(argv)
    sizes = sorted(set([1, *args.sizes]))
    res = {b: crowd(b, args.seconds, args.check) for b in sizes}
    print(f"virtual actors replaying {RECORDING}, one skeleton, one solve call per tick, one core")
    print(f"{'actors':>7} {'ticks':>6} {'ms/tick':>9} {'solve us/frame':>15} {'encode us/frame':>16} "
          f"{'avatar frames/s':>16} {'vs B=1':>7} {'max |batched - alone|':>22}")
    for b in sizes:
        r = res[b]
        print(f"{b:>7} {r['ticks']:>6} {r['tick_ms']:>9.2f} {r['solve_us']:>15.1f} {r['encode_us']:>16.1f} "
              f"{r['fps']:>16.0f} {r['fps'] / res[1]['fps']:>6.1f}x {r['err']:>22.1e}")
    bad = [b for b in sizes if res[b]["err"] > 1e-9]
    if bad:
        print(f"batched results differ from solving alone beyond 1e-9 for crowds {bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
