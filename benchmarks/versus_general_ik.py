"""The analytic driver (natural and paper solvers) against a general-purpose full-body IK
(benchmarks/baselines/general_ik.py: scipy least-squares over joint angles with joint
limits, warm-started from the previous frame), on the same mocap clips in one process.

    python benchmarks/versus_general_ik.py [--clips NAME,NAME,...] [--frames N] [--dir DIR]

Every solver gets the same virtual actor (four synthesized sensors, the clip's body,
mounts and floor: avatar_server.mocap.actor) and is evaluated by avatar_server.evaluate
against the clip's own joints (MPJPE and per joint group, cm).

Timing is per avatar frame, one avatar, frame after frame as a live stream sees it:
the analytic solvers run ``solve`` on one frame per tick (the daemon's path for B = 1),
the baseline one ``least_squares`` per frame. Printed per clip and solver: median and
p99 ms per frame, the analytic solvers' batched ``solve_sequence`` cost per frame
(for reference), the speed ratio (baseline time / solver time: median, p99, and the
baseline's median against the batched cost), MPJPE
and every joint group. The accuracy is that of the timed (per-tick) poses. The
closing check asks, per clip: is each analytic solver >= 100x faster than the baseline
(median) and no less accurate on every joint group?

Defaults: six dev clips (gestures, walking, crouching), every frame; ``--frames N``
caps frames per clip (the baseline takes tens of ms per frame). Needs scipy.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import avatar_server.evaluate as evaluate  # noqa: E402
from avatar_server.evaluate import GROUP_ORDER, Solved, _thorax, solved_points  # noqa: E402
from avatar_server.mocap.actor import VirtualActor, actor_from_clip  # noqa: E402
from avatar_server.mocap.bvh import load_bvh  # noqa: E402
from avatar_server.skeleton import build_skeleton  # noqa: E402
from avatar_server.solvers import Pose, make_solver  # noqa: E402
from benchmarks.baselines.general_ik import GeneralIK  # noqa: E402

DEFAULT_CLIPS = (
    "bandai1_byebye_happy_001",  # gesture: waving
    "bandai2_raise-up-both-hands_elderly_001",  # gesture: both arms overhead
    "bandai1_punch_normal_001",  # gesture: fast reach
    "bandai1_walk_normal_001",  # walking
    "accad_female1_a07_crouch",  # crouch
    "accad_male1_b24_walktocrouch",  # walk into a crouch
)
ANALYTIC = ("natural", "paper")
BASELINE = "general_ik"
SPEED_BAR = 100.0


def truncate(actor: VirtualActor, n: int) -> VirtualActor:
    """The actor's first n frames (sensors and truth)."""
    if not n or n >= len(actor.frames):
        return actor
    frames = actor.frames.frame(slice(0, n))
    t = actor.truth
    truth = dataclasses.replace(
        t, points=t.points[:n], spine=t.spine[:n], segment_rot=t.segment_rot[:n],
        head_top=None if t.head_top is None else t.head_top[:n])
    return dataclasses.replace(actor, frames=frames, truth=truth)


def run_analytic_ticks(actor: VirtualActor, name: str) -> tuple[Pose, np.ndarray, float]:
    """Solve frame by frame (one ``solve`` per tick); (poses, per-frame seconds, batched s/frame)."""
    skel = build_skeleton(actor.body)
    solver = make_solver(name, skel, actor.mounts, actor.floor_y_m)
    solver.reset(1)
    solver.solve(actor.frames.frame(slice(0, 1)))  # warm-up (first-call costs), then a fresh state
    solver.reset(1)
    n = len(actor.frames)
    times = np.empty(n)
    poses = []
    for i in range(n):
        f = actor.frames.frame(slice(i, i + 1))
        t0 = time.perf_counter()
        poses.append(solver.solve(f))
        times[i] = time.perf_counter() - t0
    t0 = time.perf_counter()
    solver.solve_sequence(actor.frames)
    batch = (time.perf_counter() - t0) / n
    return Pose.concat(poses), times, batch


def run_baseline(actor: VirtualActor) -> tuple[Pose, np.ndarray, float]:
    skel = build_skeleton(actor.body)
    ik = GeneralIK(skel, actor.mounts, actor.floor_y_m)
    pose = ik.solve_sequence(actor.frames)
    return pose, np.array(ik.frame_s), float(np.mean(ik.nfev))


def report_for(actor: VirtualActor, pose: Pose, name: str, clip: str):
    """avatar_server.evaluate's report for given poses (its own solve step replaced by them)."""
    skel = build_skeleton(actor.body)

    def given(actor_: VirtualActor, solver_name: str) -> Solved:
        points, spine, seg = solved_points(skel, pose, actor_.truth.spine_fraction)
        return Solved(points, spine, _thorax(points), seg, 0.0, pose)

    saved = evaluate.solve_actor
    evaluate.solve_actor = given
    try:
        report, _ = evaluate.evaluate_actor(actor, name, clip)
    finally:
        evaluate.solve_actor = saved
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(DEFAULT_CLIPS), help="comma-separated clip names (stems)")
    ap.add_argument("--frames", type=int, default=0, help="at most N frames per clip (0: all)")
    ap.add_argument("--dir", default=str(REPO.parent / "shared" / "mocap" / "dev"))
    args = ap.parse_args(argv)
    clips = [c for c in args.clips.split(",") if c]
    missing = [c for c in clips if not (Path(args.dir) / f"{c}.bvh").exists()]
    if missing:
        print(f"no such clip(s) in {args.dir}: {', '.join(missing)}", file=sys.stderr)
        return 1

    rows = []  # (clip, solver, frames, med_ms, p99_ms, batch_ms, report, extra)
    for clip in clips:
        actor = truncate(actor_from_clip(load_bvh(Path(args.dir) / f"{clip}.bvh"), name=clip), args.frames)
        for name in ANALYTIC:
            pose, times, batch = run_analytic_ticks(actor, name)
            rows.append((clip, name, times, batch, report_for(actor, pose, name, clip), None))
        pose, times, nfev = run_baseline(actor)
        rows.append((clip, BASELINE, times, None, report_for(actor, pose, BASELINE, clip), nfev))
        print(f"  {clip}: {len(actor.frames)} frames solved", file=sys.stderr, flush=True)

    groups = [g for g in GROUP_ORDER if all(g in r[4].groups_cm for r in rows)]
    head = (f"{'clip':<30}{'solver':<11}{'frames':>6}{'med ms':>9}{'p99 ms':>9}{'batch':>8}"
            f"{'x med':>8}{'x p99':>8}{'x batch':>8}{'MPJPE':>7}" + "".join(f"{g[:9]:>10}" for g in groups))
    print("time per avatar frame (ms; 'batch' = solve_sequence per frame), speed ratio = baseline / solver "
          "(same run), errors in cm")
    print(head)
    print("-" * len(head))
    verdicts = []
    for clip in clips:
        mine = [r for r in rows if r[0] == clip]
        base = next(r for r in mine if r[1] == BASELINE)
        b_med, b_p99 = np.median(base[2]), np.percentile(base[2], 99)
        for _, name, times, batch, rep, nfev in mine:
            med, p99 = np.median(times), np.percentile(times, 99)
            batch_s = f"{1e3 * batch:8.3f}" if batch is not None else f"{'-':>8}"
            ratio = (f"{b_med / med:8.0f}{b_p99 / p99:8.0f}{b_med / batch:8.0f}" if name != BASELINE
                     else f"{'1':>8}{'1':>8}{'-':>8}")
            print(f"{clip[:29]:<30}{name:<11}{rep.frames:>6}{1e3 * med:9.3f}{1e3 * p99:9.3f}{batch_s}{ratio}"
                  f"{rep.mpjpe_cm:7.2f}" + "".join(f"{rep.groups_cm[g]:10.2f}" for g in groups)
                  + (f"   ({nfev:.1f} fn evals/frame)" if nfev is not None else ""))
            if name != BASELINE:
                worse = [g for g in groups if rep.groups_cm[g] > base[4].groups_cm[g] + 1e-9]
                verdicts.append((clip, name, b_med / med, worse, rep.mpjpe_cm - base[4].mpjpe_cm, b_med / batch))
        print()

    print(f"mean over the {len(clips)} clips (cm)")
    means = {}
    for name in (*ANALYTIC, BASELINE):
        reps = [r[4] for r in rows if r[1] == name]
        means[name] = {g: float(np.mean([rep.groups_cm[g] for rep in reps])) for g in groups}
        means[name]["MPJPE"] = float(np.mean([rep.mpjpe_cm for rep in reps]))
        print(f"{'':<30}{name:<11}{'':>56}{means[name]['MPJPE']:7.2f}"
              + "".join(f"{means[name][g]:10.2f}" for g in groups))
    for name in ANALYTIC:
        worse = [g for g in groups if means[name][g] > means[BASELINE][g] + 1e-9]
        print(f"  {name:<9} worse than {BASELINE} on the mean of: {', '.join(worse) if worse else 'no joint group'}")
    print()
    print(f"check: >= {SPEED_BAR:.0f}x faster (median) and no joint group less accurate than {BASELINE}")
    ok_all = True
    for clip, name, ratio, worse, d_mpjpe, r_batch in verdicts:
        ok = ratio >= SPEED_BAR and not worse
        ok_all &= ok
        verdict = "PASS" if ok else "FAIL"
        print(f"  {verdict}  {clip[:29]:<30}{name:<9} {ratio:7.0f}x (batched {r_batch:5.0f}x)"
              f"   MPJPE {d_mpjpe:+6.2f} cm" + (f"   worse on: {', '.join(worse)}" if worse else ""))
    print()
    for name in ANALYTIC:
        rs = [v for v in verdicts if v[1] == name]
        print(f"{name:<9} geometric-mean speed ratio {np.exp(np.mean(np.log([v[2] for v in rs]))):7.0f}x per tick, "
              f"{np.exp(np.mean(np.log([v[5] for v in rs]))):7.0f}x batched, "
              f"clips passing {sum(v[2] >= SPEED_BAR and not v[3] for v in rs)}/{len(rs)}")
    return 0 if ok_all else 2


if __name__ == "__main__":
    sys.exit(main())
