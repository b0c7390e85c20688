"""Accuracy of each solver on every dev clip, against the clip's own joints.

    python benchmarks/accuracy.py [--solvers paper,trivial] [--clips DIR] [--json OUT]

Runs `avatar-server evaluate` (avatar_server.evaluate) over every BVH in
../shared/mocap/dev for each solver and for the trivial baseline (the clip's
first pose carried rigidly by the pelvis sensor, head and wrists exactly on
their sensors), and prints one table: clip x joint group (cm), then means per
solver, per kind of motion, and the solve time per frame.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.evaluate import GROUP_ORDER, TRIVIAL, evaluate_actor  # noqa: E402
from avatar_server.evaluation.metrics import summary_table  # noqa: E402
from avatar_server.mocap.actor import actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402
from avatar_server.solvers import SOLVERS  # noqa: E402

KINDS = {
    "gestures": ("bow", "byebye", "call", "guide", "kick", "punch", "slash", "raise", "wave", "dance"),
    "locomotion": ("walk", "run", "dash", "01_01", "131_03", "131_01", "squat_vr"),
    "crouch_floor": ("crouch", "pickup", "lie", "139_16", "75_17"),
}


def kind_of(name: str) -> str:
    # floor work first: "walktocrouch" is a crouch clip, "walk" a locomotion one
    for kind in ("crouch_floor", "gestures", "locomotion"):
        if any(k in name for k in KINDS[kind]):
            return kind
    return "other"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solvers", default=",".join([*SOLVERS, TRIVIAL]))
    ap.add_argument("--clips", default=str(REPO.parent / "shared" / "mocap" / "dev"))
    ap.add_argument("--json", help="also write every report as JSON here")
    args = ap.parse_args(argv)
    clips = sorted(Path(args.clips).glob("*.bvh"))
    if not clips:
        print(f"no clips in {args.clips} (needs ../shared/mocap/dev beside the repository)", file=sys.stderr)
        return 1
    solvers = args.solvers.split(",")
    reports = []
    for path in clips:
        actor = actor_from_clip(load_bvh(path), name=path.stem)
        for solver in solvers:
            report, _ = evaluate_actor(actor, solver, path.stem)
            report.notes = kind_of(path.stem)
            reports.append(report)
    groups = list(GROUP_ORDER)
    print(summary_table(reports, groups))
    print()
    print("mean MPJPE (cm) per kind of motion")
    kinds = sorted({r.notes for r in reports})
    wide = max(10, *(len(s) + 1 for s in solvers))
    print(f"{'solver':<{wide}}" + "".join(f"{k:>14}" for k in kinds) + f"{'all':>10}")
    for solver in solvers:
        rs = [r for r in reports if r.solver == solver]
        cells = [np.mean([r.mpjpe_cm for r in rs if r.notes == k]) for k in kinds]
        print(f"{solver:<{wide}}" + "".join(f"{c:14.2f}" for c in cells) + f"{np.mean([r.mpjpe_cm for r in rs]):10.2f}")
    print()
    print("per solver: jitter solved / true (m/s^3), foot skating (cm/s), solve time (ms per frame)")
    for solver in solvers:
        rs = [r for r in reports if r.solver == solver]
        def mean(field: str, rs: list = rs) -> float:
            return float(np.mean([getattr(r, field) for r in rs]))

        print(f"{solver:<{wide}} jitter {mean('jitter_solved_m_s3'):8.1f} / {mean('jitter_true_m_s3'):8.1f}"
              f"   skating {mean('foot_skating_cm_s'):6.1f}   solve {mean('solve_ms_per_frame'):.3f} ms/frame")
    print()
    print("jitter as a multiple of the truth's: of the means, per kind of motion, and how many clips exceed 1.5x")
    print(f"{'solver':<{wide}}{'all':>8}" + "".join(f"{k:>14}" for k in kinds) + f"{'> 1.5x':>10}")
    for solver in solvers:
        rs = [r for r in reports if r.solver == solver]

        def ratio(rs: list) -> float:
            return float(np.sum([r.jitter_solved_m_s3 for r in rs]) / np.sum([r.jitter_true_m_s3 for r in rs]))

        over = sum(r.jitter_solved_m_s3 > 1.5 * r.jitter_true_m_s3 for r in rs)
        print(f"{solver:<{wide}}{ratio(rs):8.2f}" + "".join(f"{ratio([r for r in rs if r.notes == k]):14.2f}"
                                                          for k in kinds) + f"{f'{over} / {len(rs)}':>10}")
    if args.json:
        Path(args.json).write_text(json.dumps([r.to_json_dict() for r in reports], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
