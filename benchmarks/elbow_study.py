"""Offline study of real shoulders and elbows on the dev clips: the numbers behind
NaturalArmParams (avatar_server/solvers/natural_arms.py).

    python benchmarks/elbow_study.py [--clips DIR] [--cache FILE] [--fit]

For every clip the natural solver runs once (spine only matters: it gives the vt1
frame the arms hang from); then, per arm and frame, with the clip's wrist target and
hand orientation, this script compares the natural arm rules with the truth:
- clavicle: the true shoulder's displacement from its rest place in the vt1 frame,
  against the hand's height and forward reach, and the shoulder error for a grid of
  clavicle parameters;
- swivel: the true elbow's angle phi about the (solved shoulder)-wrist axis in the
  rule's reference frame; the best constant phi, the least-squares linear rule in
  the hand features (weighted by the elbow circle's radius, as the error is
  radius x chord), the forearm-roll term, and the cm each buys.
Benchmark code: it may read ground truth; the solver never does.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.calibration import segment_frames  # noqa: E402
from avatar_server.mocap.actor import actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402
from avatar_server.sensors import Role  # noqa: E402
from avatar_server.skeleton import build_skeleton  # noqa: E402
from avatar_server.solvers import natural_arms as na  # noqa: E402
from avatar_server.solvers.arms import ELBOW_SIGN, ArmGeometry, shoulder_position  # noqa: E402
from avatar_server.solvers.chains import bone_end, hinge_angle_for_reach  # noqa: E402
from avatar_server.solvers.natural import NaturalSolver  # noqa: E402

ROLES = {"l": Role.LEFT_HAND, "r": Role.RIGHT_HAND}


def extract(clips: list[Path], step: int) -> list[dict]:
    """Per clip: body, vt1 frames from the natural solver, wrist targets, hand frames, truth."""
    out = []
    for path in clips:
        actor = actor_from_clip(load_bvh(path), name=path.stem)
        skel = build_skeleton(actor.body)
        solver = NaturalSolver(skel, actor.mounts, actor.floor_y_m)
        pose = solver.solve_sequence(actor.frames)
        wrot, wpos = pose.world(skel)
        seg_rot, seg_pos = segment_frames(actor.frames, actor.mounts)
        vt1 = skel.index("vt1")
        sl = slice(None, None, step)
        rec = {"name": path.stem, "body": actor.body, "vt1_rot": wrot[sl, vt1], "vt1_pos": wpos[sl, vt1]}
        for s, role in ROLES.items():
            rec[f"{s}_wrist_target"] = seg_pos[sl, role]
            rec[f"{s}_hand_rot"] = seg_rot[sl, role]
            for pt in ("shoulder", "elbow", "wrist"):
                rec[f"{s}_true_{pt}"] = actor.truth.point(f"{s}_{pt}")[sl]
        out.append(rec)
        print(f"  {path.stem}: {len(rec['vt1_pos'])} frames", file=sys.stderr)
    return out


def load(clips: list[Path], cache: Path, step: int) -> list[dict]:
    if cache.is_file():
        return list(np.load(cache, allow_pickle=True)["data"])
    data = extract(clips, step)
    np.savez(cache, data=np.array(data, dtype=object))
    return data


def arm_state(rec: dict, s: str, p: na.NaturalArmParams) -> dict:
    """Everything the natural rules compute for one arm of one clip (left space, vt1 frame)."""
    geom = ArmGeometry(build_skeleton(rec["body"]), s)
    vr, vp = rec["vt1_rot"], rec["vt1_pos"]
    m = na._mirror(geom)

    def to_left(x: np.ndarray) -> np.ndarray:
        return np.einsum("bji,bj->bi", vr, x - vp) * m

    q = na.hand_features(geom, vr, vp, rec[f"{s}_wrist_target"])
    clav = na.clavicle_rotation(geom, q, p)
    sh_pos, _ = shoulder_position(geom, vr, vp, clav)
    sh, wr = to_left(sh_pos), to_left(rec[f"{s}_wrist_target"])
    w = wr - sh
    dist = np.linalg.norm(w, axis=-1)
    n = w / np.maximum(dist, 1e-9)[:, None]
    flex, reached = hinge_angle_for_reach(geom.upper, geom.lower, dist, ELBOW_SIGN)
    w0 = bone_end(geom.upper, geom.lower, flex, ELBOW_SIGN)
    d0 = np.linalg.norm(w0, axis=-1)
    along = (w0 @ geom.upper) / d0
    radius = np.sqrt(np.maximum(geom.upper @ geom.upper - along**2, 0.0))
    back = np.einsum("bji,bj->bi", vr, rec[f"{s}_hand_rot"][:, :, 0]) * geom.outward * m
    hand_down = -np.einsum("bji,bj->bi", vr, rec[f"{s}_hand_rot"][:, :, 1]) * m
    true = {pt: to_left(rec[f"{s}_true_{pt}"]) for pt in ("shoulder", "elbow", "wrist")}
    u, v = na.reference_frame(n, p)
    e_true = true["elbow"] - sh
    e_true = e_true - np.sum(e_true * n, axis=-1, keepdims=True) * n
    phi_true = np.arctan2(np.sum(e_true * v, -1), np.sum(e_true * u, -1))
    rest_sh = na.rest_shoulder_in_vt1(geom) * m
    return dict(geom=geom, q=q, sh=sh, wr=wr, n=n, along=along, radius=radius, reached=reached, back=back,
                hand_down=hand_down, true=true, u=u, v=v, phi_true=phi_true, d0=d0, rest_sh=rest_sh)


def elbow_at(st: dict, e: np.ndarray) -> np.ndarray:
    return st["sh"] + st["along"][:, None] * st["n"] + st["radius"][:, None] * e


def elbow_error_cm(st: dict, e: np.ndarray) -> float:
    return 100 * float(np.linalg.norm(elbow_at(st, e) - st["true"]["elbow"], axis=-1).mean())


def rule_direction(st: dict, p: na.NaturalArmParams, avoid: bool = True) -> np.ndarray:
    e = na.elbow_direction(st["n"], st["q"], st["back"], p)
    if p.hand_axis_weight:
        e = na.toward_hand_axis(st["n"], e, st["wr"], st["sh"], st["hand_down"],
                                float(np.linalg.norm(st["geom"].lower)), p)
    if avoid and p.avoid_steps:
        wr = np.where(st["reached"][:, None], st["wr"], st["sh"] + st["n"] * st["d0"][:, None])
        e = na.avoid_torso(na.torso_shape(st["geom"], p), st["sh"], wr, st["n"], st["along"], st["radius"], e,
                           p.avoid_steps)
    return e


def mean_over_clips(data: list[dict], fn) -> float:
    """Mean over clips of the mean over both arms (as benchmarks/accuracy.py averages)."""
    return float(np.mean([np.mean([fn(rec, s) for s in "lr"]) for rec in data]))


def study_clavicle(data: list[dict], p: na.NaturalArmParams) -> None:
    print("== clavicle: true shoulder displacement from rest (vt1 frame, cm) by hand height (arm lengths)")
    q_all, d_all = [], []
    for rec in data:
        for s in "lr":
            st = arm_state(rec, s, dataclasses.replace(p, elevation_max_deg=0.0, protraction_max_deg=0.0))
            q_all.append(st["q"])
            d_all.append(st["true"]["shoulder"] - st["rest_sh"])
    q, d = np.concatenate(q_all), np.concatenate(d_all)
    for lo, hi in ((-1.1, -0.6), (-0.6, -0.3), (-0.3, 0.0), (0.0, 0.3), (0.3, 0.6), (0.6, 1.1)):
        sel = (q[:, 1] >= lo) & (q[:, 1] < hi)
        if sel.sum() > 20:
            md = 100 * np.median(d[sel], axis=0)
            print(f"  height {lo:+.1f}..{hi:+.1f}: n={sel.sum():6d}  d(out, up, fwd) = "
                  f"{md[0]:+5.1f} {md[1]:+5.1f} {md[2]:+5.1f}")
    print("   by forward reach")
    for lo, hi in ((-1.0, 0.0), (0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 1.1)):
        sel = (q[:, 2] >= lo) & (q[:, 2] < hi)
        if sel.sum() > 20:
            md = 100 * np.median(d[sel], axis=0)
            print(f"  forward {lo:+.1f}..{hi:+.1f}: n={sel.sum():6d}  d(out, up, fwd) = "
                  f"{md[0]:+5.1f} {md[1]:+5.1f} {md[2]:+5.1f}")

    def sh_err(pp):
        return mean_over_clips(data, lambda rec, s: 100 * np.linalg.norm(
            arm_state(rec, s, pp)["sh"] - arm_state(rec, s, pp)["true"]["shoulder"], axis=-1).mean())

    print("  shoulder error (cm, mean over clips) for clavicle settings:")
    at_rest = dataclasses.replace(p, elevation_max_deg=0, protraction_max_deg=0)
    print(f"    at rest (paper):             {sh_err(at_rest):.3f}")
    for em in (10.0, 20.0, 30.0):
        for pm in (0.0, 10.0, 20.0):
            pp = dataclasses.replace(p, elevation_max_deg=em, protraction_max_deg=pm)
            print(f"    elevation {em:4.0f} protraction {pm:4.0f}: {sh_err(pp):.3f}")
    print(f"    chosen ({p.elevation_max_deg:.0f}, {p.protraction_max_deg:.0f}, from/to "
          f"{p.elevation_from}/{p.elevation_to}, {p.protraction_from}/{p.protraction_to}): {sh_err(p):.3f}")


def study_swivel(data: list[dict], p: na.NaturalArmParams, fit: bool) -> na.NaturalArmParams:
    states = [[arm_state(rec, s, p) for s in "lr"] for rec in data]
    flat = [st for pair in states for st in pair]

    def err(pp: na.NaturalArmParams, avoid: bool = True) -> float:
        return float(np.mean([np.mean([elbow_error_cm(st, rule_direction(st, pp, avoid)) for st in pair])
                              for pair in states]))

    def err_true() -> float:
        def one(st: dict) -> float:
            return elbow_error_cm(st, normalize_rows(st["true"]["elbow"] - elbow_at(st, 0 * st["n"])))
        return float(np.mean([np.mean([one(st) for st in pair]) for pair in states]))

    print("== swivel (elbow error in cm, mean over clips; solved shoulders with the clavicle rule, exact wrists)")
    print(f"  true swivel (floor: bone lengths and shoulder error): {err_true():.3f}")
    const = dataclasses.replace(p, swivel_height_deg=0, swivel_forward_deg=0, swivel_lateral_deg=0, roll_weight=0,
                                hand_axis_weight=0, avoid_steps=0, swivel_min_deg=-180, swivel_max_deg=180)
    best = min((err(dataclasses.replace(const, swivel_deg=a)), a) for a in range(-60, 121, 5))
    print(f"  best constant swivel in the reference frame: {best[1]} deg -> {best[0]:.3f}")
    # least squares of the wrapped true angle on the features, weighted by radius
    qs = np.concatenate([st["q"] for st in flat])
    w = np.concatenate([st["radius"] for st in flat])
    phi = np.concatenate([st["phi_true"] for st in flat])
    x = np.column_stack([np.ones(len(qs)), qs[:, 1], qs[:, 2], qs[:, 0]])
    coef = np.radians([best[1], 0, 0, 0])
    for _ in range(5):  # unwrap around the current fit
        pred = x @ coef
        target = pred + np.angle(np.exp(1j * (phi - pred)))
        ok = np.abs(target - pred) < np.radians(90)  # robust: drop the far wrong-side samples
        sw = w[ok]
        coef = np.linalg.lstsq(x[ok] * sw[:, None], target[ok] * sw, rcond=None)[0]
    c = np.degrees(coef)
    print(f"  weighted LS: phi = {c[0]:.1f} + {c[1]:.1f} height + {c[2]:.1f} forward + {c[3]:.1f} lateral (deg)")
    lin = dataclasses.replace(const, swivel_deg=c[0], swivel_height_deg=c[1], swivel_forward_deg=c[2],
                              swivel_lateral_deg=c[3])
    print(f"    -> {err(lin):.3f}")
    for k in (0.0, 0.2, 0.4, 0.6, 0.8):
        print(f"    + roll_weight {k:.1f}: {err(dataclasses.replace(lin, roll_weight=k)):.3f}")
    for k in (0.0, 0.25, 0.5, 0.75, 1.0):
        print(f"  chosen, hand_axis_weight {k:.2f}: {err(dataclasses.replace(p, hand_axis_weight=k)):.3f}")
    print(f"  chosen parameters, no torso avoidance: {err(p, avoid=False):.3f}; with: {err(p):.3f}")
    return lin


def normalize_rows(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=str(REPO.parent / "shared" / "mocap" / "dev"))
    ap.add_argument("--cache", default="/tmp/elbow_study_cache.npz")
    ap.add_argument("--step", type=int, default=2, help="use every step-th frame")
    ap.add_argument("--fit", action="store_true")
    args = ap.parse_args(argv)
    clips = sorted(Path(args.clips).glob("*.bvh"))
    if not clips:
        print(f"no clips in {args.clips}", file=sys.stderr)
        return 1
    data = load(clips, Path(args.cache), args.step)
    p = na.NaturalArmParams()
    study_clavicle(data, p)
    study_swivel(data, p, args.fit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
