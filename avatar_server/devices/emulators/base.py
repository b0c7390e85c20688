"""The pty emulator skeleton and the motion sources the emulators play.

:class:`PtyEmulator` opens a pseudo-terminal pair (raw mode), exposes the slave path as
``port`` (open it with pyserial or ``os.open``), and runs the device in a background
thread: bytes written by the host are handed to the device's command handler, and while the
device streams, records go out at its rate. ``start()`` is power-on (state reset to the
device's defaults), ``stop()`` is power-off (silence); the pty stays, so a driver can test
reconnecting. ``close()`` removes the pty.

The emulator keeps one slave descriptor open itself: a pty whose slave is closed makes the
master read EIO, and a real serial port also keeps its line settings while nobody has it
open. Output that the host does not read piles up in the pty buffer as in a real UART's
FIFO; when the buffer is full, whole records are dropped and counted (``overruns``).
"""

from __future__ import annotations

import errno
import math
import os
import select
import termios
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass

import numpy as np

from ...recording.format import Recording


@dataclass(frozen=True)
class Sent:
    """A data record the emulator wrote: station, the source's sample index (-1 for synthetic
    motion), the true pose in our frame, and the bytes."""

    station: int
    index: int
    position_m: np.ndarray
    orientation_wxyz: np.ndarray
    data: bytes


class MotionSource:
    """Where the emulated sensors are: ``pose(station, t_s) -> (position_m, orientation_wxyz, index)``
    in our world frame, at playback time ``t_s`` since the stream started."""

    stations: tuple[int, ...] = ()

    def pose(self, station: int, t_s: float) -> tuple[np.ndarray, np.ndarray, int]:
        raise NotImplementedError


class RecordingSource(MotionSource):
    """A recording, played in real time with sample-and-hold per sensor, looping.

    stations: {device station: recording sensor_id}; default stations 1..4 <- sensor ids 0..3.
    """

    def __init__(self, recording: Recording, stations: dict[int, int] | None = None, loop: bool = True) -> None:
        a = recording.arrays
        ids = sorted(set(a.sensor_id.tolist()))
        self.mapping = stations or {k + 1: sid for k, sid in enumerate(ids[:4])}
        self.stations = tuple(sorted(self.mapping))
        self.loop = loop
        self._t0 = float(a.t_s.min()) if len(a) else 0.0
        self.duration_s = (float(a.t_s.max()) - self._t0) if len(a) else 0.0
        self._per: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for st, sid in self.mapping.items():
            idx = np.flatnonzero(a.sensor_id == sid)
            if not len(idx):
                raise ValueError(f"recording has no samples of sensor {sid} (station {st})")
            self._per[st] = (a.t_s[idx] - self._t0, idx)
        self._pos = a.position_m
        self._quat = a.orientation_wxyz

    def pose(self, station: int, t_s: float):
        t, idx = self._per[station]
        if self.loop and self.duration_s > 0:
            t_s = t_s % (self.duration_s + 1e-9)
        k = int(np.searchsorted(t, t_s, side="right")) - 1
        i = int(idx[max(k, 0)])
        return self._pos[i], self._quat[i], i


class SyntheticSource(MotionSource):
    """Four sensors moving on small circles in front of the origin, turning slowly about +Y."""

    def __init__(self, stations=(1, 2, 3, 4), centre_m=(0.0, 1.0, 0.5), radius_m: float = 0.2,
                 period_s: float = 2.0) -> None:
        self.stations = tuple(stations)
        self.centre = np.asarray(centre_m, dtype=float)
        self.radius = radius_m
        self.period = period_s

    def pose(self, station: int, t_s: float):
        a = 2 * math.pi * (t_s / self.period + station / 4.0)
        p = self.centre + np.array([self.radius * math.cos(a), 0.1 * station, self.radius * math.sin(a)])
        h = 0.25 * a
        return p, np.array([math.cos(h), 0.0, math.sin(h), 0.0]), -1


class PtyEmulator:
    """A serial device on the far side of a pty. Subclasses implement the protocol:
    ``_power_on()``, ``_on_input(data, now)``, ``_next_due()`` and ``_emit(now)``."""

    name = "device"

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        attrs = termios.tcgetattr(self._slave)
        attrs[4] = attrs[5] = termios.B115200
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self.sent: deque[Sent] = deque(maxlen=100_000)
        self.received = bytearray()  # every byte the host wrote, for tests
        self.overruns = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t_stream0 = 0.0
        self._busy_until = 0.0

    # lifecycle ---------------------------------------------------------------------------------

    def start(self) -> PtyEmulator:
        """Power on: reset to defaults and run."""
        if self._thread is not None:
            return self
        self._power_on()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Power off: the device falls silent and forgets its state (the pty stays)."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None

    def close(self) -> None:
        self.stop()
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    @property
    def running(self) -> bool:
        return self._thread is not None

    def __enter__(self) -> PtyEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # for subclasses ------------------------------------------------------------------------------

    def _power_on(self) -> None:
        raise NotImplementedError

    def _on_input(self, data: bytes, now: float) -> None:
        raise NotImplementedError

    def _next_due(self) -> float | None:
        """Monotonic time of the next record to send, None when not streaming."""
        return None

    def _emit(self, now: float) -> None:
        pass

    def _busy(self, seconds: float, now: float) -> None:
        """Model a command that keeps the device silent (and deaf) for a while."""
        self._busy_until = max(self._busy_until, now + seconds)

    def _send(self, data: bytes) -> bool:
        """Write all of ``data`` to the host (waits up to 0.2 s for room); False if dropped."""
        view = memoryview(data)
        deadline = time.monotonic() + 0.2
        while view:
            try:
                n = os.write(self._master, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            except OSError as e:
                if e.errno not in (errno.EIO, errno.EAGAIN):
                    raise
            left = deadline - time.monotonic()
            if left <= 0 or self._stop.is_set():
                self.overruns += 1
                return False
            select.select([], [self._master], [], min(left, 0.02))
        return True

    def _send_record(self, station: int, index: int, position_m, orientation_wxyz, data: bytes) -> None:
        if self._send(data):
            self.sent.append(Sent(station, index, np.asarray(position_m, float).copy(),
                                  np.asarray(orientation_wxyz, float).copy(), data))

    # the thread --------------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            due = self._next_due()
            timeout = 0.05 if due is None else max(0.0, min(0.05, due - now))
            try:
                ready, _, _ = select.select([self._master], [], [], timeout)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    time.sleep(0.01)
                    data = b""
                if data:
                    self.received += data
                    if now >= self._busy_until:
                        with self._lock:
                            self._on_input(data, now)
            if now < self._busy_until:
                continue
            due = self._next_due()
            if due is not None and now >= due:
                with self._lock:
                    self._emit(now)
