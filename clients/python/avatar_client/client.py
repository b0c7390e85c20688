"""The asyncio client: connect, read the hello, subscribe, iterate decoded frames.

::

    async with AvatarClient.connect("ws://127.0.0.1:8765", token=None) as c:
        print(c.hello.server, [a.name for a in c.hello.avatars])
        await c.subscribe()                       # all avatars (the default); or avatars=[0, "walker"], rate_hz=30
        async for frame in c.frames():
            pose = frame.avatars[0]
            pose.local_quat                       # (J, 4) local rotations, (w, x, y, z)
            pose.world_positions()                # (J, 3) metres, FK on the skeleton from the hello

One background task reads the websocket and decodes every message in order (deltas
need every frame of an avatar), so the connection is served while the caller is busy:
decoded frames wait in a queue of at most ``max_queue`` frames, and when the caller
falls behind the oldest are dropped (``stats.frames_dropped``), never the newest.
Events update the client's skeletons as they arrive. A delta the decoder cannot apply
(SPEC 6.4) makes the client subscribe again, which brings keyframes.

Server errors (SPEC 8) come out as :class:`ServerError`: from :meth:`AvatarClient.frames`
(and :meth:`~AvatarClient.recv`, :meth:`~AvatarClient.messages`) when nobody waits for
them, or from the control call that waits for its answer (``calibrate``, ``replay``,
and ``set_context(..., wait_s=...)``; context has no success reply, so it can only wait
for an error for a while).

Replays: :attr:`AvatarClient.replays` holds each replayed avatar's last known
:class:`ReplayState` (from the hello, then every replay_state event);
:meth:`AvatarClient.replay` plays, pauses, seeks or changes the rate and returns the
new state; :meth:`AvatarClient.replay_position_s` extrapolates the position to a
server time (e.g. a frame's ``t_sensor_s``).

Times: ``t_*_s`` from the server are on the server's clock (SPEC 1); ``t_recv_s`` is
this process's :func:`time.monotonic`. They are compared only when
:attr:`AvatarClient.clock_shared` says the two clocks agree (same host).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Iterable
from dataclasses import dataclass, field, replace
from functools import cached_property

import msgpack
import numpy as np
from avatar_server.wire import (
    AvatarInfo,
    AvatarState,
    Calibrate,
    ClientDecoder,
    Context,
    Error,
    Event,
    EventKind,
    FrameMessage,
    Hello,
    MsgType,
    Replay,
    ReplayState,
    SetRate,
    Subscribe,
    encode_client_message,
)
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed

from .errors import Disconnected, ProtocolMismatch, ServerError
from .kinematics import Rig

log = logging.getLogger("avatar_client")

SENSOR_NAMES = ("head", "pelvis", "left_hand", "right_hand")
"""Sensor order on the wire (SPEC 1)."""
POSTURE_NAMES = ("standing", "knee_bending", "knee_on_ground", "invalid")
KNEEL_STYLE_NAMES = ("medical", "firing")
STALE_AGE_MS = 100
"""A sensor counts as stale when it is not valid or its newest sample is this old (ms)."""
SHARED_CLOCK_TOLERANCE_S = 1.0
"""How long after the hello's t_s this client may receive it for the clocks to count as one."""
DEFAULT_MAX_QUEUE = 256
_CLEAN_CLOSE = (1000, 1001)


# --- values --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class AvatarPose:
    """One avatar in one frame: the decoded wire state (``state``), the skeleton it
    was solved on (``info``, ``rig``) and the frame's times.

    t_send_s: when the server sent the frame (server clock); t_recv_s: when this client
    received it (its ``time.monotonic()``); clock_shared: whether those two clocks agree.
    """

    state: AvatarState
    info: AvatarInfo = field(repr=False)
    rig: Rig = field(repr=False)
    t_send_s: float
    t_recv_s: float
    clock_shared: bool = False

    # the wire fields, by name
    avatar_id = property(lambda self: self.state.avatar_id)
    frame = property(lambda self: self.state.frame, doc="this avatar's frame number (+1 per solved frame)")
    is_keyframe = property(lambda self: self.state.is_keyframe)
    t_sensor_s = property(lambda self: self.state.t_sensor_s, doc="time of the sensor data solved (server clock)")
    t_solve_s = property(lambda self: self.state.t_solve_s, doc="when the solve finished (server clock)")
    solve_us = property(lambda self: self.state.solve_us)
    posture = property(lambda self: self.state.posture, doc="0 standing, 1 knee-bending, 2 knee-on-ground")
    kneel_style = property(lambda self: self.state.kneel_style, doc="0 medical, 1 firing")
    sensor_valid = property(lambda self: self.state.sensor_valid)
    sensor_age_ms = property(lambda self: self.state.sensor_age_ms, doc="per sensor; 255 = 255 ms or more, or never")
    root_pos_m = property(lambda self: self.state.root_pos_m, doc="(3,) the root joint's world position, metres")
    local_quat = property(lambda self: self.state.local_quat, doc="(J, 4) local rotations (w, x, y, z)")

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def posture_name(self) -> str:
        return POSTURE_NAMES[self.posture]

    @property
    def kneel_style_name(self) -> str:
        return KNEEL_STYLE_NAMES[self.kneel_style]

    @cached_property
    def _world(self) -> tuple[np.ndarray, np.ndarray]:
        q, p = self.rig.forward(self.local_quat, self.root_pos_m)
        q.flags.writeable = p.flags.writeable = False
        return q, p

    def world_positions(self) -> np.ndarray:
        """(J, 3) world joint positions, metres (computed once, read-only)."""
        return self._world[1]

    def world_quat(self) -> np.ndarray:
        """(J, 4) world joint rotations, (w, x, y, z) (computed once, read-only)."""
        return self._world[0]

    def joint_position(self, joint: str) -> np.ndarray:
        """(3,) world position of one joint by H-Anim name, e.g. "l_wrist"."""
        return self.world_positions()[self.rig.index(joint)]

    @property
    def pipeline_latency_s(self) -> float:
        """Server pipeline latency, t_send - t_sensor (SPEC 6.1): valid between any hosts."""
        return self.t_send_s - self.t_sensor_s

    @property
    def latency_s(self) -> float | None:
        """End-to-end latency, receipt - t_sensor; None unless the clocks are shared (same host)."""
        return self.t_recv_s - self.t_sensor_s if self.clock_shared else None

    def stale_sensors(self, max_age_ms: float = STALE_AGE_MS) -> tuple[str, ...]:
        """Names of the sensors that are not valid or whose newest sample is max_age_ms old or older."""
        return tuple(n for n, ok, age in zip(SENSOR_NAMES, self.sensor_valid, self.sensor_age_ms, strict=True)
                     if not ok or age >= max_age_ms)


@dataclass(frozen=True, eq=False)
class Frame:
    """One frame message: every subscribed avatar that had a new frame that tick.

    seq: the server's tick counter (strictly increasing; gaps are ticks not received);
    avatars: avatar id -> :class:`AvatarPose`; resync: avatars whose delta had no base
    (the client has already subscribed again); nbytes: the message's size, bytes.
    """

    seq: int
    t_send_s: float
    t_recv_s: float
    avatars: dict[int, AvatarPose]
    resync: tuple[int, ...] = ()
    nbytes: int = 0
    raw: bytes = field(default=b"", repr=False)

    def section_bytes(self) -> dict[int, int]:
        """Bytes of each avatar's section of this message, by avatar id (the rest is the header)."""
        return section_sizes(self.raw)


@dataclass
class ClientStats:
    """Counters of one connection. bytes_received counts websocket payloads."""

    messages: int = 0
    bytes_received: int = 0
    frames: int = 0
    events: int = 0
    errors: int = 0
    decode_errors: int = 0
    resyncs: int = 0
    frames_dropped: int = 0


def section_sizes(message: bytes) -> dict[int, int]:
    """Size in bytes of each avatar's section of an encoded frame message, by avatar id."""
    u = msgpack.Unpacker(raw=False)
    u.feed(message)
    try:
        if u.read_array_header() != 4 or u.unpack() != MsgType.FRAME:
            raise ValueError("not a frame message")
        u.skip()  # seq
        u.skip()  # t_send_s
        out = {}
        for _ in range(u.read_array_header()):
            start = u.tell()
            n = u.read_array_header()
            aid = u.unpack()
            for _ in range(n - 1):
                u.skip()
            out[aid] = u.tell() - start
    except (msgpack.UnpackException, msgpack.OutOfData, TypeError) as e:
        raise ValueError(f"not a frame message: {e}") from None
    return out


@dataclass
class _Waiter:
    request: int
    avatar_id: int
    future: asyncio.Future


# --- the client ----------------------------------------------------------------------------------


class AvatarClient:
    """One connection to an avatar server. Make one with :meth:`connect` (an async
    context manager) or ``await AvatarClient.open(url)`` and later ``await close()``.

    hello: the server's hello; avatars: avatar id -> :class:`AvatarInfo`, kept current
    by avatar_joined / avatar_left / skeleton_changed events; token: sent with the
    control messages (context, calibrate, replay); stats: :class:`ClientStats`.
    """

    def __init__(self, ws: ClientConnection, token: str | None = None, *, max_queue: int = DEFAULT_MAX_QUEUE):
        self._ws = ws
        self.token = token
        self.stats = ClientStats()
        self.hello: Hello | None = None
        self.t_hello_recv_s = math.nan
        self._clock_shared = False
        self._dec = ClientDecoder()
        self._rigs: dict[int, tuple[AvatarInfo, Rig]] = {}
        self._queue: deque[Frame | Event | ServerError] = deque()
        self._queued_frames = 0
        self._max_queue = max(1, int(max_queue))
        self._wakeup = asyncio.Event()
        self._reader: asyncio.Task | None = None
        self._closed: Disconnected | None = None
        self._closing = False
        self._subscription: Subscribe | None = None
        self._waiters: list[_Waiter] = []
        self._replays: dict[int, tuple[float, ReplayState]] = {}  # avatar -> (server time, state then)

    # --- connecting -----------------------------------------------------------------------

    @classmethod
    async def open(cls, url: str, token: str | None = None, *, open_timeout_s: float = 10.0,
                   hello_timeout_s: float = 5.0, max_queue: int = DEFAULT_MAX_QUEUE, **ws_options) -> AvatarClient:
        """Connect and read the hello. ws_options go to ``websockets.asyncio.client.connect``.

        Raises OSError or a websockets exception when the connection fails, ServerError when
        the server refuses with an error (e.g. too many clients), ProtocolMismatch when it
        does not start with a protocol-1 hello (the connection is closed then).
        """
        options = {"compression": None, "max_size": 2**24, "open_timeout": open_timeout_s, **ws_options}
        ws = await ws_connect(url, **options)
        client = cls(ws, token, max_queue=max_queue)
        try:
            await client._read_hello(hello_timeout_s)
        except BaseException:
            await ws.close()
            raise
        client._reader = asyncio.get_running_loop().create_task(client._read_loop(), name="avatar-client-reader")
        return client

    @classmethod
    @contextlib.asynccontextmanager
    async def connect(cls, url: str, token: str | None = None, **options) -> AsyncIterator[AvatarClient]:
        """``async with AvatarClient.connect(url) as c:`` -- :meth:`open`, then :meth:`close` on exit."""
        client = await cls.open(url, token, **options)
        try:
            yield client
        finally:
            await client.close()

    async def close(self) -> None:
        """Close the connection (normal closure) and stop the reader; idempotent."""
        self._closing = True
        await self._ws.close()
        if self._reader is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._reader), 5.0)
            except TimeoutError:
                self._reader.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._reader
        self._mark_closed()

    async def _read_hello(self, timeout_s: float) -> None:
        try:
            data = await asyncio.wait_for(self._ws.recv(), timeout_s)
        except TimeoutError:
            raise ProtocolMismatch(f"no hello from the server within {timeout_s:g} s") from None
        except ConnectionClosed as e:
            raise self._disconnected(e) from None
        t_recv = time.monotonic()
        self._count(data)
        if isinstance(data, str):
            raise ProtocolMismatch("the server sent a text message first, not a hello")
        try:
            msg = self._dec.decode(data)
        except ValueError as e:  # ProtocolError: not msgpack, not a hello, another protocol version
            raise ProtocolMismatch(f"the server's first message is not a protocol-1 hello: {e}") from None
        if isinstance(msg, Error):
            raise ServerError(msg.code, msg.message, msg.request, msg.fatal)
        if not isinstance(msg, Hello):
            raise ProtocolMismatch(f"the server's first message is a {type(msg).__name__}, not a hello")
        self.hello, self.t_hello_recv_s = msg, t_recv
        self._replays = {a.avatar_id: (msg.t_s, a.replay) for a in msg.avatars if a.replay is not None}
        self._clock_shared = 0.0 <= t_recv - msg.t_s <= SHARED_CLOCK_TOLERANCE_S

    # --- state ---------------------------------------------------------------------------------

    @property
    def avatars(self) -> dict[int, AvatarInfo]:
        """The avatars the server has now, by id."""
        return dict(self._dec.avatars)

    @property
    def replays(self) -> dict[int, ReplayState]:
        """Avatar id -> the last known state of each avatar served from a replay."""
        return {aid: st for aid, (_, st) in self._replays.items()}

    def replay_position_s(self, avatar: int | str, t_s: float) -> float:
        """Where an avatar's replay is at server time t_s (seconds from its start),
        extrapolated from the last replay state at the rate it gave (SPEC 7)."""
        t0, st = self._replays[self.avatar_id(avatar)]
        pos = st.position_s if st.paused else st.position_s + (t_s - t0) * st.rate
        return pos % st.duration_s if st.duration_s > 0 else pos

    @property
    def clock_shared(self) -> bool:
        """Whether the server's clock reads as this process's ``time.monotonic()``.

        True when the hello arrived at most SHARED_CLOCK_TOLERANCE_S after its t_s and not
        before: the daemon stamps with CLOCK_MONOTONIC, which is one clock for every process
        on a host, so on loopback this holds and end-to-end latency can be measured; between
        hosts the clocks are unrelated (SPEC 1) and it is (almost always) False.
        """
        return self._clock_shared

    @property
    def closed(self) -> bool:
        return self._closed is not None

    def avatar_id(self, avatar: int | str) -> int:
        """An avatar's wire id from its id or its name."""
        if isinstance(avatar, str):
            for info in self._dec.avatars.values():
                if info.name == avatar:
                    return info.avatar_id
            have = ", ".join(f"{a.avatar_id} ({a.name})" for a in self._dec.avatars.values()) or "none"
            raise KeyError(f"no avatar named {avatar!r}; the server has {have}")
        return int(avatar)

    def rig(self, avatar_id: int) -> Rig:
        """The FK rig of an avatar's current skeleton."""
        info = self._dec.avatars[avatar_id]
        cached = self._rigs.get(avatar_id)
        if cached is None or cached[0] is not info:
            cached = self._rigs[avatar_id] = (info, Rig.from_info(info))
        return cached[1]

    # --- requests ------------------------------------------------------------------------------

    async def subscribe(self, avatars: Iterable[int | str] | None = None, rate_hz: float | None = None) -> None:
        """Receive these avatars (ids or names; None: all, including ones that join later),
        at most rate_hz frames a second each (None: unchanged). Brings keyframes."""
        ids = None if avatars is None else tuple(self.avatar_id(a) for a in avatars)
        self._subscription = Subscribe(ids, None if rate_hz is None else float(rate_hz))
        await self._send(self._subscription)

    async def set_rate(self, rate_hz: float | None) -> None:
        """At most rate_hz frames a second per avatar; None: the server's full rate."""
        if self._subscription is not None:  # a resync must not undo this rate
            self._subscription = replace(self._subscription, rate_hz=None)
        await self._send(SetRate(None if rate_hz is None else float(rate_hz)))

    async def set_context(self, avatar: int | str, *, casualty_nearby: bool | None = None,
                          weapon_drawn: bool | None = None, wait_s: float | None = None) -> None:
        """Tell the server the context for an avatar's kneel choice (None: unchanged).

        A control message: needs the token. The server sends nothing when it accepts it;
        with wait_s, wait that long for an error answer and raise it as ServerError,
        else any error comes out of :meth:`frames` later.
        """
        aid = self.avatar_id(avatar)
        msg = Context(self.token or "", aid, casualty_nearby, weapon_drawn)
        if wait_s is None:
            await self._send(msg)
            return
        with self._waiting(MsgType.CONTEXT, aid) as fut:
            await self._send(msg)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(fut), wait_s)

    async def calibrate(self, avatar: int | str, *, timeout_s: float | None = 10.0) -> None:
        """Calibrate an avatar now from its current sensor data (control message: needs the token).

        Waits for the server's calibration_changed event for it (the skeleton_changed event
        and a keyframe follow); raises ServerError if refused, TimeoutError if neither came
        within timeout_s. timeout_s None: send and return.
        """
        aid = self.avatar_id(avatar)
        msg = Calibrate(self.token or "", aid)
        if timeout_s is None:
            await self._send(msg)
            return
        with self._waiting(MsgType.CALIBRATE, aid) as fut:
            await self._send(msg)
            await asyncio.wait_for(asyncio.shield(fut), timeout_s)

    async def replay(self, avatar: int | str, action: str, *, position_s: float | None = None,
                     rate: float | None = None, timeout_s: float | None = 10.0) -> ReplayState | None:
        """Steer an avatar's replay: action "play", "pause", "seek" (to position_s seconds
        from its start) or "rate" (a speed factor in (0, 16]). A control message: needs
        the token. Waits for the server's replay_state event and returns the new state;
        raises ServerError if refused (e.g. not_available for a live avatar). timeout_s
        None: send and return None."""
        aid = self.avatar_id(avatar)
        msg = Replay(self.token or "", aid, action, position_s, rate)
        if timeout_s is None:
            await self._send(msg)
            return None
        with self._waiting(MsgType.REPLAY, aid) as fut:
            await self._send(msg)
            await asyncio.wait_for(asyncio.shield(fut), timeout_s)
        return self._replays[aid][1]

    @contextlib.contextmanager
    def _waiting(self, request: int, avatar_id: int):
        w = _Waiter(int(request), avatar_id, asyncio.get_running_loop().create_future())
        if self._closed is not None:
            raise self._closed
        self._waiters.append(w)
        try:
            yield w.future
        finally:
            if w in self._waiters:
                self._waiters.remove(w)
            if w.future.done() and not w.future.cancelled():
                w.future.exception()  # retrieved: no "never retrieved" warning

    async def _send(self, msg) -> None:
        if self._closed is not None:
            raise self._closed
        try:
            await self._ws.send(encode_client_message(msg))
        except ConnectionClosed as e:
            raise self._disconnected(e) from None

    # --- receiving -----------------------------------------------------------------------------

    async def recv(self, timeout_s: float | None = None) -> Frame | Event:
        """The next frame or event. Raises ServerError for an error message, Disconnected
        when the connection is closed and everything received was taken, TimeoutError."""
        item = self._pop() if self._queue else await asyncio.wait_for(self._next(), timeout_s)
        if item is None:
            assert self._closed is not None
            raise self._closed
        if isinstance(item, ServerError):
            raise item
        return item

    async def messages(self) -> AsyncIterator[Frame | Event]:
        """Frames and events as they come. Ends when the connection closes normally
        (or by :meth:`close`); raises ServerError, or Disconnected on an abnormal close."""
        while True:
            item = await self._next()
            if item is None:
                assert self._closed is not None
                if self._closing or self._closed.code in _CLEAN_CLOSE:
                    return
                raise self._closed
            if isinstance(item, ServerError):
                raise item
            yield item

    async def frames(self) -> AsyncIterator[Frame]:
        """Like :meth:`messages`, frames only (events still update :attr:`avatars`)."""
        async for item in self.messages():
            if isinstance(item, Frame):
                yield item

    async def _next(self) -> Frame | Event | ServerError | None:
        while not self._queue:
            if self._closed is not None:
                return None
            self._wakeup.clear()
            await self._wakeup.wait()
        return self._pop()

    def _pop(self) -> Frame | Event | ServerError:
        item = self._queue.popleft()
        if isinstance(item, Frame):
            self._queued_frames -= 1
        return item

    def _push(self, item: Frame | Event | ServerError) -> None:
        self._queue.append(item)
        if isinstance(item, Frame):
            self._queued_frames += 1
            if self._queued_frames > self._max_queue:  # the caller fell behind: drop the oldest frame
                for i, old in enumerate(self._queue):
                    if isinstance(old, Frame):
                        del self._queue[i]
                        break
                self._queued_frames -= 1
                self.stats.frames_dropped += 1
        self._wakeup.set()

    async def _read_loop(self) -> None:
        try:
            async for data in self._ws:
                if self._on_message(data, time.monotonic()):
                    self.stats.resyncs += 1
                    await self._send(self._subscription or Subscribe())
        except (ConnectionClosed, Disconnected):
            pass
        finally:
            self._mark_closed()

    def _count(self, data: bytes | str) -> None:
        self.stats.messages += 1
        self.stats.bytes_received += len(data)

    def _on_message(self, data: bytes | str, t_recv: float) -> bool:
        """Decode and dispatch one message; True when the client must subscribe again."""
        self._count(data)
        if isinstance(data, str):
            self.stats.decode_errors += 1
            log.warning("the server sent a text message; dropped")
            return False
        try:
            msg = self._dec.decode(data)
        except ValueError as e:  # ProtocolError (or an unknown enum value): the decoder kept its state
            self.stats.decode_errors += 1
            log.warning("undecodable server message dropped: %s", e)
            return False
        if isinstance(msg, FrameMessage):
            self.stats.frames += 1
            self._push(self._frame(msg, data, t_recv))
            return bool(msg.resync)
        if isinstance(msg, Event):
            self.stats.events += 1
            if msg.kind is EventKind.CALIBRATION_CHANGED:
                self._resolve(MsgType.CALIBRATE, msg.avatar_id, None)
            elif msg.kind is EventKind.REPLAY_STATE and msg.replay is not None:
                self._replays[msg.avatar_id] = (msg.t_s, msg.replay)
                self._resolve(MsgType.REPLAY, msg.avatar_id, None)
            elif msg.kind is EventKind.AVATAR_LEFT:
                self._rigs.pop(msg.avatar_id, None)
                self._replays.pop(msg.avatar_id, None)
            self._push(msg)
        elif isinstance(msg, Error):
            self.stats.errors += 1
            err = ServerError(msg.code, msg.message, msg.request, msg.fatal)
            if not self._resolve(msg.request, None, err) or err.fatal:
                self._push(err)
        elif isinstance(msg, Hello):  # a second hello: the decoder has started over
            self.hello = msg
            self._rigs.clear()
        return False

    def _frame(self, msg: FrameMessage, data: bytes, t_recv: float) -> Frame:
        shared = self._clock_shared
        poses = {}
        for st in msg.avatars:
            info = self._dec.avatars.get(st.avatar_id)
            if info is None:  # the decoder only decodes sections of avatars it knows
                continue
            poses[st.avatar_id] = AvatarPose(st, info, self.rig(st.avatar_id), msg.t_send_s, t_recv, shared)
        return Frame(msg.seq, msg.t_send_s, t_recv, poses, tuple(msg.resync), len(data), data)

    def _resolve(self, request: int | None, avatar_id: int | None, error: ServerError | None) -> bool:
        """Answer the oldest waiter for this request (and avatar); False if none waits.

        An error without ``request`` (the server could not tell, e.g. it refused the token
        while parsing) goes to the oldest waiter: the server answers messages in order."""
        for w in self._waiters:
            if w.future.done() or (avatar_id is not None and w.avatar_id != avatar_id):
                continue
            if request is None or w.request == request:
                if error is None:
                    w.future.set_result(None)
                else:
                    w.future.set_exception(error)
                self._waiters.remove(w)
                return True
        return False

    def _disconnected(self, e: ConnectionClosed) -> Disconnected:
        frame = e.rcvd
        return Disconnected(frame.code if frame else None, frame.reason if frame else "")

    def _mark_closed(self) -> None:
        if self._closed is None:
            self._closed = Disconnected(self._ws.close_code, self._ws.close_reason or "")
            for w in self._waiters:
                if not w.future.done():
                    w.future.set_exception(self._closed)
            self._waiters.clear()
        self._wakeup.set()
