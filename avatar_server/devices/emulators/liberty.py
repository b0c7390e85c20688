"""A Polhemus LIBERTY (or PATRIOT) on a pty: trackers.md section 2.

Power-on state: ASCII (``F0``), inches, polled, output list 2,4,1, sensors with a receiver
active, hemisphere +X. Commands end with CR (case-insensitive) except a lone ``P``: it
stops continuous output, or when polled yields one frame (one record per active sensor).
Modelled: ``F0/F1 C P U0/U1 O H Q0 ^V ^U0 ^Y``; filters, boresight and ``@B`` are accepted.
``^V`` answers a 195-byte ASCII WhoAmI text starting with '0'. ``^U0`` answers the binary
station-state frame. ``C`` streams at the model's rate (Liberty 240 Hz), every active sensor
each frame. Binary records carry timestamp (ms since power-on or ``Q0``) and frame count.
ASCII-mode records (only ever produced before the driver switches to binary) are an
approximation: the reference does not give their layout.
"""

from __future__ import annotations

import time

import numpy as np

from ..common import DeviceFrame, transmitter_frame
from ..liberty import ITEMS, PREAMBLES, RATE_HZ, encode_record, encode_station_state
from .base import MotionSource, PtyEmulator

DEFAULT_ITEMS = (2, 4, 1)
WHOAMI_LEN = 195


def whoami_text(model: str) -> bytes:
    text = (f"0  \x16\r\n{model.upper()} emulator (avatar-server)\r\nSystem: 8 sensor, 240 Hz\r\n"
            "Firmware: emulated\r\nBoard: none\r\n").encode()
    return text.ljust(WHOAMI_LEN - 2, b" ") + b"\r\n"


class LibertyEmulator(PtyEmulator):
    name = "liberty"

    def __init__(self, source: MotionSource, frame: DeviceFrame | None = None, *, model: str = "liberty",
                 reinit_s: float = 0.2) -> None:
        super().__init__()
        self.source = source
        self.frame = frame or transmitter_frame()
        self.model = model
        self.preamble = PREAMBLES[model]
        self.rate_hz = RATE_HZ[model]
        self.reinit_s = reinit_s
        self.fitted = tuple(s for s in source.stations if 1 <= s <= 16)
        self._power_on()

    def _power_on(self) -> None:
        self.binary = False
        self.unit = "in"
        self.continuous = False
        self.items = {n: DEFAULT_ITEMS for n in self.fitted}
        self.hemisphere = {n: (1.0, 0.0, 0.0) for n in self.fitted}
        self._line = bytearray()
        self._due: float | None = None
        self._t_stream0 = self._clock0 = time.monotonic()
        self._frame_no = 0

    # output --------------------------------------------------------------------------------

    def _frame(self, now: float, command: int) -> None:
        frame = self.frame.with_unit(self.unit)
        ms = int((now - self._clock0) * 1000)
        for n in self.fitted:
            pos_m, quat, index = self.source.pose(n, now - self._t_stream0)
            p = np.array(frame.native_position(pos_m))
            h = np.array(self.hemisphere[n])
            if h.any() and float(p @ h) < 0:
                p = -p
            q = frame.native_orientation(quat)
            if self.binary:
                data = encode_record(n, self.items[n], p, q, preamble=self.preamble, command=command,
                                     timestamp_ms=ms, frame=self._frame_no)
            else:
                data = (f"{n:2d}  " + "".join(f"{v:9.3f}" for v in p) + "".join(f"{v:9.4f}" for v in q)
                        + "\r\n").encode()
            self._send_record(n, index, pos_m, quat, data)
        self._frame_no += 1

    def _next_due(self) -> float | None:
        return self._due if self.continuous else None

    def _emit(self, now: float) -> None:
        self._frame(now, 0x43)
        self._due = (self._due or now) + 1.0 / self.rate_hz
        if now - self._due > 0.1:
            self._due = now

    # input ---------------------------------------------------------------------------------

    def _on_input(self, data: bytes, now: float) -> None:
        for b in data:
            if now < self._busy_until:
                return
            if not self._line and b in b"Pp":
                if self.continuous:
                    self.continuous = False
                else:
                    self._frame(now, 0x50)
                continue
            if b == 0x0D:
                line, self._line = bytes(self._line), bytearray()
                self._command(line, now)
            elif b != 0x0A:
                self._line.append(b)

    def _stations(self, spec: str) -> list[int]:
        if spec.strip() == "*":
            return list(self.fitted)
        try:
            n = int(spec)
        except ValueError:
            return []
        return [n] if n in self.fitted else []

    def _command(self, line: bytes, now: float) -> None:
        if not line:
            return
        c = line[0]
        text = line[1:].decode("latin-1").strip()
        if c == 0x19:
            self._power_on()
            self._busy(self.reinit_s, now)
            return
        if c == 0x16:
            self._send(whoami_text(self.model))
            return
        if c == 0x15:
            mask = sum(1 << (n - 1) for n in self.fitted)
            self._send(encode_station_state(mask, mask, preamble=self.preamble))
            return
        letter = chr(c).upper()
        if letter == "F":
            self.binary = text == "1"
        elif letter == "C" and not text:
            if not self.continuous:
                self.continuous = True
                self._due = now
        elif letter == "U":
            self.unit = "cm" if text == "1" else "in"
        elif letter == "Q":
            self._clock0 = now
            self._frame_no = 0
        elif letter == "O":
            spec, _, rest = text.partition(",")
            try:
                items = tuple(int(v) for v in rest.split(",") if v.strip())
            except ValueError:
                return
            if items and all(i in ITEMS for i in items):
                for n in self._stations(spec):
                    self.items[n] = items
        elif letter == "H":
            spec, _, rest = text.partition(",")
            try:
                vec = tuple(float(v) for v in rest.split(","))
            except ValueError:
                return
            if len(vec) == 3:
                for n in self._stations(spec):
                    self.hemisphere[n] = vec
        # X, Y (filters), B, ^B (boresight), @B (USB buffering): accepted, no effect
