"""``avatar-server watch URL``: a live view of a running daemon, as one of its clients sees it.

Built on the Python client (``clients/python``, package ``avatar_client``), which it
exercises end to end: connect, hello, subscribe, decode every frame. Every second it
prints one line per avatar (frame rate, latency, posture, stale sensors, bytes per
frame); ``--frames N`` stops once every watched avatar has N frames; ``--json``
prints one summary object instead (docs/watch.md lists its fields and units).

Latency: the frame's timestamps are on the server's monotonic clock (SPEC 1). The
pipeline latency ``t_send - t_sensor`` is measurable from anywhere; the end-to-end
latency ``receipt - t_sensor`` only when this process reads the same clock (same
host; the client detects it from the hello), else it is reported as null.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np

from .errors import InputError, UsageError

LIVE_WINDOW_S = 1.0
"""The live line's rate and latency are over the frames of the last second (server clock)."""


@dataclass
class AvatarWatch:
    """What watch has seen of one avatar. Times in seconds, sizes in bytes."""

    avatar_id: int
    name: str
    frames: int = 0
    keyframes: int = 0
    t_send_s: list[float] = field(default_factory=list)
    latency_s: list[float] = field(default_factory=list)
    pipeline_s: list[float] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)
    section_bytes: list[int] = field(default_factory=list)
    posture: str = ""
    stale: tuple[str, ...] = ()
    recent: deque = field(default_factory=deque)  # (t_send_s, latency_s or None, pipeline_s, bytes)

    def add(self, pose, nbytes: int) -> None:
        self.frames += 1
        self.keyframes += pose.is_keyframe
        self.t_send_s.append(pose.t_send_s)
        if pose.latency_s is not None:
            self.latency_s.append(pose.latency_s)
        self.pipeline_s.append(pose.pipeline_latency_s)
        self.solve_s.append(pose.solve_us * 1e-6)
        self.section_bytes.append(nbytes)
        self.posture, self.stale = pose.posture_name, pose.stale_sensors()
        self.recent.append((pose.t_send_s, pose.latency_s, pose.pipeline_latency_s, nbytes))
        while self.recent and self.recent[0][0] < pose.t_send_s - LIVE_WINDOW_S:
            self.recent.popleft()

    def line(self) -> str:
        r = list(self.recent)
        rate = _rate([x[0] for x in r])
        lat = [x[1] for x in r if x[1] is not None]
        pipe = [x[2] for x in r]
        lat_txt = f"{np.median(lat) * 1e3:6.1f} ms" if lat else "     - ms"
        pipe_txt = f"{np.median(pipe) * 1e3:5.1f}" if pipe else "    -"
        size = f"{np.mean([x[3] for x in r]):6.1f}" if r else "     -"
        rate_txt = f"{rate:6.1f}" if rate is not None else "     -"
        stale = ",".join(self.stale) or "-"
        return (f"{self.name[:16]:<16} #{self.avatar_id:<3} {rate_txt} Hz  latency {lat_txt} "
                f"(pipeline {pipe_txt})  {self.posture or '-':<14} stale {stale:<22} {size} B/frame")

    def summary(self) -> dict:
        return {
            "id": self.avatar_id, "name": self.name, "frames": self.frames, "keyframes": self.keyframes,
            "rate_hz": _round(_rate(self.t_send_s), 2),
            "latency_ms": _percentiles(self.latency_s), "pipeline_ms": _percentiles(self.pipeline_s),
            "solve_ms": _percentiles(self.solve_s),
            "bytes_per_frame": _round(float(np.mean(self.section_bytes)) if self.section_bytes else None, 1),
            "posture": self.posture or None, "stale_sensors": list(self.stale),
        }


def _rate(t_s: list[float]) -> float | None:
    if len(t_s) < 2 or t_s[-1] <= t_s[0]:
        return None
    return (len(t_s) - 1) / (t_s[-1] - t_s[0])


def _round(x: float | None, nd: int) -> float | None:
    return None if x is None else round(float(x), nd)


def _percentiles(values_s: list[float]) -> dict | None:
    if not values_s:
        return None
    p50, p99 = np.percentile(np.asarray(values_s) * 1e3, [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}


class Watch:
    """The counters of one watch session (pure: frames in, lines and a summary out)."""

    def __init__(self, client) -> None:
        self.client = client
        self.avatars: dict[int, AvatarWatch] = {}
        self.messages = 0
        self.message_bytes = 0
        self.server_errors = 0

    def add(self, frame, wanted: set[int] | None = None) -> None:
        """Count a frame message; only the ``wanted`` avatars' sections (None: all). Until
        the server has the subscription a new client gets every avatar."""
        self.messages += 1
        self.message_bytes += frame.nbytes
        sizes = frame.section_bytes()
        for aid, pose in frame.avatars.items():
            if wanted is not None and aid not in wanted:
                continue
            aw = self.avatars.get(aid)
            if aw is None:
                aw = self.avatars[aid] = AvatarWatch(aid, pose.name)
            aw.add(pose, sizes.get(aid, 0))

    def reached(self, n: int, wanted: set[int] | None) -> bool:
        """Every watched avatar (the subscribed ones, or all the server has) has n frames."""
        ids = wanted if wanted is not None else set(self.client.avatars)
        return bool(ids) and all(aid in self.avatars and self.avatars[aid].frames >= n for aid in ids)

    def lines(self) -> list[str]:
        return [self.avatars[aid].line() for aid in sorted(self.avatars)]

    def summary(self, url: str, duration_s: float, complete: bool) -> dict:
        c = self.client
        return {
            "url": url, "server": c.hello.server, "protocol": c.hello.protocol,
            "duration_s": round(duration_s, 3), "complete": complete,
            "clock": "shared" if c.clock_shared else "separate",
            "messages": self.messages,
            "bytes_per_message": round(self.message_bytes / self.messages, 1) if self.messages else None,
            "decode_errors": c.stats.decode_errors, "resyncs": c.stats.resyncs,
            "server_errors": self.server_errors, "frames_dropped": c.stats.frames_dropped,
            "avatars": [self.avatars[aid].summary() for aid in sorted(self.avatars)],
        }


def _avatar_arg(s: str) -> int | str:
    return int(s) if s.isdigit() else s


def add_watch_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("url", metavar="URL", help="the daemon's websocket URL, e.g. ws://127.0.0.1:8765")
    p.add_argument("--frames", type=int, metavar="N", help="stop once every watched avatar has N frames")
    p.add_argument("--json", action="store_true", help="print one summary object at the end (docs/watch.md)")
    p.add_argument("--avatar", action="append", type=_avatar_arg, metavar="ID|NAME",
                   help="watch only this avatar (repeatable; default: all)")
    p.add_argument("--rate", type=float, metavar="HZ", help="ask for at most HZ frames a second per avatar")
    p.add_argument("--timeout", type=float, metavar="S", help="stop after S seconds (exit 1 if N was not reached)")


async def watch(url: str, *, frames: int | None = None, as_json: bool = False, avatars=None,
                rate_hz: float | None = None, timeout_s: float | None = None, interval_s: float = 1.0,
                out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Watch a daemon; the exit code (0, or 1 when --frames was not reached or a fatal error came).
    out, err: where lines and the summary go, and messages (default: sys.stdout, sys.stderr)."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    try:
        from avatar_client import AvatarClient, ClientError, Frame, ServerError
    except ImportError:
        raise UsageError("watch needs the Python client: pip install -e clients/python") from None
    from websockets.exceptions import WebSocketException

    if frames is not None and frames < 1:
        raise UsageError("--frames must be at least 1")
    try:
        client = await AvatarClient.open(url)
    except (OSError, ClientError, WebSocketException) as e:
        raise InputError(f"cannot watch {url}: {e}") from None
    w = Watch(client)
    live = not as_json
    tty = live and out.isatty()
    printed = 0
    t0 = time.monotonic()
    deadline = None if timeout_s is None else t0 + timeout_s
    next_print = t0 + interval_s
    code, complete = 0, frames is None
    try:
        try:
            wanted = None if avatars is None else {client.avatar_id(a) for a in avatars}
        except KeyError as e:
            raise UsageError(f"--avatar: {e.args[0]}") from None
        await client.subscribe(None if wanted is None else sorted(wanted), rate_hz)
        while True:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                if frames is not None:
                    print(f"avatar-server: watch: {timeout_s:g} s passed before every avatar had {frames} frames",
                          file=err)
                    code = 1
                break
            wait = next_print - now if live else None
            if deadline is not None:
                wait = deadline - now if wait is None else min(wait, deadline - now)
            try:
                item = await client.recv(timeout_s=max(wait, 0.0) if wait is not None else None)
            except TimeoutError:
                item = None
            except ServerError as e:
                w.server_errors += 1
                print(f"avatar-server: watch: {e}", file=err)
                if e.fatal:
                    code = 1
                    break
                continue
            if isinstance(item, Frame):
                w.add(item, wanted)
                if frames is not None and w.reached(frames, wanted):
                    complete = True
                    break
            if live and time.monotonic() >= next_print:
                printed = _print_lines(w.lines(), printed, tty, out)
                next_print += interval_s * max(1, int((time.monotonic() - next_print) // interval_s) + 1)
    except asyncio.CancelledError:  # Ctrl-C: stop and report what was seen
        pass
    except ClientError as e:  # the connection closed
        print(f"avatar-server: watch: {e}", file=err)
        code = 1
    finally:
        await client.close()
    if as_json:
        print(json.dumps(w.summary(url, time.monotonic() - t0, complete), indent=2), file=out)
    elif w.avatars:
        _print_lines(w.lines(), printed, tty, out)
    return code


def _print_lines(lines: list[str], printed: int, tty: bool, out: TextIO) -> int:
    """Print the avatar lines; on a terminal, over the previous ones. The number printed."""
    if tty and printed:
        out.write(f"\x1b[{printed}F")
    out.write("".join(f"{line}\x1b[K\n" if tty else f"{line}\n" for line in lines))
    if not tty and len(lines) > 1:
        out.write("\n")
    out.flush()
    return len(lines)


def run_watch(args: argparse.Namespace) -> int:
    """The ``avatar-server watch`` command."""
    return asyncio.run(watch(args.url, frames=args.frames, as_json=args.json, avatars=args.avatar,
                             rate_hz=args.rate, timeout_s=args.timeout))
