"""The solve loop: ticks the scene, encodes each avatar once and hands the bytes on.

Each tick (docs/config.md, [tick]): copy the newest sample of every sensor
(:meth:`Scene.snapshot`, on the event loop's thread), solve every group in one batched
call and encode every avatar's pose once, all avatars in one encoder call (on the loop's
own thread by default; with ``solve_on = "thread"`` on one worker thread, so sockets could
be served while numpy runs, at the cost of two hand-offs and contention for the GIL), then
give the :class:`Tick` to the broadcaster. With policy
"input" a tick starts as soon as new samples arrived, at most ``rate_hz`` times a
second on average (:mod:`.pacing`); with "fixed" it runs on a ``rate_hz`` clock. A tick
that cannot start on time because the previous solve overran is skipped, never queued.

Control actions (context, calibrate, reload) change solver or encoder state, so they
run on the loop's thread between solves: :meth:`SolveLoop.control`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from ..wire import AvatarStream
from .broadcast import AvatarFrame, Broadcaster, Tick
from .codec import TickEncoder
from .config import TickConfig
from .metrics import Metrics
from .pacing import TickPacer
from .scene import Avatar, GroupInput, Scene, SolvedAvatar

log = logging.getLogger("avatar_server.daemon.loop")


FAILURE_LOG_S = 10.0
"""While ticks keep failing, one log line this often (the first failure logs its traceback)."""

TickObserver = Callable[[Tick, list[SolvedAvatar]], None]
"""Called after each published tick with what was solved (tests and benchmarks use it)."""


class SolveLoop:
    def __init__(self, scene: Scene, broadcaster: Broadcaster, metrics: Metrics, tick: TickConfig, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.scene, self.broadcaster, self.metrics, self.cfg, self.clock = scene, broadcaster, metrics, tick, clock
        self.codec = TickEncoder()
        self.seq = 0
        self.observers: list[TickObserver] = []
        self._input = asyncio.Event()
        self._solving = False
        self._pending: list[tuple[Callable[[], Any], asyncio.Future]] = []
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="solve")
        self.failing = 0  # ticks failed in a row
        self._failure_logged_s = 0.0

    @property
    def encoders(self) -> dict[int, AvatarStream]:
        """avatar id -> its wire stream (error bound, last frame)."""
        return self.codec.streams

    # --- inputs and control ---------------------------------------------------------------

    def notify_input(self) -> None:
        """A source delivered samples (called by the sample sink)."""
        self._input.set()

    def new_stream(self, avatar: Avatar) -> None:
        """Give an avatar a fresh encoder (it joined, or its skeleton changed): clients
        get a keyframe of it next. Call between solves (inside :meth:`control`)."""
        self.codec.new_stream(avatar)
        self.broadcaster.forget_avatar(avatar.id)

    def drop_stream(self, avatar_id: int) -> None:
        self.codec.drop(avatar_id)

    async def control(self, action: Callable[[], Any]) -> Any:
        """Run action on the loop's thread while no solve is in flight; its result or exception."""
        if not self._solving:
            return action()
        fut = asyncio.get_running_loop().create_future()
        self._pending.append((action, fut))
        return await fut

    def _run_pending(self) -> None:
        pending, self._pending = self._pending, []
        for action, fut in pending:
            if fut.done():
                continue
            try:
                fut.set_result(action())
            except Exception as e:
                fut.set_exception(e)

    # --- ticking ----------------------------------------------------------------------------

    def _solve_and_encode(self, inputs: list[GroupInput]) -> tuple[list[SolvedAvatar], list[AvatarFrame]]:
        """The worker thread's part: solve every group, encode every avatar once (one call)."""
        solved = Scene.solve(inputs)
        sections = self.codec.encode(solved, self.clock())
        return solved, [AvatarFrame(sec, s.t_sample_s) for sec, s in zip(sections, solved, strict=True)]

    async def tick_once(self) -> Tick | None:
        """Snapshot, solve, encode, publish; None when no group had fresh input."""
        # Give way once before the snapshot: every other task runs (clients' reads and sends;
        # without an await a tick that is always due would starve them), and so do the sources
        # whose samples fell due in the same moment as the one that woke this tick. Sources
        # replaying in step (and one device's sensors read in one chunk) then meet in one tick,
        # instead of all but the first waiting a period for the next.
        await asyncio.sleep(0)
        # this snapshot takes every sample delivered so far: their wake-ups are spent (else the
        # loop would tick again at once for nothing, and use up the rate budget)
        self._input.clear()
        inputs = self.scene.snapshot()
        if not inputs:
            return None
        for gi in inputs:
            for a in gi.members:
                if a.id not in self.codec:
                    self.new_stream(a)
        t0 = time.perf_counter()
        self._solving = True
        try:
            if self.cfg.solve_on == "loop":
                solved, frames = self._solve_and_encode(inputs)
            else:
                solved, frames = await asyncio.get_running_loop().run_in_executor(
                    self._executor, self._solve_and_encode, inputs)
            self.metrics.solve_s.observe(time.perf_counter() - t0)
            self.seq += 1
            tick = Tick(self.seq, self.clock(), tuple(frames))
            self.metrics.ticks += 1
            self.metrics.frames_solved += len(frames)
            self.broadcaster.publish(tick)
            for obs in self.observers:
                obs(tick, solved)
        finally:
            # Control actions wait for the tick to be published, so an avatar removed
            # meanwhile never appears in a frame after its "left" event.
            self._solving = False
            self._run_pending()
        return tick

    async def run(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        next_start = self.clock()
        pacer = TickPacer(self.cfg.rate_hz)
        while True:
            start = None
            if self.cfg.policy == "input":
                await self._input.wait()
                wait = pacer.wait_s(self.clock())
                if wait > 0:
                    await asyncio.sleep(wait)
                start = self.clock()
            else:
                wait = next_start - self.clock()
                if wait > 0:
                    await asyncio.sleep(wait)
                now = self.clock()
                late = int((now - next_start) // period)
                if late > 0:
                    self.metrics.ticks_skipped += late
                next_start += (late + 1) * period
            tick, failed = None, False
            try:
                tick = await self.tick_once()
            except asyncio.CancelledError:
                raise
            except Exception:
                # A solver or encoder bug must not take the daemon down: counted, logged (the first
                # failure of a run with its traceback, then a line every FAILURE_LOG_S), and the
                # loop goes on; a run of failures makes /healthz report not ok.
                self._tick_failed()
                failed = True
            if start is not None and (failed or tick is not None):
                pacer.started(start)  # a tick that found nothing new uses none of the rate budget
            if tick is not None and self.failing:
                log.warning("solve ticks succeed again", extra={"failed_ticks": self.failing})
                self.failing = 0

    def _tick_failed(self) -> None:
        self.metrics.ticks_failed += 1
        self.failing += 1
        now = self.clock()
        if self.failing == 1:
            log.exception("solve tick failed")
            self._failure_logged_s = now
        elif now - self._failure_logged_s >= FAILURE_LOG_S:
            log.error("solve ticks still failing", extra={"failed_ticks": self.failing})
            self._failure_logged_s = now

    def close(self) -> None:
        """Wait for an in-flight solve (at most one tick) and stop the worker thread."""
        self._executor.shutdown(wait=True, cancel_futures=True)
