"""Thin asyncio transports for the tracker parsers: a serial link over pyserial (this
module) and a HID link over hidapi (:mod:`.hid_transport`). Not pure: threads, ports, a clock.

A link owns one device and runs forever (``await link.run()``; cancel the task or call
:meth:`DeviceLink.close` to stop)::

    connect -> startup -> stream ----(watchdog: no complete record for watchdog_s,
       ^          |                   or a read error)----> lost
       |          v (fails: DeviceError, OSError)              |
       +---- backoff (first_s, doubling, at most max_s) <------+

* **Reading.** A POSIX serial port is watched by the event loop (``add_reader`` on its
  descriptor): each time it turns readable the loop reads what it holds, stamps the chunk
  with ``time.monotonic()`` and feeds the pure parser at once, with no thread hand-off
  (which costs a wake-up, and the GIL won back, per chunk). Other handles (pyserial URLs,
  wrappers, hidapi) get one reader thread that blocks in ``read`` (GIL released), stamps
  each chunk right after the read returns and hands ``(bytes, t)`` to the loop with
  ``loop.call_soon_threadsafe`` (docs/style.md section 9). Records carry the arrival time
  of the chunk that held their first byte (the parsers' rule).
* **Startup.** The driver's :class:`~.common.Step` list (``startup_steps(config,
  attempt)``) is executed on the loop: RTS (best effort: a pty has none), flush, write,
  read a fixed-length reply and check it, or wait. ``time_scale`` shrinks every wait
  (an emulator answers at once). A failed check raises :class:`~..errors.DeviceError`,
  which counts as a failed attempt; the next attempt escalates (``attempt`` + 1: the
  FASTRAK and LIBERTY reset sequences send more on retries).
* **Watchdog.** While streaming, ``watchdog_s`` (2 s, VRPN's value) without a complete
  good record marks the link lost: the port is closed, ``on_state("lost", why)`` is
  called, and the link reconnects with backoff. A port that vanished (USB unplugged)
  fails to open until it comes back.
* **Raw records.** Built with ``keep_raw=True`` the parser keeps each record's bytes in
  ``Record.raw`` (for the session recording).

Callbacks run on the event loop's thread and must not raise (an exception is logged).
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import DeviceError
from .common import Step

log = logging.getLogger("avatar_server.devices.transport")

CONNECTING = "connecting"
STREAMING = "streaming"
LOST = "lost"
CLOSED = "closed"

WATCHDOG_S = 2.0
READ_TIMEOUT_S = 0.05
"""How long the reader thread blocks per read: the latency of noticing ``close``."""


class Backoff:
    """Reconnect delays: ``first_s``, then doubling, capped at ``max_s``; ``reset()`` after a success. Pure."""

    def __init__(self, first_s: float = 0.5, max_s: float = 10.0, factor: float = 2.0) -> None:
        if first_s <= 0 or max_s < first_s or factor < 1:
            raise ValueError(f"bad backoff: first_s={first_s}, max_s={max_s}, factor={factor}")
        self.first_s, self.max_s, self.factor = float(first_s), float(max_s), float(factor)
        self._next = self.first_s

    def next(self) -> float:
        d = self._next
        self._next = min(self.max_s, self._next * self.factor)
        return d

    def reset(self) -> None:
        self._next = self.first_s


@dataclass
class LinkStats:
    """connects: startups that succeeded. failures: attempts that did not. losses: streams
    the watchdog or a read error ended. records / bytes_in: parsed records, bytes read."""

    connects: int = 0
    failures: int = 0
    losses: int = 0
    records: int = 0
    bytes_in: int = 0
    last_record_s: float = float("-inf")


RecordsCallback = Callable[[list[Any]], None]
StateCallback = Callable[[str, str], None]


class DeviceLink:
    """The connect / stream / watchdog / backoff loop shared by the serial and HID links.

    Subclasses implement ``_open()`` (blocking, run in a thread; returns the handle),
    ``_read(handle) -> bytes`` (blocking, in the reader thread, returns b"" on a timeout),
    ``_close(handle)`` and ``async _startup(attempt)``; ``_make_parser()`` gives a fresh
    parser per connection (``feed(data, t) -> list``). ``_fileno(handle)``, when it gives a
    non-blocking descriptor, has the event loop read it instead of a thread calling ``_read``.
    """

    def __init__(self, name: str, on_records: RecordsCallback, on_state: StateCallback | None = None, *,
                 watchdog_s: float = WATCHDOG_S, backoff: Backoff | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.on_records = on_records
        self.on_state = on_state
        self.watchdog_s = float(watchdog_s)
        self.backoff = backoff or Backoff()
        self.clock = clock
        self.state = CLOSED
        self.stats = LinkStats()
        self.parser: Any = None
        self._handle: Any = None
        self._thread: threading.Thread | None = None
        self._reader_fd: int | None = None
        self._stop_reader = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._streaming = False
        self._reply = bytearray()
        self._reply_ev = asyncio.Event()
        self._wake = asyncio.Event()
        self._error: BaseException | None = None
        self._discard_before = float("-inf")
        self._generation = 0
        self._closing = False

    # --- subclass interface -------------------------------------------------------------

    def _open(self) -> Any:
        raise NotImplementedError

    def _read(self, handle: Any) -> bytes:
        raise NotImplementedError

    def _fileno(self, handle: Any) -> int | None:
        """A descriptor the event loop can watch instead of a reader thread (None: use ``_read``)."""
        return None

    def _close(self, handle: Any) -> None:
        raise NotImplementedError

    def _make_parser(self) -> Any:
        raise NotImplementedError

    async def _startup(self, attempt: int) -> None:
        """Bring the device to streaming; raise DeviceError (or OSError) on failure."""

    def _on_idle(self, now: float) -> None:
        """Called about every 100 ms while connected (the HID mode switch uses it)."""

    # --- the loop ---------------------------------------------------------------------------

    def close(self) -> None:
        """Ask :meth:`run` to stop (cancelling its task does the same)."""
        self._closing = True
        self._wake.set()

    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        attempt = 0
        try:
            while not self._closing:
                attempt += 1
                self._set_state(CONNECTING, f"attempt {attempt}")
                try:
                    await self._connect(attempt)
                except (DeviceError, OSError, ValueError) as e:
                    self.stats.failures += 1
                    await self._teardown()
                    delay = self.backoff.next()
                    log.warning("device did not start", extra={"device": self.name, "attempt": attempt,
                                                               "error": str(e), "retry_in_s": delay})
                    await self._sleep(delay)
                    continue
                attempt = 0
                self.backoff.reset()
                self.stats.connects += 1
                self._set_state(STREAMING, "startup done")
                why = await self._stream()
                await self._teardown()
                if self._closing:
                    break
                self.stats.losses += 1
                log.warning("device lost", extra={"device": self.name, "why": why})
                self._set_state(LOST, why)
                await self._sleep(self.backoff.next())
        finally:
            await self._teardown()
            self._set_state(CLOSED, "closed")

    async def _sleep(self, seconds: float) -> None:
        self._wake.clear()
        try:
            await asyncio.wait_for(self._wake.wait(), timeout=seconds)
        except TimeoutError:
            pass

    def _set_state(self, state: str, why: str) -> None:
        if state == self.state:
            return
        self.state = state
        if self.on_state is not None:
            try:
                self.on_state(state, why)
            except Exception:
                log.exception("device state callback failed", extra={"device": self.name})

    async def _connect(self, attempt: int) -> None:
        self._error = None
        self._reply.clear()
        self._streaming = False
        self.parser = self._make_parser()
        self._handle = await asyncio.to_thread(self._open)
        self._generation += 1
        fd = self._fileno(self._handle)
        if fd is not None:  # the event loop watches the port itself: no thread to hand each chunk over
            self._loop.add_reader(fd, self._on_readable, fd, self._generation)
            self._reader_fd = fd
        else:
            self._stop_reader.clear()
            self._thread = threading.Thread(target=self._reader, args=(self._handle, self._generation),
                                            name=f"{self.name}-reader", daemon=True)
            self._thread.start()
        await self._startup(attempt)
        self._raise_read_error()
        leftover = bytes(self._reply)
        self._reply.clear()
        self.stats.last_record_s = self.clock()
        self._streaming = True
        if leftover:
            self._deliver(leftover, self.clock())

    async def _stream(self) -> str:
        """Until the watchdog trips, a read fails or close(); why it ended."""
        tick = min(0.1, self.watchdog_s / 4)
        while not self._closing:
            if self._error is not None:
                return f"read failed: {self._error}"
            idle = self.clock() - self.stats.last_record_s
            if idle >= self.watchdog_s:
                return f"no complete record for {idle:.1f} s"
            self._on_idle(self.clock())
            await self._sleep(min(tick, self.watchdog_s - idle))
        return "closed"

    async def _teardown(self) -> None:
        self._streaming = False
        self._remove_reader()
        self._stop_reader.set()
        t, self._thread = self._thread, None
        if t is not None:
            await asyncio.to_thread(t.join, 2.0)
        h, self._handle = self._handle, None
        if h is not None:
            try:
                await asyncio.to_thread(self._close, h)
            except Exception as e:  # closing a vanished device may fail; it is gone either way
                log.debug("close failed", extra={"device": self.name, "error": repr(e)})

    # --- the reader thread and the loop-side delivery ------------------------------------------

    def _reader(self, handle: Any, generation: int) -> None:
        loop = self._loop
        assert loop is not None
        while not self._stop_reader.is_set():
            try:
                data = self._read(handle)
            except Exception as e:  # noqa: BLE001 - any read failure ends this connection
                if not self._stop_reader.is_set():
                    loop.call_soon_threadsafe(self._on_error, generation, e)
                return
            if data:
                t = time.monotonic()
                try:
                    loop.call_soon_threadsafe(self._on_chunk, generation, data, t)
                except RuntimeError:  # the loop is closed
                    return

    def _on_readable(self, fd: int, generation: int) -> None:
        """The loop's reader callback for a port it watches: what the port holds, stamped now."""
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            self._remove_reader()
            self._on_error(generation, e)
            return
        if not data:  # pyserial's rule: readable but empty is a device that went away
            self._remove_reader()
            self._on_error(generation, OSError("the port reports data but returns none (unplugged?)"))
            return
        self._on_chunk(generation, data, time.monotonic())

    def _remove_reader(self) -> None:
        fd, self._reader_fd = self._reader_fd, None
        if fd is not None and self._loop is not None:
            self._loop.remove_reader(fd)

    def _on_error(self, generation: int, e: BaseException) -> None:
        if generation == self._generation:
            self._error = e
            self._wake.set()
            self._reply_ev.set()

    def _on_chunk(self, generation: int, data: bytes, t: float) -> None:
        if generation != self._generation or t < self._discard_before:
            return
        self.stats.bytes_in += len(data)
        if self._streaming:
            self._deliver(data, t)
        else:
            self._reply += data
            self._reply_ev.set()

    def _deliver(self, data: bytes, t: float) -> None:
        records = self.parser.feed(data, t)
        if records:
            self.stats.records += len(records)
            self.stats.last_record_s = max(self.stats.last_record_s, t)
            try:
                self.on_records(records)
            except Exception:
                log.exception("device records callback failed", extra={"device": self.name})

    def _raise_read_error(self) -> None:
        if self._error is not None:
            raise DeviceError(f"{self.name}: read failed: {self._error}")

    # --- helpers for startup ----------------------------------------------------------------------

    def _flush_replies(self) -> None:
        """Forget what was received so far (chunks read before now are dropped when they land)."""
        self._discard_before = time.monotonic()
        self._reply.clear()

    async def _read_reply(self, n: int, timeout_s: float) -> bytes:
        deadline = self.clock() + timeout_s
        while len(self._reply) < n:
            self._raise_read_error()
            left = deadline - self.clock()
            if left <= 0:
                break
            self._reply_ev.clear()
            try:
                await asyncio.wait_for(self._reply_ev.wait(), timeout=left)
            except TimeoutError:
                break
        out = bytes(self._reply[:n])
        del self._reply[:n]
        return out


def _serial_module():
    import serial  # pyserial; a hard dependency, imported here so the pure package never needs it

    return serial


class SerialLink(DeviceLink):
    """A serial tracker (FASTRAK, Flock of Birds, LIBERTY) over pyserial, 8N1, no flow control.

    port: a device path or any pyserial URL (``loop://``, ``spy://...``, ``rfc2217://``).
    make_parser: ``() -> parser`` (``feed(data, t) -> list[Record]``; pass ``keep_raw`` to it).
    steps: ``attempt -> list[Step]`` (the driver's ``startup_steps``).
    time_scale: multiplies every step's wait (1 for hardware; small for emulators).
    reply_margin_s: extra time to wait for a reply beyond the step's ``wait_s``.
    """

    def __init__(self, port: str, baud: int, make_parser: Callable[[], Any],
                 steps: Callable[[int], Sequence[Step]], on_records: RecordsCallback,
                 on_state: StateCallback | None = None, *, name: str | None = None, time_scale: float = 1.0,
                 reply_margin_s: float = 0.5, watchdog_s: float = WATCHDOG_S, backoff: Backoff | None = None,
                 opener: Callable[..., Any] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(name or port, on_records, on_state, watchdog_s=watchdog_s, backoff=backoff, clock=clock)
        self.port, self.baud = port, int(baud)
        self.make_parser_fn, self.steps = make_parser, steps
        self.time_scale, self.reply_margin_s = float(time_scale), float(reply_margin_s)
        self.opener = opener

    def _make_parser(self) -> Any:
        return self.make_parser_fn()

    def _open(self) -> Any:
        serial = _serial_module()
        opener = self.opener or serial.serial_for_url
        kwargs = dict(baudrate=self.baud, bytesize=8, parity="N", stopbits=1, timeout=READ_TIMEOUT_S,
                      write_timeout=1.0, rtscts=False, xonxoff=False)
        if self.opener is None and "://" not in self.port:
            kwargs["exclusive"] = True  # a second daemon on the same port fails to open instead of stealing bytes
        return opener(self.port, **kwargs)

    def _fileno(self, handle: Any) -> int | None:
        if os.name == "posix" and type(handle) is _serial_module().Serial:  # not a wrapper, not a URL
            return handle.fd
        return None

    def _read(self, handle: Any) -> bytes:
        first = handle.read(1)  # blocks up to READ_TIMEOUT_S
        if not first:
            return b""
        n = handle.in_waiting
        return first + handle.read(n) if n else first

    def _close(self, handle: Any) -> None:
        handle.close()

    async def _write(self, data: bytes) -> None:
        h = self._handle
        await asyncio.to_thread(h.write, data)

    def _set_rts(self, on: bool) -> None:
        try:
            self._handle.rts = on
        except (OSError, ValueError, AttributeError):
            pass  # a pty (or a cable without RTS) has no modem lines

    async def _flush(self) -> None:
        self._flush_replies()
        try:
            await asyncio.to_thread(self._handle.reset_input_buffer)
        except (OSError, AttributeError):
            pass
        self._flush_replies()

    async def _startup(self, attempt: int) -> None:
        await self.run_steps(self.steps(attempt))

    async def run_steps(self, steps: Sequence[Step]) -> list[bytes]:
        """Execute startup steps on the open port; the replies read. Raises DeviceError."""
        replies = []
        for step in steps:
            if self._closing:
                raise DeviceError(f"{self.name}: closed during startup")
            if step.rts is not None:
                self._set_rts(step.rts)
            if step.flush_before:
                await self._flush()
            if step.send:
                await self._write(step.send)
            if step.reply_len:
                reply = await self._read_reply(step.reply_len, step.wait_s * self.time_scale + self.reply_margin_s)
                if len(reply) != step.reply_len or (step.check is not None and not step.check(reply)):
                    raise DeviceError(f"{self.name}: {step.note or repr(step.send)}: expected {step.reply_len} "
                                      f"bytes, got {len(reply)}: {reply[:64]!r}")
                replies.append(reply)
            elif step.wait_s:
                await asyncio.sleep(step.wait_s * self.time_scale)
            self._raise_read_error()
            if step.flush_after:
                await self._flush()
        return replies


def list_serial_ports() -> list[dict]:
    """What pyserial enumerates: device, description, hwid, USB vid/pid when known."""
    from serial.tools import list_ports

    out = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        out.append({"device": p.device, "description": p.description, "hwid": p.hwid,
                    "vid": p.vid, "pid": p.pid, "serial_number": p.serial_number})
    return out
