"""The ``avatar-server`` command line.

Every command maps its options onto plain function calls in the library; bad
input anywhere is a one-line message on stderr and a non-zero exit, never a
traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import __version__
from .daemon.cli import add_daemon_commands
from .devices.cli import add_device_commands
from .errors import AvatarError, UsageError
from .solvers import DEFAULT_SOLVER, SOLVERS
from .watch import add_watch_arguments, run_watch

EXIT_USAGE = 2
EXIT_INPUT = 1


class Progress:
    """A one-line progress bar on stderr, shown only on a terminal and for long jobs."""

    def __init__(self, total: int, label: str, enabled: bool) -> None:
        self.total, self.label, self.done = max(total, 1), label, 0
        self.enabled = enabled and sys.stderr.isatty()

    def step(self, what: str, n: int = 1) -> None:
        self.done = min(self.total, self.done + n)
        if self.enabled:
            width = 30
            fill = int(width * self.done / self.total)
            sys.stderr.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {what:<24}")
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\r" + " " * 80 + "\r")


# --- commands -------------------------------------------------------------------------


def cmd_convert(args: argparse.Namespace) -> int:
    from .convert import convert_file

    header, n = convert_file(
        Path(args.input), Path(args.output), bvh_scale=args.bvh_scale, position_unit=args.position_unit,
        quat_order=args.quat_order, height_m=args.height, calibration_s=args.calibration_s,
    )
    roles = ", ".join(s.role.label for s in header.sensors)
    print(f"wrote {args.output}: {n} samples of {len(header.sensors)} sensors ({roles})")
    return 0


def cmd_solve(args: argparse.Namespace) -> int:
    from .offline import solve_recording, summarize

    t0 = time.perf_counter()
    result = solve_recording(Path(args.recording), args.solver)
    elapsed = time.perf_counter() - t0
    if args.out:
        from .bvh_writer import write_bvh

        write_bvh(args.out, result.skeleton, result.pose.local_rot, result.pose.root_pos_m, result.frame_time_s,
                  units=args.units)
        print(f"wrote {args.out}: {len(result.pose)} frames at {1 / result.frame_time_s:.1f} fps, "
              f"{result.skeleton.n_joints} joints")
    else:
        print(summarize(result, elapsed))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .offline import default_recording, solve_recording, summarize

    path = default_recording()
    print(f"solving the bundled recording {path.name} with the {args.solver} solver\n")
    t0 = time.perf_counter()
    result = solve_recording(path, args.solver)
    print(summarize(result, time.perf_counter() - t0))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate import evaluate_actor
    from .mocap.actor import actor_from_clip
    from .mocap.bvh import load_bvh

    reports = []
    for clip_path in args.clips:
        clip_path = Path(clip_path)
        clip = load_bvh(clip_path, scale_to_m=args.bvh_scale)
        progress = Progress(4, clip_path.name, enabled=clip.n_frames > 2000)
        progress.step("synthesizing sensors")
        actor = actor_from_clip(clip, name=clip_path.stem)
        progress.step(f"solving ({args.solver})")
        report, series = evaluate_actor(actor, args.solver, clip_path.stem)
        progress.step("comparing")
        if args.plot:
            from .evaluation.plot import plot_point_errors

            t = np.arange(report.frames) * actor.truth.frame_time_s
            for p in plot_point_errors(Path(args.plot), f"{clip_path.stem}_{args.solver}", t, series):
                report.notes = (report.notes + f" plot: {p}").strip()
        progress.step("done")
        progress.close()
        reports.append(report)
    if args.json:
        out = [r.to_json_dict() for r in reports]
        print(json.dumps(out[0] if len(out) == 1 else out, indent=2))
    else:
        for r in reports:
            print(r.format_table())
    return 0


def cmd_export_mesh(args: argparse.Namespace) -> int:
    from .mesh.gltf import body_glb
    from .skeleton import BodyDimensions, build_skeleton

    body = {}
    if args.body_json:
        body = json.loads(Path(args.body_json).read_text(encoding="utf-8"))
        if not isinstance(body, dict):
            raise UsageError(f"{args.body_json}: expected a JSON object of body dimensions in metres")
    if args.height is not None:
        body["height"] = args.height
    skeleton = build_skeleton(BodyDimensions.from_dict(body))
    data = body_glb(skeleton)
    Path(args.output).write_bytes(data)
    print(f"wrote {args.output}: {len(data)} bytes, {skeleton.n_joints} joint nodes, "
          f"height {skeleton.dims.height:.3f} m")
    return 0


# --- parser ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="avatar-server",
        description="Drive full H-Anim avatars from four 6-DoF trackers (head, pelvis, both hands).",
    )
    p.add_argument("--version", action="version", version=f"avatar-server {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    solvers = sorted(SOLVERS)

    d = sub.add_parser("demo", help="solve the bundled default recording and print a per-joint summary")
    d.add_argument("--solver", choices=solvers, default=DEFAULT_SOLVER)
    d.set_defaults(func=cmd_demo)

    c = sub.add_parser("convert", help="turn a BVH clip or a sensor CSV into a recording")
    c.add_argument("input", help="a .bvh clip or a .csv of sensor samples (docs/recording-format.md)")
    c.add_argument("output", help="the recording to write (.avrec)")
    c.add_argument("--bvh-scale", type=float, default=None, help="metres per BVH unit (default: detected)")
    c.add_argument("--position-unit", choices=("m", "cm", "mm"), default="m", help="CSV position unit")
    c.add_argument("--quat-order", choices=("wxyz", "xyzw"), default="wxyz", help="CSV quaternion column order")
    c.add_argument("--height", type=float, default=None, help="CSV: the user's height in metres")
    c.add_argument("--calibration-s", type=float, default=None,
                   help="CSV: the first S seconds are the calibration pose (default: typical mounts)")
    c.set_defaults(func=cmd_convert)

    s = sub.add_parser("solve", help="solve a recording offline")
    s.add_argument("recording")
    s.add_argument("--solver", choices=solvers, default=DEFAULT_SOLVER)
    s.add_argument("--out", help="write the avatar's motion as BVH (H-Anim joint names, metres, Y up)")
    s.add_argument("--units", choices=("m", "cm"), default="m", help="length unit of the written BVH")
    s.set_defaults(func=cmd_solve)

    e = sub.add_parser("evaluate", help="solve a mocap clip's synthesized sensors and compare with the clip")
    e.add_argument("clips", nargs="+", metavar="CLIP.bvh")
    e.add_argument("--solver", choices=solvers + ["trivial"], default=DEFAULT_SOLVER)
    e.add_argument("--bvh-scale", type=float, default=None, help="metres per BVH unit (default: detected)")
    e.add_argument("--json", action="store_true", help="print one JSON object (docs/evaluation.md)")
    e.add_argument("--plot", metavar="DIR", help="write per-joint-group error over time as PNG into DIR")
    e.set_defaults(func=cmd_evaluate)

    m = sub.add_parser("export-mesh", help="write the avatar's body as a posable glTF binary (.glb)")
    m.add_argument("output", metavar="OUT.glb")
    m.add_argument("--height", type=float, default=None, help="body height in metres (default 1.75)")
    m.add_argument("--body-json", metavar="FILE",
                   help="a JSON object of body dimensions in metres (docs/conventions.md section 6)")
    m.set_defaults(func=cmd_export_mesh)

    add_daemon_commands(sub)  # serve, record
    add_device_commands(sub)  # devices, emulate

    w = sub.add_parser("watch", help="connect to a running daemon and show its avatars live (docs/watch.md)")
    add_watch_arguments(w)
    w.set_defaults(func=run_watch)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as e:
        print(f"avatar-server: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except AvatarError as e:
        print(f"avatar-server: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except (OSError, ValueError) as e:
        print(f"avatar-server: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
