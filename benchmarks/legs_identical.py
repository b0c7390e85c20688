"""Check that the natural legs give the same results as a reference run (a speed refactor
must not change them): ``dump`` writes every leg output to an .npz, ``compare`` re-runs and
prints the largest difference per array.

    python benchmarks/legs_identical.py dump OUT.npz
    python benchmarks/legs_identical.py compare REF.npz

Covered: live ticks (NaturalSolver.solve, B = 1 and 8, staggered starts, context kneels
switched on and off for some avatars) on the bundled recordings, and NaturalLegs.solve_sequence
on dev clips (with and without a context schedule).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.calibration import segment_frames  # noqa: E402
from avatar_server.mocap.actor import actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402
from avatar_server.offline import bundled_recordings_dir, solver_inputs  # noqa: E402
from avatar_server.recording.format import read_recording  # noqa: E402
from avatar_server.sensors import Role, SensorFrames  # noqa: E402
from avatar_server.skeleton import BodyDimensions, build_skeleton  # noqa: E402
from avatar_server.solvers import make_solver  # noqa: E402
from avatar_server.solvers.legs import LegGeometry  # noqa: E402
from avatar_server.solvers.natural_legs import NaturalLegs  # noqa: E402
from avatar_server.transforms import axis_rotation  # noqa: E402

CLIPS = ("cmu_131_01", "accad_female1_a08_crouchtolie", "accad_male1_a10_lietocrouch", "bandai2_run_youthful_001",
         "bandai2_walk-turn-left_normal_001", "accad_male1_b24_walktocrouch", "cmu_75_17")
DEV = Path("/work/shared/mocap/dev")
FIELDS = ("local", "root_pos", "ball", "knee", "thigh_rot", "lower_rot", "hip")


def _sol_arrays(prefix, sol, posture, style, out):
    for f in FIELDS:
        out[f"{prefix}/{f}"] = np.asarray(getattr(sol, f)).copy()
    out[f"{prefix}/posture"] = np.asarray(posture).copy()
    out[f"{prefix}/style"] = np.asarray(style).copy()


def live(out: dict) -> None:
    for path in sorted(bundled_recordings_dir().glob("*.avrec")):
        rec = read_recording(path)
        fr = rec.frames()
        skel, mounts = solver_inputs(rec.header)
        n = len(fr)
        for b in (1, 8):
            solver = make_solver("natural", skel, mounts, rec.header.floor_y_m)
            starts = np.array([(37 * k) % n for k in range(b)])
            rows = {}
            legs_solve = solver.legs.solve

            def spy(*a, _rows=rows, legs_solve=legs_solve):
                res = legs_solve(*a)
                _rows.setdefault("r", []).append(res)
                return res

            solver.legs.solve = spy
            locs, roots = [], []
            ticks = min(n, 1500)
            for i in range(ticks):
                if b == 8 and i % 300 == 0:  # context kneels on and off for some avatars
                    ctx = (i // 300) % 3
                    solver.set_context({"casualty_nearby": ctx == 1, "weapon_drawn": ctx == 2},
                                       avatars=slice(0, 4), n_avatars=b)
                idx = (starts + i) % n
                f = SensorFrames(fr.t_s[idx], fr.position_m[idx],
                                 fr.orientation_wxyz[idx], fr.valid[idx], fr.grip[idx])
                pose = solver.solve(f)
                locs.append(pose.local_rot.copy())
                roots.append(pose.root_pos_m.copy())
            key = f"live/{path.stem}/B{b}"
            out[f"{key}/pose_local"] = np.stack(locs)
            out[f"{key}/pose_root"] = np.stack(roots)
            for f in FIELDS:
                out[f"{key}/{f}"] = np.stack([getattr(r[0], f) for r in rows["r"]])
            out[f"{key}/posture"] = np.stack([r[1] for r in rows["r"]])
            out[f"{key}/style"] = np.stack([r[2] for r in rows["r"]])
            print(key, ticks, "ticks", flush=True)


def sequences(out: dict) -> None:
    for name in CLIPS:
        actor = actor_from_clip(load_bvh(DEV / f"{name}.bvh"), name=name)
        geom = LegGeometry(build_skeleton(actor.body))
        seg_rot, seg_pos = segment_frames(actor.frames, actor.mounts)
        rot, pos, t = seg_rot[:, Role.PELVIS], seg_pos[:, Role.PELVIS], actor.frames.t_s
        n = len(t)
        for tag, ctx in (("none", np.full(n, -1)), ("ctx", (np.arange(n) // 150) % 3 - 1)):
            legs = NaturalLegs(geom)
            sol, posture, style = legs.solve_sequence(rot, pos, actor.floor_y_m, t, ctx)
            _sol_arrays(f"seq/{name}/{tag}", sol, posture, style, out)
        print("seq", name, n, "frames", flush=True)


def random_paths(out: dict) -> None:
    """Random pelvis paths (tilted, lying, repeated and backwards timestamps, context changes)."""
    geom = LegGeometry(build_skeleton(BodyDimensions(height=1.75)))
    for seed in range(4):
        rng = np.random.default_rng(seed)
        n = 400
        pos = np.cumsum(rng.normal(0, 0.03, (n, 3)), axis=0) + geom.skeleton.offsets_m[0]
        pos[:, 1] = np.clip(pos[:, 1], -0.1, 1.4)
        rot = axis_rotation("y", np.cumsum(rng.normal(0, 0.1, n))) @ axis_rotation("x", rng.normal(0, 0.6, n))
        t = np.cumsum(rng.uniform(0, 2 / 60, n))
        t[rng.integers(0, n, 10)] = t[0]
        ctx = rng.integers(-1, 2, n)
        sol, posture, style = NaturalLegs(geom).solve_sequence(rot, pos, 0.0, t, ctx)
        _sol_arrays(f"random/{seed}", sol, posture, style, out)
        legs = NaturalLegs(geom)  # the same path as live ticks of 4 avatars at offsets
        legs.reset(4)
        ticks = []
        for i in range(n):
            j = (np.arange(4) * 50 + i) % n
            ticks.append(legs.solve(rot[j], pos[j], 0.0, t[j], ctx[j]))
        for f in FIELDS:
            out[f"random/{seed}/B4/{f}"] = np.stack([getattr(r[0], f) for r in ticks])
        out[f"random/{seed}/B4/posture"] = np.stack([r[1] for r in ticks])
        out[f"random/{seed}/B4/style"] = np.stack([r[2] for r in ticks])


def main() -> None:
    mode, path = sys.argv[1], sys.argv[2]
    out: dict = {}
    live(out)
    sequences(out)
    random_paths(out)
    if mode == "dump":
        np.savez_compressed(path, **out)
        print("wrote", len(out), "arrays to", path)
        return
    ref = np.load(path)
    worst = 0.0
    assert set(ref.files) == set(out), set(ref.files) ^ set(out)
    for k in sorted(out):
        a, r = out[k], ref[k]
        assert a.shape == r.shape, (k, a.shape, r.shape)
        d = float(np.max(np.abs(a.astype(float) - r.astype(float)))) if a.size else 0.0
        worst = max(worst, d)
        if d > 1e-12:
            print("DIFF", k, d)
    print(f"max abs difference over {len(out)} arrays: {worst:.3g}")
    sys.exit(0 if worst <= 1e-12 else 1)


if __name__ == "__main__":
    main()
