"""Real-time replay: the asyncio producer that runs a :class:`~.sources.ReplayCursor`.

It sleeps until the next sample is due on the host clock and hands every sample due
by then (one batch) to the sink, as a tracker driver would deliver them. Clients steer
it with play, pause, seek and rate (:meth:`ReplaySource.control`, protocol/SPEC.md
message 20): while paused, or after a non-looping replay has ended, it emits nothing
and waits for the next control; ``on_wrap`` is called when a looping replay starts
over.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable

from ..wire import ReplayState
from .config import SourceConfig
from .sources import ReplayCursor, SampleSink, SourceData

log = logging.getLogger("avatar_server.daemon.replay")

LONG_WAIT_S = 0.05
"""Waits longer than this also wake on a control message (shorter ones just sleep)."""


class ReplaySource:
    """Replays a source in real time from its timestamps into a sink (an asyncio task)."""

    def __init__(self, name: str, data: SourceData, cfg: SourceConfig, sink: SampleSink,
                 clock: Callable[[], float] = time.monotonic, on_wrap: Callable[[], None] | None = None,
                 start_host_s: float | None = None) -> None:
        """``start_host_s``: the host time the replay starts from (default now). Replays
        started together should share one, so that recordings with the same frame times
        deliver their samples in step and meet in one solve tick."""
        self.name, self.data, self.cfg, self.sink, self.clock = name, data, cfg, sink, clock
        self.on_wrap = on_wrap
        start = clock() if start_host_s is None else float(start_host_s)
        self.cursor = ReplayCursor(data, start, rate=cfg.rate, loop=cfg.loop, seek_s=cfg.seek_s)
        self._changed = asyncio.Event()

    def state(self, host_s: float | None = None) -> ReplayState:
        """Where the replay is at a host time (default now)."""
        cur = self.cursor
        now = self.clock() if host_s is None else host_s
        return ReplayState(cur.position_s(now), cur.duration_s, cur.rate, cur.paused)

    def control(self, action: str, host_s: float, position_s: float | None = None,
                rate: float | None = None) -> None:
        """Apply "play", "pause", "seek" (to position_s) or "rate" at host time host_s."""
        cur = self.cursor
        if action == "play":
            cur.play(host_s)
        elif action == "pause":
            cur.pause(host_s)
        elif action == "seek":
            cur.seek(position_s, host_s)
        elif action == "rate":
            cur.set_rate(rate, host_s)
        else:
            raise ValueError(f"unknown replay action {action!r}")
        log.info("replay control", extra={"avatar": self.name, "action": action,
                                          "position_s": round(cur.position_s(host_s), 3), "rate": cur.rate,
                                          "paused": cur.paused})
        self._changed.set()

    async def _wait(self, delay: float) -> None:
        """Sleep ``delay`` seconds (inf: until a control), waking early on a control if long."""
        if delay <= LONG_WAIT_S:
            await asyncio.sleep(delay)
            return
        self._changed.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._changed.wait(), None if math.isinf(delay) else delay)

    async def run(self) -> None:
        cur = self.cursor
        log.info("replay started", extra={"avatar": self.name, "source": self.data.label,
                                          "rate": self.cfg.rate, "loop": self.cfg.loop})
        wraps, ended = cur.wraps, False
        while True:
            due = cur.next_due_s()
            if due is None:
                if not ended:
                    log.info("replay finished", extra={"avatar": self.name, "samples": cur.emitted})
                ended = True
                await self._wait(math.inf)  # a seek starts it again
                continue
            ended = False
            delay = due - self.clock()
            if delay > 0:
                await self._wait(delay)
                continue
            samples, raws = cur.take_due(self.clock())
            if samples:
                self.sink(samples, raws)
            if cur.wraps != wraps:
                wraps = cur.wraps
                if self.on_wrap is not None:
                    self.on_wrap()
