"""Check that a speed refactor leaves the solvers' results unchanged.

    PYTHONPATH=OLD_TREE python benchmarks/same_results.py dump REF.npz
    PYTHONPATH=NEW_TREE python benchmarks/same_results.py compare REF.npz [--tol 1e-12]

``dump`` runs, with whichever avatar_server is importable, live ticks (B = 1, 8 and 1000
avatars, some samples made invalid or NaN) of the natural and paper solvers on the
bundled recordings, ``solve_sequence`` of both solvers on a few clips of
/work/shared/mocap/dev, forward kinematics of every pose, and the stages alone
(segment frames, held samples, fingers, both arms) on random inputs; ``compare`` runs
the same and prints the largest absolute difference per output against the dump.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from avatar_server.calibration import segment_frames, typical_mounts
from avatar_server.offline import bundled_recordings_dir, solver_inputs
from avatar_server.recording.format import read_recording
from avatar_server.sensors import SensorFrames
from avatar_server.skeleton import build_skeleton, forward_kinematics
from avatar_server.solvers import make_solver
from avatar_server.solvers.fingers import BothHands, HandGeometry, solve_both_hands, solve_fingers
from avatar_server.solvers.inputs import HeldSamples, hold_invalid
from avatar_server.transforms import matrix_from_rotvec

DEV = Path("/work/shared/mocap/dev")
CLIPS = ("accad_female1_a05_pickupbox.bvh", "bandai1_punch_normal_001.bvh",
         "bandai2_raise-up-both-hands_elderly_001.bvh", "cmu_01_01.bvh")
TICKS = {1: 120, 8: 60, 1000: 4}


def spoil(frames: SensorFrames, rng: np.random.Generator) -> SensorFrames:
    """A copy with a few samples invalid, NaN or with a NaN grip."""
    pos, ori, valid, grip = (a.copy() for a in (frames.position_m, frames.orientation_wxyz, frames.valid, frames.grip))
    n = len(frames)
    for _ in range(max(1, n // 50)):
        i, r = rng.integers(1, n), rng.integers(4)
        kind = rng.integers(3)
        if kind == 0:
            valid[i, r] = False
        elif kind == 1:
            pos[i, r, rng.integers(3)] = np.nan
        else:
            ori[i, r] = np.nan
        if rng.random() < 0.3:
            grip[i, rng.integers(2)] = np.nan
    return SensorFrames(frames.t_s, pos, ori, valid, grip)


def take(fr: SensorFrames, idx: np.ndarray) -> SensorFrames:
    return SensorFrames(fr.t_s[idx], fr.position_m[idx], fr.orientation_wxyz[idx], fr.valid[idx], fr.grip[idx])


def pose_arrays(key: str, pose, skel, out: dict) -> None:
    out[f"{key}/local"] = pose.local_rot
    out[f"{key}/root"] = pose.root_pos_m
    out[f"{key}/reached"] = pose.reached
    out[f"{key}/posture"] = pose.posture
    wr, wp = forward_kinematics(skel, pose.local_rot, pose.root_pos_m)
    out[f"{key}/fk_rot"], out[f"{key}/fk_pos"] = wr, wp


def run() -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    rng = np.random.default_rng(3)
    for path in sorted(bundled_recordings_dir().glob("*.avrec")):
        rec = read_recording(path)
        clean = rec.frames()
        fr = spoil(clean, rng)
        skel, mounts = solver_inputs(rec.header)
        n = len(fr)
        for name in ("natural", "paper"):
            for b, ticks in TICKS.items():
                solver = make_solver(name, skel, mounts, rec.header.floor_y_m)
                starts = (37 * np.arange(b)) % n
                acc: dict[str, list] = {}
                for i in range(ticks):
                    # the first tick clean: a solver needs one valid sample of each sensor to start
                    pose = solver.solve(take(clean if i == 0 else fr, (starts + 150 + 3 * i) % n))
                    one: dict[str, np.ndarray] = {}
                    pose_arrays("x", pose, skel, one)
                    for k, v in one.items():
                        acc.setdefault(k, []).append(v)
                for k, v in acc.items():
                    out[f"{path.stem}/{name}/live{b}/{k[2:]}"] = np.stack(v)
            solver = make_solver(name, skel, mounts, rec.header.floor_y_m)
            pose_arrays(f"{path.stem}/{name}/seq", solver.solve_sequence(fr), skel, out)
    from avatar_server.mocap.actor import actor_from_clip
    from avatar_server.mocap.bvh import load_bvh
    for clip in CLIPS:
        actor = actor_from_clip(load_bvh(DEV / clip))
        skel = build_skeleton(actor.body)
        for name in ("natural", "paper"):
            solver = make_solver(name, skel, actor.mounts, actor.floor_y_m)
            pose_arrays(f"{clip}/{name}/seq", solver.solve_sequence(actor.frames), skel, out)
    # the stages alone on random inputs, small and large
    skel = build_skeleton()
    hands = BothHands((HandGeometry(skel, "l"), HandGeometry(skel, "r")))
    mounts = typical_mounts()
    for b in (1, 3, 8, 100, 1000):
        q = rng.normal(size=(b, 4, 4))
        fr = SensorFrames(np.arange(b) * 0.01, rng.normal(size=(b, 4, 3)), q, rng.random((b, 4)) > 0.2,
                          rng.uniform(-0.2, 1.2, (b, 2)))
        fr.grip[0, 0] = np.nan
        rot, pos = segment_frames(fr, mounts)
        out[f"seg{b}/rot"], out[f"seg{b}/pos"] = rot, pos
        held = HeldSamples()
        for t in range(3):
            q = rng.normal(size=(b, 4, 4))
            q[rng.random((b, 4)) < 0.1] = np.nan
            p = rng.normal(size=(b, 4, 3))
            p[rng.random((b, 4, 3)) < 0.05] = np.inf
            g = rng.uniform(0, 1, (b, 2))
            g[rng.random((b, 2)) < 0.2] = np.nan
            f = SensorFrames(np.full(b, t * 0.01), p, q, rng.random((b, 4)) > 0.1, g)
            if t == 0:
                f.valid[:] = True
                f.position_m[~np.isfinite(f.position_m)] = 0.0
                f.orientation_wxyz[~np.isfinite(f.orientation_wxyz)] = 1.0
            m = held.update(f)
            for k, v in (("pos", m.position_m), ("ori", m.orientation_wxyz), ("valid", m.valid), ("grip", m.grip)):
                out[f"held{b}/{t}/{k}"] = v
        local = np.broadcast_to(np.eye(3), (b, skel.n_joints, 3, 3)).copy()
        solve_both_hands(hands, fr.grip, local)
        out[f"hands{b}"] = local.copy()
        solve_fingers(hands.hands[1], fr.grip[:, 1], local)
        out[f"fingers{b}"] = local
        lr = matrix_from_rotvec(rng.normal(size=(b, skel.n_joints, 3)))
        root = rng.normal(size=(b, 3))
        out[f"fk{b}/rot"], out[f"fk{b}/pos"] = forward_kinematics(skel, lr, root)
        out[f"fk{b}/q"] = forward_kinematics(skel, rng.normal(size=(b, skel.n_joints, 4)), root)[1]
    out["fk_single"] = forward_kinematics(skel, lr[0], root[0])[1]
    full = SensorFrames(np.arange(50) * 0.01, rng.normal(size=(50, 4, 3)), rng.normal(size=(50, 4, 4)),
                        rng.random((50, 4)) > 0.3, rng.uniform(0, 1, (50, 2)))
    full.valid[7] = True
    h = hold_invalid(full)
    out["hold/pos"], out["hold/ori"], out["hold/valid"] = h.position_m, h.orientation_wxyz, h.valid
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("dump", "compare"))
    ap.add_argument("path")
    ap.add_argument("--tol", type=float, default=1e-12)
    a = ap.parse_args()
    got = run()
    if a.mode == "dump":
        np.savez_compressed(a.path, **got)
        print(f"{len(got)} arrays written to {a.path}")
        return 0
    ref = np.load(a.path)
    worst, bad = 0.0, []
    for k in ref.files:
        r, g = ref[k], got[k]
        if r.shape != g.shape:
            bad.append(f"{k}: shape {r.shape} != {g.shape}")
            continue
        if r.dtype == bool or r.dtype.kind in "iu":
            if not np.array_equal(r, g):
                bad.append(f"{k}: differs")
            continue
        if not np.array_equal(np.isnan(r), np.isnan(g)):
            bad.append(f"{k}: NaNs differ")
            continue
        d = float(np.nanmax(np.abs(r - g))) if r.size else 0.0
        worst = max(worst, d)
        if d > a.tol:
            bad.append(f"{k}: max |diff| {d:.3g}")
    print(f"{len(ref.files)} arrays compared; max |new - old| = {worst:.3g}")
    for b in bad:
        print("  " + b)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
