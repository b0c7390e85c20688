"""The wire encoder: the batch encoder against the original one, same process, same frames.

    python benchmarks/encode.py [--batches 1 8 100 1000] [--ticks 200] [--clip NAME]

B avatars replay a bundled recording (the natural solver's poses, solved once up front) at
different offsets. Each tick the *new* path encodes all B avatars in one
``BatchEncoder.encode`` call (as the daemon does), the *old* path calls one
``ReferenceEncoder.encode`` per avatar (the original encoder, avatar_server.wire.reference).
Both produce every avatar's keyframe and delta; the script checks that they are the same
bytes. Printed per B: µs per avatar frame of each (CPU time of this process, and wall
time), the speed ratio old / new, the mean delta and keyframe section sizes, and the
client decoder's cost per avatar frame (ClientDecoder, one client following the stream).
Old and new run alternately tick by tick, so a busy machine slows both alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from avatar_server.offline import bundled_recordings_dir, solve_recording  # noqa: E402
from avatar_server.wire import (  # noqa: E402
    AvatarFrame,
    AvatarInfo,
    BatchEncoder,
    ClientDecoder,
    Hello,
    assemble_frame_message,
    encode_hello,
)
from avatar_server.wire.reference import ReferenceEncoder  # noqa: E402

CLIP = "cmu_131_01_walk_kneel.avrec"


def run(b: int, ticks: int, solved) -> dict:
    skel, pose, lq, t_s = solved
    n = len(pose)
    starts = np.array([(37 * k) % n for k in range(b)])
    new = BatchEncoder(skel.parents)
    for k in range(b):
        new.add(k, skel)
    old = [ReferenceEncoder(skel, k) for k in range(b)]
    dec = ClientDecoder()
    dec.decode(encode_hello(Hello("bench", 0.0, tuple(AvatarInfo.from_skeleton(k, f"a{k}", skel)
                                                       for k in range(min(b, 8))))))
    cpu = {"old": 0.0, "new": 0.0, "dec": 0.0}
    wall = {"old": 0.0, "new": 0.0}
    keys, deltas, decoded = [], [], 0
    for tick in range(ticks + 1):
        idx = (starts + tick) % n
        frames = [AvatarFrame.from_pose(pose, i, float(t_s[i]), float(t_s[i]) + 0.002, local_quat=lq) for i in idx]
        c0, w0 = time.process_time(), time.perf_counter()
        got = new.encode(range(b), lq[idx], pose.root_pos_m[idx], t_s[idx], t_s[idx] + 0.002, pose.posture[idx],
                         pose.kneel_style[idx])
        c1, w1 = time.process_time(), time.perf_counter()
        want = [e.encode(f) for e, f in zip(old, frames, strict=True)]
        c2, w2 = time.process_time(), time.perf_counter()
        for g, w in zip(got, want, strict=True):
            if g.key != w.key or g.delta != w.delta:
                raise SystemExit(f"B={b} tick {tick} avatar {g.avatar_id}: the encoders disagree")
        msg = assemble_frame_message(tick, 0.0, [s.bytes_for(s.frame - 1 if tick else None) for s in got[:8]])
        c3 = time.process_time()
        dec.decode(msg)
        c4 = time.process_time()
        if tick == 0:  # the first tick is all keyframes (and warms caches): not timed
            continue
        cpu["new"] += c1 - c0
        cpu["old"] += c2 - c1
        cpu["dec"] += c4 - c3
        wall["new"] += w1 - w0
        wall["old"] += w2 - w1
        keys += [len(s.key) for s in got]
        deltas += [len(s.delta) for s in got if s.delta is not None]
        decoded += min(b, 8)
    frames_done = ticks * b
    return {"b": b, "ticks": ticks, **{f"cpu_{k}": v / frames_done * 1e6 for k, v in cpu.items() if k != "dec"},
            **{f"wall_{k}": v / frames_done * 1e6 for k, v in wall.items()},
            "dec_us": cpu["dec"] / decoded * 1e6, "key_b": float(np.mean(keys)), "delta_b": float(np.mean(deltas))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 100, 1000])
    ap.add_argument("--ticks", type=int, default=200, help="ticks per batch size (at most 6000 / B)")
    ap.add_argument("--clip", default=CLIP, help="a bundled recording")
    args = ap.parse_args(argv)
    r = solve_recording(bundled_recordings_dir() / args.clip, "natural")
    solved = (r.skeleton, r.pose, r.pose.local_quat(), r.frames.t_s)
    print(f"wire encoder, {args.clip} (natural solver), new = one BatchEncoder call per tick, "
          f"old = one ReferenceEncoder per avatar; identical bytes checked")
    head = (f"{'B':>5} {'ticks':>5} {'old us/frame':>13} {'new us/frame':>13} {'old/new':>8} "
            f"{'(wall old':>10} {'new)':>7} {'delta B':>8} {'key B':>6} {'decode us/frame':>16}")
    print(head)
    print("-" * len(head))
    for b in args.batches:
        ticks = max(3, min(args.ticks, 6000 // b))
        x = run(b, ticks, solved)
        print(f"{b:>5} {ticks:>5} {x['cpu_old']:>13.1f} {x['cpu_new']:>13.1f} {x['cpu_old'] / x['cpu_new']:>7.1f}x "
              f"{x['wall_old']:>10.1f} {x['wall_new']:>7.1f} {x['delta_b']:>8.1f} {x['key_b']:>6.1f} "
              f"{x['dec_us']:>16.1f}")
    print("us per avatar frame: CPU time of this process (wall time in brackets); ratio on CPU time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
