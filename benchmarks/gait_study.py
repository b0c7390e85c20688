"""Offline study of the natural legs on the dev clips: the numbers behind the stepping
rules of NaturalLegParams (avatar_server/solvers/natural_legs.py).

    python benchmarks/gait_study.py [--clips DIR] [--cache FILE] [--trace CLIP] [--set name=value ...]

For every clip the natural and the paper solvers run once (everything but the legs is
independent of the leg parameters); then the natural legs run alone with the given
parameters and their knees, ankles and toes replace the solved ones. Printed: per clip
and per kind of motion the knee / ankle / toe / MPJPE errors (cm), foot skating (cm/s,
toes, while the true foot is planted) and the jitter ratio (solved / true), against the
paper; and, with --trace, a frame-by-frame print of one clip: the pelvis height and
sideways sway, the true toe heights and contacts against the solved toes' lift, the
ankle errors and the knee bends (true / solved), to see the gait phase.
Benchmark code: it may read ground truth; the solver never does.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from accuracy import kind_of  # noqa: E402

from avatar_server.calibration import segment_frames  # noqa: E402
from avatar_server.evaluate import solve_actor  # noqa: E402
from avatar_server.evaluation.metrics import foot_contact_mask, foot_skating_cm_s, jitter_m_s3, mpjpe_cm  # noqa: E402
from avatar_server.mocap.actor import EVAL_POINTS, actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402
from avatar_server.sensors import Role  # noqa: E402
from avatar_server.skeleton import build_skeleton  # noqa: E402
from avatar_server.solvers.legs import LegGeometry  # noqa: E402
from avatar_server.solvers.natural_legs import NaturalLegParams, NaturalLegs  # noqa: E402
from avatar_server.solvers.natural_legs_ik import body_frame  # noqa: E402

IX = {n: i for i, n in enumerate(EVAL_POINTS)}
LEG_POINTS = [IX[n] for n in ("l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe")]
GROUPS = {"knees": ("l_knee", "r_knee"), "ankles": ("l_ankle", "r_ankle"), "toes": ("l_toe", "r_toe")}


@dataclasses.dataclass
class Clip:
    name: str
    kind: str
    dt: float
    floor_y: float
    truth: np.ndarray  # (F, P, 3)
    natural: np.ndarray  # (F, P, 3) full natural solve (default parameters)
    paper: np.ndarray  # (F, P, 3)
    root_rot: np.ndarray
    root_pos: np.ndarray
    t_s: np.ndarray
    geom: LegGeometry


def load_clips(clip_dir: Path, cache: Path) -> list[Clip]:
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    clips = []
    for path in sorted(clip_dir.glob("*.bvh")):
        actor = actor_from_clip(load_bvh(path), name=path.stem)
        nat = solve_actor(actor, "natural").points
        pap = solve_actor(actor, "paper").points
        seg_rot, seg_pos = segment_frames(actor.frames, _mounts(actor))
        clips.append(Clip(path.stem, kind_of(path.stem), actor.truth.frame_time_s, actor.floor_y_m,
                          actor.truth.points, nat, pap, seg_rot[:, Role.PELVIS], seg_pos[:, Role.PELVIS],
                          actor.frames.t_s, LegGeometry(build_skeleton(actor.body))))
    cache.write_bytes(pickle.dumps(clips))
    return clips


def _mounts(actor):
    return actor.mounts


def solve_legs(c: Clip, params: NaturalLegParams):
    legs = NaturalLegs(c.geom, params)
    sol, posture, _ = legs.solve_sequence(c.root_rot, c.root_pos, c.floor_y, c.t_s, np.full(len(c.t_s), -1))
    ankle = sol.knee + np.einsum("nkij,kj->nki", sol.lower_rot, c.geom.shank)
    pts = c.natural.copy()
    pts[:, [IX["l_knee"], IX["r_knee"]]] = sol.knee
    pts[:, [IX["l_ankle"], IX["r_ankle"]]] = ankle
    pts[:, [IX["l_toe"], IX["r_toe"]]] = sol.ball
    return pts, sol, posture


def metrics(c: Clip, pts: np.ndarray) -> dict[str, float]:
    out = {g: mpjpe_cm(pts, c.truth, [IX[n] for n in names]) for g, names in GROUPS.items()}
    out["mpjpe"] = mpjpe_cm(pts, c.truth)
    feet = [IX["l_toe"], IX["r_toe"]]
    contact = foot_contact_mask(c.truth[:, feet], c.dt, c.floor_y)
    out["skating"] = foot_skating_cm_s(pts[:, feet], contact, c.dt)
    out["jit"] = jitter_m_s3(pts, c.dt)
    out["jit_true"] = jitter_m_s3(c.truth, c.dt)
    return out


COLS = ("knees", "ankles", "toes", "mpjpe", "skating")


def summarize(rows: dict[str, dict[str, float]], clips: list[Clip]) -> dict[str, dict[str, float]]:
    kinds = {"all": [c.name for c in clips]}
    for c in clips:
        kinds.setdefault(c.kind, []).append(c.name)
    out = {}
    for k, names in kinds.items():
        m = {col: float(np.mean([rows[n][col] for n in names])) for col in COLS}
        jit = np.mean([rows[n]["jit"] for n in names])
        m["jitter_ratio"] = float(jit / np.mean([rows[n]["jit_true"] for n in names]))
        out[k] = m
    return out


def evaluate(clips: list[Clip], params: NaturalLegParams) -> tuple[dict, dict, float]:
    rows = {}
    t0 = time.perf_counter()
    frames = 0
    for c in clips:
        pts, _, _ = solve_legs(c, params)
        rows[c.name] = metrics(c, pts)
        frames += len(pts)
    return rows, summarize(rows, clips), 1e3 * (time.perf_counter() - t0) / frames


def print_summary(title: str, summ: dict) -> None:
    print(f"{title:<14}" + "".join(f"{c:>9}" for c in (*COLS, "jit_x")))
    for k in ("all", "locomotion", "gestures", "crouch_floor"):
        if k in summ:
            m = summ[k]
            print(f"  {k:<12}" + "".join(f"{m[c]:9.2f}" for c in COLS) + f"{m['jitter_ratio']:9.2f}")


def trace(c: Clip, params: NaturalLegParams, every: int = 1) -> None:
    """Frame by frame: pelvis height / sway, true and solved toe heights, ankle errors."""
    pts, sol, _ = solve_legs(c, params)
    yaw, _, left = body_frame(c.root_rot)
    pel = c.truth[:, IX["pelvis"]]
    vel = np.gradient(pel, c.dt, axis=0)
    side = np.sum(vel * left, axis=-1)
    feet = [IX["l_toe"], IX["r_toe"]]
    contact = foot_contact_mask(c.truth[:, feet], c.dt, c.floor_y)
    ank = [IX["l_ankle"], IX["r_ankle"]]
    err = 100 * np.linalg.norm(pts[:, ank] - c.truth[:, ank], axis=-1)
    legs = (("l_hip", "l_knee", "l_ankle"), ("r_hip", "r_knee", "r_ankle"))
    bend = [_knee_bend_deg(c.truth, names) for names in legs]
    bend_s = [_knee_bend_deg(pts, names) for names in legs]
    moving = np.r_[np.zeros((1, 2), bool), np.linalg.norm(np.diff(sol.ball, axis=0), axis=-1) > 1e-6]
    print(f"trace {c.name}: pelvis y (cm), sideways velocity (cm/s, left +), true toe contact L R "
          "(#), solved swing L R (~), ankle error L R (cm), true / solved ankle forward of pelvis (cm), "
          "true / solved knee bend L R (deg)")
    fwd = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], -1)
    for i in range(0, len(pts), every):
        tf = [np.dot(c.truth[i, a] - pel[i], fwd[i]) * 100 for a in ank]
        sf = [np.dot(pts[i, a] - pel[i], fwd[i]) * 100 for a in ank]
        marks = "".join("#" if contact[i, k] else "." for k in range(2)) + " " + \
            "".join("~" if moving[i, k] else "_" for k in range(2))
        print(f"{i:4d} {c.t_s[i]:6.2f} y {100 * (pel[i, 1] - c.floor_y):6.1f} sway {100 * side[i]:6.1f}  {marks}"
              f"  err {err[i, 0]:5.1f} {err[i, 1]:5.1f}  fwdT {tf[0]:6.1f} {tf[1]:6.1f}"
              f"  fwdS {sf[0]:6.1f} {sf[1]:6.1f}  bendT {bend[0][i]:5.1f} {bend[1][i]:5.1f}"
              f"  bendS {bend_s[0][i]:5.1f} {bend_s[1][i]:5.1f}")


def _knee_bend_deg(pts: np.ndarray, names: tuple[str, str, str]) -> np.ndarray:
    """(F,) angle between thigh and shank (0: the straight leg), deg."""
    hip, knee, ankle = (pts[:, IX[n]] for n in names)
    a, b = knee - hip, ankle - knee
    cos = np.sum(a * b, -1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=str(REPO.parent / "shared" / "mocap" / "dev"))
    ap.add_argument("--cache", default="/tmp/gait_study_clips.pkl")
    ap.add_argument("--trace", help="print a frame-by-frame trace of this clip")
    ap.add_argument("--per-clip", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], help="parameter overrides name=value")
    args = ap.parse_args(argv)
    clips = load_clips(Path(args.clips), Path(args.cache))
    over = {}
    for s in args.set:
        k, v = s.split("=")
        over[k] = float(v)
    params = dataclasses.replace(NaturalLegParams(), **over)
    if args.trace:
        trace(next(c for c in clips if c.name == args.trace), params)
        return 0
    paper_rows = {c.name: metrics(c, c.paper) for c in clips}
    rows, summ, ms = evaluate(clips, params)
    if args.per_clip:
        print(f"{'clip':<44}" + "".join(f"{c:>9}" for c in COLS) + "   paper: " + "".join(f"{c:>9}" for c in COLS))
        for c in clips:
            print(f"{c.name[:44]:<44}" + "".join(f"{rows[c.name][k]:9.2f}" for k in COLS) + "          "
                  + "".join(f"{paper_rows[c.name][k]:9.2f}" for k in COLS))
    print_summary("paper", summarize(paper_rows, clips))
    print_summary("natural", summ)
    print(f"legs: {ms:.3f} ms per frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
