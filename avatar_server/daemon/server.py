"""The daemon: wires config, sources, scene, solve loop, broadcaster, HTTP routes and
recorder into one awaitable server (docs/style.md section 7, after uvicorn).

- :class:`AvatarServer` ``start()`` loads every source (the fallible part, before the
  port opens), binds, starts the replay tasks and the solve loop; ``stop()`` shuts
  down gracefully: stop accepting and stop the sources, tell every client with a
  shutdown event, close the connections (code 1001) within ``shutdown_timeout_s`` then
  abort the rest, flush and close the recordings, remove the pid file.
- :meth:`AvatarServer.serve` runs until SIGTERM or SIGINT (then stops as above and
  returns), with SIGHUP reloading the avatars from the config file without dropping
  clients; the handlers are restored on return.
- :func:`running` is the async context manager tests use (port 0 gives a free port).
- :func:`run` is what ``avatar-server serve`` calls: logging, pid file, exit code.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import struct
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import replace
from pathlib import Path

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from .. import __version__
from ..errors import AvatarError, ProtocolError
from ..wire import (
    Calibrate,
    Context,
    ErrorCode,
    Event,
    EventKind,
    MsgType,
    Replay,
    SetRate,
    Subscribe,
    assemble_frame_message,
    encode_error,
    encode_event,
    parse_client_message,
)
from ..wire.messages import FATAL_CODES, MAX_CLIENT_MESSAGE
from . import codec
from .bodymesh import BodyMeshes
from .broadcast import Broadcaster, Client, ClientTooSlow, DirectSend
from .config import AvatarConfig, Config, ConfigError, SourceConfig, load_config
from .devices import DeviceSource
from .http import make_process_request
from .loop import SolveLoop
from .metrics import Metrics
from .recorder import SessionRecorder
from .replay import ReplaySource
from .scene import Avatar, Scene
from .sources import SourceData, load_live_source, load_source
from .web import WebFiles

log = logging.getLogger("avatar_server.daemon")

CLOSE_GOING_AWAY = 1001
CLOSE_TRY_AGAIN_LATER = 1013
HARD_MESSAGE_CAP_FACTOR = 16
"""websockets itself closes a connection (1009) on a message this many times
``limits.max_message_bytes``; between the two the daemon replies with an error."""


class AvatarServer:
    """One daemon instance. ``await start()``, then ``await stop()``; or ``await serve()``."""

    def __init__(self, config: Config, *, clock: Callable[[], float] = time.monotonic,
                 overrides: dict | None = None) -> None:
        self.config = config
        self.clock = clock
        self._overrides = overrides or {}
        self.metrics = Metrics()
        self.scene = Scene()
        self.broadcaster = Broadcaster(assemble_frame_message, self.metrics, clock)
        self._direct = DirectFrames()
        self.loop = SolveLoop(self.scene, self.broadcaster, self.metrics, config.tick, clock=clock)
        self.recorder: SessionRecorder | None = None
        self.ws: Server | None = None
        self._sources: dict[int, asyncio.Task] = {}
        self.device_sources: dict[int, DeviceSource] = {}
        self.replays: dict[int, list[ReplaySource]] = {}  # avatar id -> its replay sources (kept in step)
        self.device_openers: dict = {}  # tests: hid_opener / serial_opener for the device links
        self._loop_task: asyncio.Task | None = None
        self._connections: dict[int, ServerConnection] = {}
        self._http_in_flight: set[ServerConnection] = set()  # HTTP requests being answered
        self._data_cache: dict[tuple, SourceData] = {}
        self.body_meshes = BodyMeshes()
        self._stop = asyncio.Event()
        self._stopped = False
        self._stopping = False
        self.started_s = clock()
        self.web = WebFiles()

    # --- start and stop -----------------------------------------------------------------

    @property
    def port(self) -> int:
        assert self.ws is not None, "start() first"
        return self.ws.sockets[0].getsockname()[1]

    async def start(self) -> None:
        cfg = self.config
        datas = await asyncio.to_thread(self._load_all, cfg.avatars)
        if cfg.record is not None:
            self.recorder = SessionRecorder(cfg.record, self.clock)
        for a_cfg in cfg.avatars:
            self._add_avatar(a_cfg, datas[a_cfg.name], len(cfg.avatars), start_source=False)
        lim = cfg.limits
        self.ws = await serve(
            self._handle, cfg.server.host, cfg.server.port,
            process_request=make_process_request(self.metrics, self.health, self.body_mesh, self.web,
                                                 self._http_in_flight),
            compression=None,  # quantized pose bytes barely compress; deflate costs CPU and ~50 KiB per client
            max_size=lim.max_message_bytes * HARD_MESSAGE_CAP_FACTOR,
            max_queue=16,
            ping_interval=lim.ping_interval_s, ping_timeout=lim.ping_timeout_s,
            write_limit=lim.write_limit_bytes,
            origins=list(cfg.auth.origins) if cfg.auth.origins is not None else None,
            server_header=f"avatar-server/{__version__}",
            logger=logging.getLogger("avatar_server.daemon.websockets"),
        )
        self.web.log_status()
        t_start = self.clock()  # one start for every replay, so replays in step stay in step
        for aid in list(self.scene.avatars):
            self._start_source(self.scene.avatars[aid], t_start)
        self._loop_task = asyncio.get_running_loop().create_task(self.loop.run(), name="solve-loop")
        self.metrics.avatars = len(self.scene.avatars)
        log.info("serving", extra={"host": cfg.server.host, "port": self.port,
                                   "avatars": [a.name for a in self.scene.avatars.values()],
                                   "config": str(cfg.source) if cfg.source else "built-in default scene"})

    def request_stop(self) -> None:
        self._stop.set()

    async def stop(self, reason: str = "server shutting down") -> None:
        """Graceful stop, bounded by ``server.shutdown_timeout_s``; idempotent."""
        if self._stopped:
            return
        self._stopped = self._stopping = True
        timeout = self.config.server.shutdown_timeout_s
        log.info("stopping", extra={"reason": reason, "clients": len(self._connections)})
        for t in self._sources.values():
            t.cancel()
        if self._loop_task is not None:
            self._loop_task.cancel()
        await asyncio.gather(*self._sources.values(), *( [self._loop_task] if self._loop_task else []),
                             return_exceptions=True)
        if self.ws is not None:
            self.ws.close(close_connections=False)  # stop accepting; connections closed below
            # There is no shutdown event in protocol 1: a fatal NOT_AVAILABLE error says why, then 1001.
            notice = encode_error(ErrorCode.NOT_AVAILABLE, reason, fatal=True)
            await self._each_connection(lambda c: c.send(notice), timeout / 2)
            for c in self.broadcaster.clients.copy().values():
                await self.broadcaster.remove(c)
            await self._each_connection(lambda c: c.close(CLOSE_GOING_AWAY, reason), timeout / 2)
            # What did not close in time, and HTTP requests still being answered (a body mesh
            # being built): abort, so the peer sees the connection end instead of waiting forever.
            for c in [*self._connections.values(), *self._http_in_flight]:
                if c.transport is not None and not c.transport.is_closing():
                    c.transport.abort()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.ws.wait_closed(), timeout=max(timeout / 4, 0.5))
        await asyncio.to_thread(self.loop.close)
        if self.recorder is not None:
            self.recorder.close()
            log.info("recording closed", extra={"samples": self.recorder.samples_written,
                                                "paths": [str(p) for p in self.recorder.paths.values()]})
        log.info("stopped")

    async def _each_connection(self, fn, timeout: float) -> None:
        conns = list(self._connections.values())
        if not conns:
            return

        async def one(c):
            with contextlib.suppress(ConnectionClosed, OSError):
                await fn(c)

        tasks = [asyncio.ensure_future(one(c)) for c in conns]
        _, pending = await asyncio.wait(tasks, timeout=max(timeout, 0.1))
        for t in pending:
            t.cancel()

    async def serve(self) -> None:
        """Start, run until SIGTERM/SIGINT (or :meth:`request_stop`), stop. SIGHUP reloads."""
        loop = asyncio.get_running_loop()
        installed = []
        try:
            for sig, cb in ((signal.SIGTERM, self.request_stop), (signal.SIGINT, self.request_stop),
                            (signal.SIGHUP, lambda: loop.create_task(self.reload()))):
                with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                    loop.add_signal_handler(sig, cb)
                    installed.append(sig)
            await self.start()
            await self._stop.wait()
        finally:
            await self.stop()
            for sig in installed:
                loop.remove_signal_handler(sig)

    def health(self) -> dict:
        return {"ok": not self._stopping and self._loop_task is not None and not self._loop_task.done()
                and self.loop.failing == 0,
                "version": __version__, "uptime_s": round(self.clock() - self.started_s, 3),
                "clients": len(self.broadcaster.clients), "avatars": [a.name for a in self.scene.avatars.values()],
                "ticks": self.metrics.ticks, "ticks_failed": self.metrics.ticks_failed,
                **({"devices": {self.scene.avatars[aid].name: src.states for aid, src in self.device_sources.items()
                                if aid in self.scene.avatars}} if self.device_sources else {})}

    async def body_mesh(self, avatar_id: int) -> tuple[str, bytes] | None:
        """The avatar's body mesh for its current skeleton (GET /avatars/<id>/body.glb)."""
        a = self.scene.avatars.get(avatar_id)
        return None if a is None else await self.body_meshes.get(a.skeleton)

    # --- avatars and sources --------------------------------------------------------------

    def _load_all(self, avatars: tuple[AvatarConfig, ...]) -> dict[str, SourceData]:
        """Load each avatar's source data (blocking file I/O and synthesis; run in a thread)."""
        out = {}
        for a in avatars:
            if a.source.kind == "devices":
                try:
                    out[a.name] = load_live_source(a.name, a.source, a.body)
                except (AvatarError, ValueError, OSError) as e:
                    raise ConfigError(f"avatar {a.name!r}: cannot load its calibration {a.source.path}: {e}") from None
                continue
            key = (a.source.kind, a.source.path, a.source.bvh_scale)
            if key not in self._data_cache:
                try:
                    self._data_cache[key] = load_source(a.source)
                except (AvatarError, ValueError, OSError) as e:
                    raise ConfigError(f"avatar {a.name!r}: cannot load its source {a.source.path}: {e}") from None
            out[a.name] = self._data_cache[key]
        return out

    def _add_avatar(self, cfg: AvatarConfig, data: SourceData, n_avatars: int, start_source: bool = True,
                    start_host_s: float | None = None) -> Avatar:
        a = self.scene.add(cfg, data)
        self.loop.new_stream(a)
        if self.recorder is not None:
            self.recorder.add(a, n_avatars)
        if start_source:
            self._start_source(a, start_host_s)
        return a

    def _start_source(self, a: Avatar, start_host_s: float | None = None) -> None:
        """Start the avatar's source task; a replay starts from ``start_host_s`` (default now)."""
        aid = a.id

        def sink(samples, raws) -> None:
            self.scene.ingest(aid, samples)
            self.metrics.samples_received += len(samples)
            if self.recorder is not None:
                self.recorder.write(aid, samples, raws)
                self.metrics.samples_recorded += len(samples)
            self.loop.notify_input()

        if a.cfg.source.kind == "devices":
            src = DeviceSource(a.name, a.cfg.source, sink, lambda kind, role: self._source_event(aid, kind, role),
                               keep_raw=self.recorder is not None, clock=self.clock, **self.device_openers)
            self.device_sources[aid] = src
        else:
            src = ReplaySource(a.name, a.data, a.cfg.source, sink, self.clock,
                               on_wrap=lambda: self._replay_event(aid), start_host_s=start_host_s)
            self.replays[aid] = [src]
        self._sources[aid] = asyncio.get_running_loop().create_task(src.run(), name=f"source-{a.name}")

    def _source_event(self, aid: int, kind: EventKind, role) -> None:
        """A device source lost or got back a sensor: tell every client (SPEC 7, source_lost / source_back)."""
        if self._stopping or aid not in self.scene.avatars:
            return
        self.broadcaster.tell(encode_event(Event(kind, aid, float(self.clock()), sensor=int(role))))

    def replay_state(self, aid: int, host_s: float | None = None):
        """The avatar's replay state (its first replay source's; they move in step), or None if live."""
        srcs = self.replays.get(aid)
        return srcs[0].state(host_s) if srcs else None

    def _replay_event(self, aid: int) -> None:
        """A replay wrapped around, or was steered: tell every client (SPEC 7, replay_state)."""
        if self._stopping or aid not in self.scene.avatars:
            return
        now = self.clock()
        self.broadcaster.tell(encode_event(Event(EventKind.REPLAY_STATE, aid, float(now),
                                                 replay=self.replay_state(aid, now))))

    async def _remove_avatar(self, aid: int) -> None:
        self.device_sources.pop(aid, None)
        self.replays.pop(aid, None)
        t = self._sources.pop(aid, None)
        if t is not None:
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await t

        def drop():
            self.scene.remove(aid)
            self.loop.drop_stream(aid)
            self.broadcaster.forget_avatar(aid)

        await self.loop.control(drop)
        if self.recorder is not None:
            self.recorder.remove(aid)

    async def reload(self) -> None:
        """SIGHUP: re-read the config file and apply its avatars (and auth and tick) without
        dropping clients. Avatars whose config is unchanged keep running untouched; a bad
        file is logged and the running scene kept."""
        path = self.config.source
        if path is None:
            log.warning("reload ignored: serving the built-in scene, no config file to re-read")
            return
        try:
            new = load_config(path).with_overrides(**self._overrides)
            old_by_name = {a.name: a for a in self.scene.avatars.values()}
            new_by_name = {a.name: a for a in new.avatars}
            changed = {n for n, c in new_by_name.items() if n in old_by_name and old_by_name[n].cfg != c}
            remove = [a.id for n, a in old_by_name.items() if n not in new_by_name or n in changed]
            add = [c for n, c in new_by_name.items() if n not in old_by_name or n in changed]
            datas = await asyncio.to_thread(self._load_all, tuple(add))
        except AvatarError as e:
            log.error("reload failed, keeping the running config", extra={"error": str(e)})
            return
        for aid in remove:
            gone = self.scene.avatars[aid]
            await self._remove_avatar(aid)
            self.broadcaster.tell(codec.event_bytes(EventKind.AVATAR_LEFT, gone, self.clock()))
        t_start = self.clock()

        def join(c: AvatarConfig) -> None:
            # told between ticks, with the avatar added: the event precedes its first frame
            a = self._add_avatar(c, datas[c.name], len(new.avatars), start_host_s=t_start)
            self.broadcaster.tell(codec.event_bytes(EventKind.AVATAR_JOINED, a, self.clock()))

        for c in add:
            await self.loop.control(lambda c=c: join(c))
        if (new.server.host, new.server.port, new.limits) != (self.config.server.host, self.config.server.port,
                                                              self.config.limits):
            log.warning("reload: listen address and limits changes need a restart")
        self.loop.cfg = new.tick
        self.config = replace(self.config, avatars=new.avatars, auth=new.auth, tick=new.tick)
        self.metrics.reloads += 1
        self.metrics.avatars = len(self.scene.avatars)
        log.info("reloaded", extra={"added": [c.name for c in add], "removed": len(remove),
                                    "avatars": [a.name for a in self.scene.avatars.values()]})

    # --- clients ------------------------------------------------------------------------------

    async def _handle(self, conn: ServerConnection) -> None:
        if self._stopping or len(self.broadcaster.clients) >= self.config.limits.max_clients:
            self.metrics.connections_refused += 1
            why = "server shutting down" if self._stopping else "too many clients"
            with contextlib.suppress(ConnectionClosed):
                await conn.send(encode_error(ErrorCode.NOT_AVAILABLE, why, fatal=True))
                await conn.close(CLOSE_TRY_AGAIN_LATER, why)
            return
        self.metrics.connections_total += 1
        _limit_send_buffer(conn, self.config.limits.send_buffer_bytes)
        client = None
        try:
            now = self.clock()
            replays = {aid: self.replay_state(aid, now) for aid in self.scene.avatars if aid in self.replays}
            await conn.send(codec.hello_bytes(list(self.scene.avatars.values()), now, self.max_client_message,
                                              replays))
            client = self.broadcaster.add(conn.send, direct=self._direct.for_connection(conn),
                                          on_error=lambda c, e: _send_failed(conn, c, e))
            self._connections[client.id] = conn
            log.info("client connected", extra={"client": client.id, "peer": _peer(conn)})
            async for message in conn:
                await self._on_message(conn, client, message)
        except ConnectionClosed:
            pass
        finally:
            if client is not None:
                self._connections.pop(client.id, None)
                await self.broadcaster.remove(client)
                log.info("client left", extra={"client": client.id, "frames": client.stats.frames_sent,
                                               "drops": client.stats.drops})

    @property
    def max_client_message(self) -> int:
        return min(self.config.limits.max_message_bytes, MAX_CLIENT_MESSAGE)

    async def _reply_error(self, conn: ServerConnection, client: Client, code: int, message: str,
                           request: int | None = None) -> None:
        self.metrics.error_replies += 1
        log.info("client error", extra={"client": client.id, "code": ErrorCode(code).name.lower(),
                                        "detail": message})
        await conn.send(encode_error(code, message, request))
        if code in FATAL_CODES:  # SPEC 2: after a fatal error the server closes, 1008 policy / 1011 internal
            await conn.close(1011 if code == ErrorCode.INTERNAL else 1008, ErrorCode(code).name.lower())

    async def _on_message(self, conn: ServerConnection, client: Client, message: bytes | str) -> None:
        """One client message: apply it, or answer with an error message; never raise."""
        request = None
        try:
            token = self.config.auth.token
            msg = parse_client_message(message, token, self.max_client_message)
            request = _TYPE_OF[type(msg)]
            if token is None and isinstance(msg, Context | Calibrate | Replay):
                raise ProtocolError(ErrorCode.UNAUTHORIZED, "control messages are disabled: no auth.token configured")
            await self._apply(client, msg)
        except ProtocolError as e:
            self.metrics.malformed_messages += 1
            await self._reply_error(conn, client, e.code, str(e), request)
        except AvatarError as e:  # valid, but could not be done now (e.g. calibrate without data)
            await self._reply_error(conn, client, ErrorCode.NOT_AVAILABLE, str(e), request)
        except ConnectionClosed:
            raise
        except Exception as e:
            log.exception("client message failed", extra={"client": client.id})
            await self._reply_error(conn, client, ErrorCode.INTERNAL, f"internal error: {e}", request)

    def _avatar(self, avatar_id: int) -> Avatar:
        a = self.scene.avatars.get(avatar_id)
        if a is None:
            have = ", ".join(f"{x.id} ({x.name})" for x in self.scene.avatars.values())
            raise ProtocolError(ErrorCode.UNKNOWN_AVATAR, f"no avatar {avatar_id}; serving {have}")
        return a

    def _set_rate(self, client: Client, rate_hz: float | None) -> None:
        top = self.config.limits.max_rate_hz
        if rate_hz is not None and rate_hz > top:
            raise ProtocolError(ErrorCode.BAD_FIELD, f"rate_hz {rate_hz:g} is over this server's limit {top:g}")
        client.rate_hz = None if rate_hz is None or rate_hz >= self.config.tick.rate_hz else float(rate_hz)

    async def _apply(self, client: Client, msg) -> None:
        if isinstance(msg, Subscribe):
            ids = None if msg.avatars is None else frozenset(self._avatar(a).id for a in msg.avatars)
            client.subscribe(ids)
            if msg.rate_hz is not None:
                self._set_rate(client, msg.rate_hz)
        elif isinstance(msg, SetRate):
            self._set_rate(client, msg.rate_hz)
        elif isinstance(msg, Context):
            a = self._avatar(msg.avatar_id)
            await self.loop.control(lambda: self.scene.set_context(
                a.id, casualty_nearby=msg.casualty_nearby, weapon_drawn=msg.weapon_drawn))
            log.info("context", extra={"client": client.id, "avatar": a.name, "context": a.context})
        elif isinstance(msg, Calibrate):
            a = self._avatar(msg.avatar_id)

            def calibrate() -> None:
                self.scene.calibrate(a.id)
                self.loop.new_stream(a)
                # between ticks: both events precede the new stream's keyframe for every client
                now = self.clock()
                self.broadcaster.tell(codec.event_bytes(EventKind.CALIBRATION_CHANGED, a, now))
                self.broadcaster.tell(codec.event_bytes(EventKind.SKELETON_CHANGED, a, now))

            await self.loop.control(calibrate)
            log.info("calibrated", extra={"client": client.id, "avatar": a.name,
                                          "height_m": round(a.skeleton.dims.height, 3)})
        elif isinstance(msg, Replay):
            a = self._avatar(msg.avatar_id)
            srcs = self.replays.get(a.id)
            if not srcs:
                raise ProtocolError(ErrorCode.NOT_AVAILABLE, f"avatar {a.name!r} is live (tracker devices), "
                                                             "not a replay: nothing to play, pause or seek")
            now = self.clock()
            for src in srcs:  # one host time for all: they stay in step
                src.control(msg.action, now, position_s=msg.position_s, rate=msg.rate)
            self._replay_event(a.id)


_TYPE_OF = {Subscribe: int(MsgType.SUBSCRIBE), SetRate: int(MsgType.SET_RATE), Context: int(MsgType.CONTEXT),
            Calibrate: int(MsgType.CALIBRATE), Replay: int(MsgType.REPLAY)}


def _limit_send_buffer(conn: ServerConnection, size: int) -> None:
    # Linux autotunes a loopback or LAN socket's send buffer up to megabytes: minutes of
    # stale frames for a stalled client. A fixed SO_SNDBUF keeps that queue short, so a
    # slow client gets dropped frames (newest kept) instead of old ones.
    sock = conn.transport.get_extra_info("socket") if conn.transport is not None else None
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, size)


def _send_failed(conn: ServerConnection, client: Client, e: BaseException) -> None:
    if isinstance(e, ClientTooSlow):
        log.warning("client cut off: it reads nothing", extra={"client": client.id, "error": str(e)})
        if conn.transport is not None:
            conn.transport.abort()
    else:  # the socket closed under the send: the connection's handler cleans up
        log.debug("send failed", extra={"client": client.id, "error": repr(e)})


def binary_frame(message: bytes) -> bytes:
    """One unmasked, final binary websocket frame (RFC 6455 section 5.2), as a server sends it
    with no extension: 0x82, the payload length (7 bits, or 126 + 16 bits, or 127 + 64 bits),
    the payload."""
    n = len(message)
    if n < 126:
        head = bytes((0x82, n))
    elif n < 65536:
        head = struct.pack("!BBH", 0x82, 126, n)
    else:
        head = struct.pack("!BBQ", 0x82, 127, n)
    return head + message


class DirectFrames:
    """Synchronous writes of frame messages to the clients that keep up (see
    :class:`~avatar_server.daemon.broadcast.DirectSend`). Each message is framed once and the
    same bytes go to every client that gets it; the frame goes straight to the transport,
    as websockets' own ``broadcast()`` does, minus its per-connection framing. Only while
    the connection is open (no close frame sent) and its transport holds nothing unsent, so
    frames stay whole and in order, and a backed-up client takes the awaited ``send``."""

    _MEMO = 64

    def __init__(self) -> None:
        self._framed: dict[int, tuple[bytes, bytes]] = {}

    def framed(self, message: bytes) -> bytes:
        hit = self._framed.get(id(message))
        if hit is None or hit[0] is not message:
            if len(self._framed) >= self._MEMO:
                self._framed.clear()
            hit = self._framed[id(message)] = (message, binary_frame(message))
        return hit[1]

    def for_connection(self, conn: ServerConnection) -> DirectSend | None:
        """The direct path of one connection; None if it negotiated an extension (the frame
        would then need the connection's own encoding)."""
        if conn.protocol.extensions or conn.transport is None:
            return None
        transport, framed = conn.transport, self.framed

        def ready() -> bool:
            return conn.state is State.OPEN and not transport.is_closing() and not transport.get_write_buffer_size()

        def write(message: bytes) -> None:
            transport.write(framed(message))

        return DirectSend(ready, write)


def _peer(conn: ServerConnection) -> str:
    try:
        host, port = conn.remote_address[:2]
        return f"{host}:{port}"
    except (TypeError, ValueError):
        return "?"


@contextlib.asynccontextmanager
async def running(config: Config, **kwargs) -> AsyncIterator[AvatarServer]:
    """Run a server for the body of an ``async with`` (tests: port 0), then stop it."""
    server = AvatarServer(config, **kwargs)
    try:
        await server.start()
        yield server
    finally:
        await server.stop()


# --- process-level: logging, pid file, exit code -------------------------------------------


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any extra fields."""

    _STD = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "taskName"}

    def format(self, record: logging.LogRecord) -> str:
        d = {"ts": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
             "msg": record.getMessage()}
        d.update({k: v for k, v in vars(record).items() if k not in self._STD})
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


class TextFormatter(logging.Formatter):
    _STD = JsonFormatter._STD

    def format(self, record: logging.LogRecord) -> str:
        extra = " ".join(f"{k}={v}" for k, v in vars(record).items() if k not in self._STD)
        base = f"{self.formatTime(record, '%H:%M:%S')} {record.levelname.lower():<7} {record.getMessage()}"
        out = f"{base} {extra}" if extra else base
        if record.exc_info:
            out += "\n" + self.formatException(record.exc_info)
        return out


def configure_logging(level: str, fmt: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    root = logging.getLogger("avatar_server")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
    logging.getLogger("avatar_server.daemon.websockets").setLevel(max(logging.WARNING, root.level))


def write_pid_file(path: Path) -> None:
    if path.exists():
        try:
            other = int(path.read_text().strip() or 0)
        except ValueError:
            other = 0
        if other and other != os.getpid():
            try:
                os.kill(other, 0)
            except ProcessLookupError:
                pass  # stale: that process is gone
            except PermissionError:
                raise ConfigError(f"{path}: pid file of a running process {other}; is a daemon already up?") from None
            else:
                raise ConfigError(f"{path}: pid file of a running process {other}; is a daemon already up?")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(f"{os.getpid()}\n")
    os.replace(tmp, path)


def run(config: Config, overrides: dict | None = None) -> int:
    """Run the daemon in this process until a stop signal; the exit code (0 on a clean stop)."""
    configure_logging(config.server.log_level, config.server.log_format)
    pid = config.server.pid_file
    if pid is not None:
        write_pid_file(pid)
    try:
        asyncio.run(AvatarServer(config, overrides=overrides).serve())
    finally:
        if pid is not None:
            with contextlib.suppress(OSError):
                if pid.read_text().strip() == str(os.getpid()):
                    pid.unlink()
    return 0


__all__ = ["AvatarServer", "Config", "SourceConfig", "run", "running"]
