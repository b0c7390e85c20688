"""Crowds of virtual actors: avatar frames per second solved and encoded, by crowd size.

    python benchmarks/crowd.py [--sizes 1 10 100 1000] [--seconds 2] [--hetero]

The actors replay the bundled 120 Hz walk-and-kneel recording (``avatar_server.offline``)
at different offsets, so they share a skeleton, and are solved in one batched
``NaturalSolver.solve`` call per tick; with ``--hetero`` every actor replays one of the
bundled recordings with its body and its world scaled by its own factor, so each has its
own skeleton, mounts and floor, and they are still solved in one call per tick (a
:class:`~avatar_server.solvers.batch.SkeletonBatch`); all avatars of the tick are then encoded in one
``BatchEncoder.encode`` call (keyframe and delta each, as the daemon does). Prints per crowd size the
solve and encode cost per avatar frame, avatar frames per second (solve + encode, one
core), the ratio against B = 1 measured in the same run, and checks that the batched
results equal solving each of a few actors alone (1e-9) over the ticks run.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.calibration import Mount, stack_mounts  # noqa: E402
from avatar_server.offline import bundled_recordings_dir, solver_inputs  # noqa: E402
from avatar_server.recording.format import read_recording  # noqa: E402
from avatar_server.sensors import SensorFrames  # noqa: E402
from avatar_server.skeleton import Skeleton  # noqa: E402
from avatar_server.solvers.batch import SkeletonBatch  # noqa: E402
from avatar_server.solvers.natural import NaturalSolver  # noqa: E402
from avatar_server.wire import BatchEncoder  # noqa: E402

RECORDING = "cmu_131_01_walk_kneel.avrec"


def take(frames: SensorFrames, idx) -> SensorFrames:
    return SensorFrames(frames.t_s[idx], frames.position_m[idx], frames.orientation_wxyz[idx], frames.valid[idx],
                        frames.grip[idx])


@dataclass
class Actor:
    """One virtual actor: its skeleton, mounts, floor and sensor frames (a recording, scaled)."""

    skeleton: Skeleton
    mounts: dict
    floor_y_m: float
    frames: SensorFrames


def actors(b: int, hetero: bool, frames: int = 600) -> list[Actor]:
    """B actors replaying the walk-and-kneel recording at different offsets (``frames`` of
    it each); with hetero, each replays one of the bundled recordings with its body and its
    world scaled by its own factor (0.9 to 1.1): every actor has a different skeleton,
    mounts and floor."""
    recs = [read_recording(bundled_recordings_dir() / RECORDING)]
    if hetero:
        recs += [read_recording(p) for p in sorted(bundled_recordings_dir().glob("*.avrec")) if p.name != RECORDING]
    base = []
    for rec in recs:
        skel, mounts = solver_inputs(rec.header)
        base.append((skel, mounts, rec.header.floor_y_m, rec.frames()))
    out = []
    for k in range(b):
        skel, mounts, floor, fr = base[k % len(base)]
        s = 0.9 + 0.2 * ((0.618034 * k) % 1.0) if hetero else 1.0
        if hetero:
            skel = skel.with_offsets(skel.offsets_m * s)
            mounts = {r: Mount(m.segment_in_sensor_m * s, m.sensor_from_segment_wxyz) for r, m in mounts.items()}
            fr = SensorFrames(fr.t_s, fr.position_m * s, fr.orientation_wxyz, fr.valid, fr.grip)
        idx = ((37 * k) + np.arange(frames)) % len(fr)
        out.append(Actor(skel, mounts, floor * s, take(fr, idx)))
    return out


class Ticks:
    """The crowd's frames stacked: tick i is every actor's i-th frame (B,)."""

    def __init__(self, crowd: list[Actor]) -> None:
        self.fields = {f: np.stack([getattr(a.frames, f) for a in crowd], axis=1)
                       for f in ("t_s", "position_m", "orientation_wxyz", "valid", "grip")}
        self.n = len(crowd[0].frames)

    def __getitem__(self, i: int) -> SensorFrames:
        return SensorFrames(*(self.fields[f][i] for f in ("t_s", "position_m", "orientation_wxyz", "valid", "grip")))


def make_crowd_solver(crowd: list[Actor], hetero: bool) -> NaturalSolver:
    if not hetero:
        a = crowd[0]
        return NaturalSolver(a.skeleton, a.mounts, a.floor_y_m)
    return NaturalSolver(SkeletonBatch([a.skeleton for a in crowd]), stack_mounts([a.mounts for a in crowd]),
                         np.array([a.floor_y_m for a in crowd]))


def crowd(b: int, seconds: float, check: int, hetero: bool = False) -> dict:
    members = actors(b, hetero)
    pre = Ticks(members)  # a tick's frames: a sample source's work, not timed
    n_pre = pre.n
    solver = make_crowd_solver(members, hetero)
    encoder = BatchEncoder(members[0].skeleton.parents)
    for k, a in enumerate(members):
        encoder.add(k, a.skeleton)
    t_solve = t_enc = 0.0
    ticks = 0
    kept = []
    t_end = time.perf_counter() + seconds
    while ticks < 3 or (time.perf_counter() < t_end and ticks < n_pre):
        fr = pre[ticks]
        t0 = time.perf_counter()
        pose = solver.solve(fr)
        t1 = time.perf_counter()
        encoder.encode(range(b), pose.local_quat(), pose.root_pos_m, fr.t_s, fr.t_s, pose.posture, pose.kneel_style,
                       fr.valid)
        t2 = time.perf_counter()
        t_solve += t1 - t0
        t_enc += t2 - t1
        kept.append((pose.local_rot[:check].copy(), pose.root_pos_m[:check].copy()))
        ticks += 1
    # the same ticks, each checked actor alone
    err = 0.0
    for k in range(min(check, b)):
        a = members[k]
        alone = NaturalSolver(a.skeleton, a.mounts, a.floor_y_m)
        for i in range(ticks):
            p = alone.solve(take(a.frames, [i]))
            err = max(err, float(np.abs(p.local_rot[0] - kept[i][0][k]).max()),
                      float(np.abs(p.root_pos_m[0] - kept[i][1][k]).max()))
    frames_done = ticks * b
    return {"ticks": ticks, "solve_us": t_solve / frames_done * 1e6, "encode_us": t_enc / frames_done * 1e6,
            "tick_ms": (t_solve + t_enc) / ticks * 1e3, "fps": frames_done / (t_solve + t_enc), "err": err}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 100, 1000])
    ap.add_argument("--seconds", type=float, default=2.0, help="time spent per crowd size")
    ap.add_argument("--check", type=int, default=3, help="actors re-solved alone for the equality check")
    ap.add_argument("--hetero", action="store_true",
                    help="every actor a different body (bundled recordings, scaled), still one solve call per tick")
    args = ap.parse_args(argv)
    sizes = sorted(set([1, *args.sizes]))
    res = {b: crowd(b, args.seconds, args.check, args.hetero) for b in sizes}
    what = ("every bundled recording, each actor's body and world scaled by its own factor: B skeletons"
            if args.hetero else f"{RECORDING}, one skeleton")
    print(f"virtual actors replaying {what}, one solve call per tick, one core")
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
