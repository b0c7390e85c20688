"""Where the natural solver's jitter comes from, on the dev clips: the numbers behind the
jitter rows of docs/solvers.md.

    python benchmarks/jerk_study.py [--clips DIR] [--skip CLIP ...] [--top N]

Jerk is the third finite difference of a point's path over dt^3 (m/s^3:
``evaluation.metrics.jerk_m_s3``, whose mean is the reported jitter). Per joint group,
over every clip's frames pooled (``--skip`` leaves clips out; by default cmu_01_01, whose
noisy pelvis holds a third of all the truth's jerk): the mean jerk, ours and the truth's,
and how much of our mean the frames above 1,000, 2,000, 4,000 and 8,000 m/s^3 carry, and
what share of the frames they are (a few spikes carrying much of the mean point at
discontinuities, not at noise). Then the ``--top`` largest spikes: clip, point, frame,
ours against the truth's jerk there.
Benchmark code: it reads ground truth; the solver never does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from avatar_server.evaluate import GROUPS, solve_actor  # noqa: E402
from avatar_server.evaluation.metrics import jerk_m_s3  # noqa: E402
from avatar_server.mocap.actor import EVAL_POINTS, actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402

THRESHOLDS = (1000.0, 2000.0, 4000.0, 8000.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=str(REPO.parent / "shared" / "mocap" / "dev"))
    ap.add_argument("--skip", nargs="*", default=["cmu_01_01"], help="clips left out (stems)")
    ap.add_argument("--top", type=int, default=12, help="how many of the largest spikes to list")
    args = ap.parse_args(argv)
    paths = [p for p in sorted(Path(args.clips).glob("*.bvh")) if p.stem not in set(args.skip)]
    if not paths:
        print(f"no clips in {args.clips} (needs ../shared/mocap/dev beside the repository)", file=sys.stderr)
        return 1
    ix = {n: i for i, n in enumerate(EVAL_POINTS)}
    ours: dict[str, list[np.ndarray]] = {g: [] for g in GROUPS}
    truth: dict[str, list[np.ndarray]] = {g: [] for g in GROUPS}
    spikes: list[tuple[float, float, str, str, int]] = []
    for path in paths:
        actor = actor_from_clip(load_bvh(path), name=path.stem)
        solved = solve_actor(actor, "natural").points
        dt = actor.truth.frame_time_s
        for group, names in GROUPS.items():
            for name in names:
                j, jt = jerk_m_s3(solved[:, ix[name]], dt)[:, 0], jerk_m_s3(actor.truth.points[:, ix[name]], dt)[:, 0]
                ours[group].append(j)
                truth[group].append(jt)
                big = np.flatnonzero(j > THRESHOLDS[-1])
                spikes += [(float(j[i]), float(jt[i]), path.stem, name, int(i)) for i in big]
    print(f"{len(paths)} clips (left out: {', '.join(args.skip) or 'none'}); jerk in m/s^3, all frames pooled")
    head = f"{'group':<10}{'ours':>8}{'truth':>8}" + "".join(f"{f'> {t:,.0f}':>18}" for t in THRESHOLDS)
    print(head)
    print(f"{'':<18}{'':>8}" + "".join(f"{'of mean (frames)':>18}" for _ in THRESHOLDS))
    print("-" * len(head))
    for group in GROUPS:
        j, jt = np.concatenate(ours[group]), np.concatenate(truth[group])
        cells = "".join(f"{j[j > t].sum() / len(j):9.0f} ({np.mean(j > t) * 100:4.1f} %)" for t in THRESHOLDS)
        print(f"{group:<10}{j.mean():8.0f}{jt.mean():8.0f}{cells}")
    spikes.sort(reverse=True)
    print(f"\nthe {min(args.top, len(spikes))} largest spikes (ours above {THRESHOLDS[-1]:,.0f}: {len(spikes)} in all)")
    for j, jt, clip, name, i in spikes[:args.top]:
        print(f"  {clip:<44} {name:<11} frame {i + 1:5d}   ours {j:8.0f}   truth {jt:7.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
