"""Frames where the body goes through itself or the floor, per dev clip, for each solver
and for the clip's own motion-capture truth (the reference).

    python benchmarks/penetration.py [--solvers natural,paper] [--clips DIR]

Torso: an elbow, wrist or hand centre inside the arm solver's torso capsule (without
its flesh margin). Floor: a sole under an ankle or a toe tip more than 1 cm below the
floor. Definitions: avatar_server/evaluation/penetration.py. Cells are frames with a
penetration (torso / floor); the last rows are totals and percentages of all frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.evaluate import penetrations, solve_actor  # noqa: E402
from avatar_server.mocap.actor import actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402

TRUTH = "truth"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solvers", default="natural,paper")
    ap.add_argument("--clips", default=str(REPO.parent / "shared" / "mocap" / "dev"))
    args = ap.parse_args(argv)
    clips = sorted(Path(args.clips).glob("*.bvh"))
    if not clips:
        print(f"no clips in {args.clips} (needs ../shared/mocap/dev beside the repository)", file=sys.stderr)
        return 1
    columns = args.solvers.split(",") + [TRUTH]
    totals = {c: [0, 0] for c in columns}
    frames = 0
    print("| clip | frames | " + " | ".join(f"{c} torso / floor" for c in columns) + " |")
    print("|---|---:|" + "---:|" * len(columns))
    for path in clips:
        actor = actor_from_clip(load_bvh(path), name=path.stem)
        cells = []
        for c in columns:
            counts = penetrations(actor, None if c == TRUTH else solve_actor(actor, c))
            totals[c][0] += counts.torso
            totals[c][1] += counts.floor
            cells.append(f"{counts.torso} / {counts.floor}")
        n = len(actor.truth.points)
        frames += n
        print(f"| {path.stem} | {n} | " + " | ".join(cells) + " |", flush=True)
    print(f"| **all** | {frames} | " + " | ".join(f"{t} / {f}" for t, f in totals.values()) + " |")
    print("| **% of frames** | | " + " | ".join(f"{100 * t / frames:.2f} / {100 * f / frames:.2f}"
                                             for t, f in totals.values()) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
