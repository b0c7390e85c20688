"""Offline study of the thorax's turn against the pelvis on the dev clips: the numbers behind
``NaturalSpineParams.hand_twist_rad_per_m`` (avatar_server/solvers/natural_spine.py).

    python benchmarks/thorax_study.py [--clips DIR] [--gain RAD_PER_M]

The shoulder line's turn is the angle about the pelvis's up axis (pelvis frame, +Y) of the
left-minus-right shoulder vector; the hands' lead is how far the left wrist is ahead of the
right along the pelvis's forward axis (m). Per clip: the natural solver's mean turn error
(deg), the truth's mean |turn|, the correlation of the truth's turn with the hands' lead,
and both slopes (rad per m, least squares with an intercept). Below: the mean turn error,
and the slope of the remaining error (truth - ours) on the hands' lead over all frames.
``--gain`` solves with that ``hand_twist_rad_per_m`` instead of the default (0: the trunk's
twist from the head alone, as before the rule).
Benchmark code: it reads ground truth; the solver never does.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.mocap.actor import actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402
from avatar_server.sensors import Role  # noqa: E402
from avatar_server.skeleton import build_skeleton  # noqa: E402
from avatar_server.solvers.natural import NaturalSolver  # noqa: E402
from avatar_server.solvers.natural_spine import NaturalSpineParams  # noqa: E402


def shoulder_turn(left: np.ndarray, right: np.ndarray, pelvis_rot: np.ndarray) -> np.ndarray:
    """(F,) rad: the turn about the pelvis's +Y taking its +X onto the line from the right
    shoulder to the left (positions (F, 3), world)."""
    d = np.einsum("fji,fj->fi", pelvis_rot, left - right)
    return np.arctan2(-d[:, 2], d[:, 0])


def hands_lead(left: np.ndarray, right: np.ndarray, pelvis_rot: np.ndarray) -> np.ndarray:
    """(F,) m: the left wrist ahead of the right along the pelvis's forward axis."""
    return np.einsum("fj,fj->f", pelvis_rot[:, :, 2], left - right)


def slope(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.polyfit(x, y, 1)[0]) if np.ptp(x) > 1e-9 else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=str(REPO.parent / "shared" / "mocap" / "dev"))
    ap.add_argument("--gain", type=float, default=NaturalSpineParams().hand_twist_rad_per_m)
    args = ap.parse_args(argv)
    paths = sorted(Path(args.clips).glob("*.bvh"))
    if not paths:
        print(f"no .bvh clips in {args.clips}", file=sys.stderr)
        return 2
    spine = dataclasses.replace(NaturalSpineParams(), hand_twist_rad_per_m=args.gain)
    print(f"hand_twist_rad_per_m = {args.gain}")
    print(f"{'clip':<44}{'err deg':>8}{'|true|':>8}{'corr':>7}{'slope true':>11}{'ours':>7}")
    errs, lead_all, rest_all = [], [], []
    for path in paths:
        actor = actor_from_clip(load_bvh(path), name=path.stem)
        skel = build_skeleton(actor.body)
        solver = NaturalSolver(skel, actor.mounts, actor.floor_y_m, spine_params=spine)
        _, pos = solver.solve_sequence(actor.frames).world(skel)
        truth = actor.truth
        rot = truth.segment_rot[:, Role.PELVIS]
        t_true = shoulder_turn(truth.point("l_shoulder"), truth.point("r_shoulder"), rot)
        t_ours = shoulder_turn(pos[:, skel.index("l_shoulder")], pos[:, skel.index("r_shoulder")], rot)
        lead = hands_lead(truth.point("l_wrist"), truth.point("r_wrist"), rot)
        rest = np.angle(np.exp(1j * (t_true - t_ours)))
        err = float(np.degrees(np.abs(rest)).mean())
        corr = float(np.corrcoef(t_true, lead)[0, 1]) if np.ptp(lead) > 1e-9 and np.ptp(t_true) > 1e-9 else float("nan")
        errs.append(err)
        lead_all.append(lead)
        rest_all.append(rest)
        print(f"{path.stem[:43]:<44}{err:8.1f}{np.degrees(np.abs(t_true)).mean():8.1f}{corr:7.2f}"
              f"{slope(lead, t_true):11.2f}{slope(lead, t_ours):7.2f}")
    print(f"mean turn error {np.mean(errs):.2f} deg; slope of the remaining error on the hands' lead "
          f"{slope(np.concatenate(lead_all), np.concatenate(rest_all)):+.2f} rad/m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
