"""Fan-out of solved frames to websocket clients, a slow client never hurting the rest.

docs/style.md section 8: one send task per client, each with a *slot* that holds only
the newest encoded section of each avatar. :meth:`Broadcaster.publish` never awaits: it
drops the tick's sections into every client's slot (replacing an unsent older one,
which counts as a drop for that client) and wakes its task. The task takes what the
slot holds, builds one frame message and awaits the socket; while it waits the slot
keeps filling, so a stalled client holds at most one frame per avatar and gets fewer
frames, never a growing buffer, and the others are not slowed.

Events (:meth:`Broadcaster.tell`) take the same way as frames, in order: a client's queued
events go out before its next frame, so a "skeleton changed" always precedes the keyframe
it announces.

A client that has kept up (its task idle, nothing queued, its socket's user-space write
buffer empty, no rate limit) skips the task: :meth:`Broadcaster.publish` writes its message synchronously
through its :class:`DirectSend`, as websockets' own ``broadcast()`` does. Waking 100 send
tasks a tick cost more than the writes themselves. A client whose socket is backed up
takes the task path, so it still gets backpressure and newest-only frames.

The codec encodes every avatar frame once, as a keyframe and a delta from the avatar's
previous frame (:class:`avatar_server.wire.Section`). Each client remembers the last
frame of each avatar it was sent; ``Section.bytes_for`` then gives it the delta, a
delta from that older frame (after a drop or a rate skip; built once per section and
shared), or the keyframe (a new or re-subscribed client, a new stream after a reload
or recalibration, or a base too old to remember).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from ..wire import Section
from .metrics import ClientStats, Metrics

log = logging.getLogger("avatar_server.daemon.broadcast")

MAX_QUEUED_EVENTS = 256
"""Events a client may hold unsent; past that it is cut off (:class:`ClientTooSlow`)."""

Assemble = Callable[[int, float, list[bytes]], bytes]
"""(seq, t_send_s, sections) -> one frame message (the wire codec's assemble_frame_message)."""


class ClientTooSlow(Exception):
    """A client left more than MAX_QUEUED_EVENTS events unread: its connection should be closed."""


@dataclass(frozen=True)
class DirectSend:
    """A synchronous way to a client's socket: ``ready()`` is True when a message written
    now goes straight out (connection open, nothing queued in user space); ``write(msg)``
    then queues the whole message on the transport without awaiting."""

    ready: Callable[[], bool]
    write: Callable[[bytes], None]


@dataclass(frozen=True)
class AvatarFrame:
    """One avatar's encoded frame of a tick: the wire section (``.avatar_id``,
    ``.frame``, ``.bytes_for(last_frame)``) and the newest sensor sample's time."""

    section: Section
    t_sample_s: float

    @property
    def avatar_id(self) -> int:
        return self.section.avatar_id


@dataclass(frozen=True)
class Tick:
    """Everything one solve tick produced, as handed to the broadcaster.

    ``messages`` caches the frame messages built from this tick alone, keyed by the
    avatars and the base frames they were encoded against: clients that kept up all get
    the same bytes, assembled once.
    """

    seq: int
    t_send_s: float
    frames: tuple[AvatarFrame, ...]
    messages: dict = field(default_factory=dict, compare=False, repr=False)
    by_avatar: dict = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "by_avatar", {f.avatar_id: f for f in self.frames})


class Client:
    """One connected client: its subscription, rate, slot and send task."""

    def __init__(self, client_id: int, send: Callable[[bytes], Awaitable[None]], stats: ClientStats,
                 *, subscription: frozenset[int] | None = None, rate_hz: float | None = None,
                 direct: DirectSend | None = None) -> None:
        self.id = client_id
        self._send = send
        self.direct = direct
        self.sending = False  # the task is awaiting the socket: a direct write would overtake it
        self.events: deque[bytes] = deque()  # told, not yet sent: they go before the next frame
        self.on_error: Callable[[Client, BaseException], None] | None = None
        self.stats = stats
        self.subscription = subscription  # None: every avatar
        self.rate_hz = rate_hz  # None: every tick
        self.slot: dict[int, AvatarFrame] = {}
        self.slot_seq = 0
        self.slot_t_send_s = 0.0
        self._slot_tick: Tick | None = None  # the tick that filled the whole slot, if one did
        self.sent_frame: dict[int, int] = {}  # avatar -> the frame number last sent
        self.wake = asyncio.Event()
        self.task: asyncio.Task | None = None
        self._next_send_s = 0.0
        self._pacing = False

    def wants(self, avatar_id: int) -> bool:
        return self.subscription is None or avatar_id in self.subscription

    def subscribe(self, avatars: frozenset[int] | None) -> None:
        """Change the subscription; newly added avatars start with a keyframe."""
        self.subscription = avatars
        self.sent_frame.clear()  # the protocol: a subscribe forces keyframes
        for a in list(self.slot):
            if not self.wants(a):
                del self.slot[a]

    def offer(self, tick: Tick) -> bool:
        """Put the tick's sections into the slot (never blocks). True if it took any: the
        caller then sends the slot now (:meth:`send_now`) or wakes the task."""
        if not tick.frames:
            return False
        if not self.slot and self.subscription is None:
            self.slot = dict(tick.by_avatar)  # the usual case: a client of every avatar that kept up
            took = len(self.slot)
        else:
            took = 0
            for f in tick.frames:
                if not self.wants(f.avatar_id):
                    continue
                if f.avatar_id in self.slot:
                    # The older one was never sent: skipped on purpose while the client's rate
                    # interval runs, else dropped because the client is behind.
                    if self._pacing:
                        self.stats.rate_skips += 1
                    else:
                        self.stats.drops += 1
                self.slot[f.avatar_id] = f
                took += 1
        if took:
            self.slot_seq, self.slot_t_send_s = tick.seq, tick.t_send_s
            self._slot_tick = tick if took == len(self.slot) else None
        return bool(took)

    def take(self) -> tuple[int, float, list[bytes], float] | None:
        """Empty the slot into one message's sections: (seq, t_send_s, sections, newest sample time)."""
        if not self.slot:
            return None
        sections = []
        newest = -float("inf")
        for aid, f in self.slot.items():
            sections.append(f.section.bytes_for(self.sent_frame.get(aid)))
            self.sent_frame[aid] = f.section.frame
            newest = max(newest, f.t_sample_s)
        self.slot = {}
        self._slot_tick = None
        return self.slot_seq, self.slot_t_send_s, sections, newest

    def take_message(self, assemble: Assemble) -> tuple[bytes, float] | None:
        """Empty the slot into one frame message: (bytes, newest sample time). A slot that
        one tick filled reuses the message another client with the same bases was given."""
        tick = self._slot_tick
        if tick is None or not self.slot:
            got = self.take()
            if got is None:
                return None
            seq, t_send, sections, newest = got
            return assemble(seq, t_send, sections), newest
        sent = self.sent_frame
        key = (tuple(self.slot), tuple(map(sent.get, self.slot)))
        hit = tick.messages.get(key)
        if hit is None:
            seq, t_send, sections, newest = self.take()
            hit = tick.messages[key] = (assemble(seq, t_send, sections), newest)
        else:
            for aid, f in self.slot.items():
                sent[aid] = f.section.frame
            self.slot = {}
            self._slot_tick = None
        return hit

    def direct_ready(self) -> bool:
        """A message written now goes out in order, with nothing of this client's before it."""
        d = self.direct
        return d is not None and not self.sending and not self.events and d.ready()

    def can_send_now(self) -> bool:
        """True if the slot can go out synchronously (no rate limit to honour)."""
        return self.rate_hz is None and self.direct_ready()

    def write_direct(self, msg: bytes) -> bool:
        """Write msg synchronously; False if that failed, and the client falls back to its
        task for good, starting again from keyframes (the message may not have gone)."""
        try:
            self.direct.write(msg)
            return True
        except Exception as e:  # noqa: BLE001 - the task's own send reports the failure
            log.debug("direct send failed", extra={"client": self.id, "error": repr(e)})
            self.direct = None
            self.sent_frame.clear()
            return False

    def send_now(self, assemble: Assemble, metrics: Metrics, now: float) -> bool:
        """Write the slot's message synchronously (only when :meth:`can_send_now`); False
        if the write failed."""
        got = self.take_message(assemble)
        if got is None:
            return True
        msg, newest = got
        if not self.write_direct(msg):
            return False
        self._sent(msg, newest, metrics, now)
        return True

    def _sent(self, msg: bytes, newest: float, metrics: Metrics, now: float) -> None:
        self.stats.frames_sent += 1
        self.stats.bytes_sent += len(msg)
        metrics.frames_sent += 1
        metrics.bytes_sent += len(msg)
        metrics.latency_s.observe(max(0.0, now - newest))

    async def _send_awaited(self, msg: bytes) -> None:
        self.sending = True
        try:
            await self._send(msg)
        finally:
            self.sending = False

    async def run(self, assemble: Assemble, metrics: Metrics, clock: Callable[[], float]) -> None:
        """The send task: wait for the slot, send queued events, honour the rate, send the
        frame, repeat until cancelled."""
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.events:
                await self._send_awaited(self.events.popleft())
            if self.rate_hz:
                now = clock()
                if now < self._next_send_s:
                    # Sleep out the rate interval; frames offered meanwhile replace each other.
                    self._pacing = True
                    try:
                        await asyncio.sleep(self._next_send_s - now)
                    finally:
                        self._pacing = False
                self._next_send_s = max(self._next_send_s + 1.0 / self.rate_hz, clock())
            got = self.take_message(assemble)
            if got is None:
                continue
            msg, newest = got
            await self._send_awaited(msg)
            self._sent(msg, newest, metrics, clock())


@dataclass
class Broadcaster:
    """All connected clients; :meth:`publish` fans a tick out to their slots."""

    assemble: Assemble
    metrics: Metrics
    clock: Callable[[], float] = time.monotonic
    clients: dict[int, Client] = field(default_factory=dict)
    _next_id: int = 1

    def add(self, send: Callable[[bytes], Awaitable[None]], *, on_error: Callable[[Client, BaseException], None]
            | None = None, direct: DirectSend | None = None) -> Client:
        """Register a client and start its send task (``direct``: see :class:`DirectSend`)."""
        cid = self._next_id
        self._next_id += 1
        stats = ClientStats()
        self.metrics.clients[cid] = stats
        c = Client(cid, send, stats, direct=direct)
        c.on_error = on_error
        self.clients[cid] = c
        c.task = asyncio.get_running_loop().create_task(self._run(c), name=f"send-{cid}")
        return c

    async def _run(self, c: Client) -> None:
        try:
            await c.run(self.assemble, self.metrics, self.clock)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # a closed socket ends this client only
            if c.on_error is not None:
                c.on_error(c, e)

    async def remove(self, c: Client) -> None:
        self.clients.pop(c.id, None)
        self.metrics.clients.pop(c.id, None)
        if c.task is not None and not c.task.done():
            c.task.cancel()
            try:
                await c.task
            except asyncio.CancelledError:
                pass

    def publish(self, tick: Tick) -> None:
        """Offer a tick to every client: written at once to those that kept up, else left in
        the slot for the client's task. Synchronous: a slow client cannot stall it."""
        now = None
        for c in self.clients.values():
            if not c.offer(tick):
                continue
            if c.can_send_now():
                if now is None:
                    now = self.clock()
                if c.send_now(self.assemble, self.metrics, now):
                    continue
            c.wake.set()

    def tell(self, message: bytes) -> None:
        """Send a message that is not a frame (an event) to every client, ordered with its
        frames: written now to a client with nothing queued, else queued before its next
        frame. A client with MAX_QUEUED_EVENTS unsent is reported to its ``on_error`` with
        :class:`ClientTooSlow` and gets no more."""
        for c in list(self.clients.values()):
            if c.direct_ready() and c.write_direct(message):
                continue
            if len(c.events) >= MAX_QUEUED_EVENTS:
                self.clients.pop(c.id, None)
                if c.task is not None:
                    c.task.cancel()
                if c.on_error is not None:
                    c.on_error(c, ClientTooSlow(f"client {c.id} left {len(c.events)} events unread"))
                    c.on_error = None  # reported once
                continue
            c.events.append(message)
            c.wake.set()

    def forget_avatar(self, avatar_id: int) -> None:
        """An avatar left the scene or got a new stream: clear it from every slot, so
        each client's next frame of it is a keyframe."""
        for c in self.clients.values():
            c.slot.pop(avatar_id, None)
            c.sent_frame.pop(avatar_id, None)
