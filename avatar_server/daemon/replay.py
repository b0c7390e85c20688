"""Real-time replay: the asyncio producer that runs a :class:`~.sources.ReplayCursor`.

It sleeps until the next sample is due on the host clock and hands every sample due
by then (one batch) to the sink, as a tracker driver would deliver them.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

from .config import SourceConfig
from .sources import ReplayCursor, SampleSink, SourceData

log = logging.getLogger("avatar_server.daemon.replay")


class ReplaySource:
    """Replays a source in real time from its timestamps into a sink (an asyncio task)."""

    def __init__(self, name: str, data: SourceData, cfg: SourceConfig, sink: SampleSink,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.name, self.data, self.cfg, self.sink, self.clock = name, data, cfg, sink, clock
        self.cursor: ReplayCursor | None = None

    async def run(self) -> None:
        self.cursor = cur = ReplayCursor(self.data, self.clock(), rate=self.cfg.rate, loop=self.cfg.loop,
                                         seek_s=self.cfg.seek_s)
        log.info("replay started", extra={"avatar": self.name, "source": self.data.label,
                                          "rate": self.cfg.rate, "loop": self.cfg.loop})
        while True:
            due = cur.next_due_s()
            if due is None:
                log.info("replay finished", extra={"avatar": self.name, "samples": cur.emitted})
                return
            delay = due - self.clock()
            if delay > 0:
                await asyncio.sleep(delay)
            samples, raws = cur.take_due(self.clock())
            if samples:
                self.sink(samples, raws)
