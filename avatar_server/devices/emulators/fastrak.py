"""A Polhemus FASTRAK on a pty: answers the commands of trackers.md section 1.3 and streams
records at 120 Hz (one station per system cycle, so 120/N Hz per station).

Power-on state (as the device after ``^Y``): ASCII, inches, polled, output list 2,4,1 on
every station, stations with a receiver on, hemisphere +X. Modelled: ``c C P F f U u S``,
``O l H`` (set and query), ``^Y`` (silent for ``reinit_s``), ``B b G A R r x v e o X ^K``
(accepted, no effect). Unknown single letters are ignored, as the driver's reset escalation
(``t``, ``Y``) expects. The device mirrors a position that lies outside its hemisphere
(``p -> -p``), as the real one does, unless hemisphere tracking (``H n,0,0,0``) is on.
"""

from __future__ import annotations

import time

import numpy as np

from ..common import DeviceFrame, transmitter_frame
from ..fastrak import (
    ITEMS,
    SYSTEM_RATE_HZ,
    encode_record,
    encode_status_record,
    record_length,
    station_char,
    status_flags,
)
from .base import MotionSource, PtyEmulator

PARAM_COMMANDS = set("ABbeGHIlNOoQqRrVvxXEM")
DEFAULT_ITEMS = (2, 4, 1)


def _fields(text: str) -> list[str]:
    return [f.strip() for f in text.split(",")]


class FastrakEmulator(PtyEmulator):
    name = "fastrak"

    def __init__(self, source: MotionSource, frame: DeviceFrame | None = None, *, reinit_s: float = 0.2,
                 rate_hz: float = SYSTEM_RATE_HZ) -> None:
        super().__init__()
        self.source = source
        self.frame = frame or transmitter_frame()
        self.reinit_s = reinit_s
        self.rate_hz = rate_hz
        self.fitted = tuple(s for s in source.stations if 1 <= s <= 4)
        self._power_on()

    def _power_on(self) -> None:
        self.binary = False
        self.unit = "in"
        self.continuous = False
        self.items = {n: DEFAULT_ITEMS for n in range(1, 5)}
        self.enabled = {n: n in self.fitted for n in range(1, 5)}
        self.hemisphere = {n: (1.0, 0.0, 0.0) for n in range(1, 5)}
        self._cmd: bytearray | None = None
        self._due: float | None = None
        self._rr = 0
        self._t_stream0 = time.monotonic()

    # output --------------------------------------------------------------------------------

    def _record(self, station: int, now: float) -> None:
        pos_m, quat, index = self.source.pose(station, now - self._t_stream0)
        frame = self.frame.with_unit(self.unit)
        p = np.array(frame.native_position(pos_m))
        h = np.array(self.hemisphere[station])
        if h.any() and float(p @ h) < 0:
            p = -p
        q = frame.native_orientation(quat)
        data = encode_record(station, self.items[station], p, q, binary=self.binary)
        self._send_record(station, index, pos_m, quat, data)

    def _active(self) -> list[int]:
        return [n for n in range(1, 5) if self.enabled[n]]

    def _next_due(self) -> float | None:
        return self._due if self.continuous else None

    def _emit(self, now: float) -> None:
        active = self._active()
        if not active:
            self._due = now + 1.0 / self.rate_hz
            return
        self._rr %= len(active)
        self._record(active[self._rr], now)
        self._rr += 1
        self._due = (self._due or now) + 1.0 / self.rate_hz
        if now - self._due > 0.1:  # fell behind: a real device drops solutions
            self._due = now

    def _reply(self, station: int, letter: str, body: str) -> None:
        self._send(b"2" + bytes([station_char(station)]) + letter.encode() + body.encode() + b"\r\n")

    def _error(self, command: str, code: int) -> None:
        self._send(b"2 E*ERROR*" + command.encode("latin-1") + f" *ERROR* EC {code}".encode() + b"\r\n")

    # input ---------------------------------------------------------------------------------

    def _on_input(self, data: bytes, now: float) -> None:
        for b in data:
            if now < self._busy_until:
                return
            if self._cmd is not None:
                if b == 0x0D:
                    cmd, self._cmd = self._cmd.decode("latin-1"), None
                    self._param_command(cmd)
                elif b != 0x0A:
                    self._cmd.append(b)
                continue
            ch = chr(b)
            if ch in PARAM_COMMANDS:
                self._cmd = bytearray([b])
            elif b == 0x19:  # ^Y: re-initialise, silent for a while
                self._power_on()
                self._busy(self.reinit_s, now)
            elif ch == "c":
                self.continuous = False
            elif ch == "C":
                if not self.continuous:
                    self.continuous = True
                    self._due = now
            elif ch == "P":
                if not self.continuous:
                    for n in self._active():
                        self._record(n, now)
            elif ch == "F":
                self.binary = False
            elif ch == "f":
                self.binary = True
            elif ch == "U":
                self.unit = "in"
            elif ch == "u":
                self.unit = "cm"
            elif ch == "S":
                flags = status_flags(binary=self.binary, cm=self.unit == "cm", continuous=self.continuous)
                fitted = sum(1 << (n - 1) for n in self.fitted)
                self._send(encode_status_record(station=1, flags=flags, stations_fitted=fitted))
            # anything else (CR, LF, ^K, W, t, Y, ...): no reply

    def _param_command(self, cmd: str) -> None:
        letter, rest = cmd[0], cmd[1:]
        f = _fields(rest) if rest.strip() else []
        try:
            station = int(f[0]) if f and f[0] else None
        except ValueError:
            self._error(cmd, -2)
            return
        if station is not None and not 1 <= station <= 4:
            self._error(cmd, -3)
            return
        args = f[1:]
        if letter == "O" and station is not None:
            if not args:
                self._reply(station, "O", ",".join(f"{i:3d}" for i in self.items[station]))
                return
            try:
                items = tuple(int(float(a)) for a in args if a)
            except ValueError:
                self._error(cmd, -2)
                return
            if not items or any(i not in ITEMS for i in items) or len(items) > 32 \
                    or record_length(items, False) - 3 > 254:
                self._error(cmd, -3)
                return
            self.items[station] = items
        elif letter == "l" and station is not None:
            if not args:
                self._reply(station, "l", "".join("1" if self.enabled[n] else "0" for n in range(1, 5)))
                return
            self.enabled[station] = args[0].startswith("1") and station in self.fitted
        elif letter == "H" and station is not None:
            if not args:
                self._reply(station, "H", "".join(f"{v:7.2f}" for v in self.hemisphere[station]))
                return
            try:
                vec = [float(a) if a else old
                       for a, old in zip((args + [""] * 3)[:3], self.hemisphere[station], strict=True)]
            except ValueError:
                self._error(cmd, -2)
                return
            self.hemisphere[station] = tuple(vec)  # type: ignore[assignment]
        # B b G A R r x v e o X I N Q ...: accepted, no effect on the emulated output
