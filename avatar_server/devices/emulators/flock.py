"""An Ascension Flock of Birds (master plus FBB slaves) on a pty: trackers.md section 3.

Each station of the motion source is one bird with a receiver, at FBB address = station.
Power-on state: POSITION/ANGLES (``Y``, the factory default), forward hemisphere, no
buttons, group mode off, not auto-configured (system status shows the birds accessible but
not running), 36-inch scale (144 with ``ert=True``). Commands are single bytes with data
(no CR); ``0xF0+a`` (or ``0xE0+a-16``, ``0xA0 a``) sends the next command to bird a.
``B`` makes one record (group mode: one per bird) and stops the stream; ``@`` streams at the
rate the crystal and rate count give (100 Hz): all birds each cycle in group mode, in
ascending address order. ``O`` replies at once with the parameter's bytes (no phasing bits).
A position outside a bird's hemisphere is reported mirrored, as the real device does.
"""

from __future__ import annotations

import struct
import time

import numpy as np

from ..common import DeviceFrame, transmitter_frame
from ..flock import (
    CHANGE,
    EXAMINE,
    FORMAT_OF_COMMAND,
    HEMISPHERE_VECTORS,
    HEMISPHERES,
    PARAM_AUTOCONFIG,
    PARAM_CRYSTAL,
    PARAM_ERROR,
    PARAM_EXPANDED_ERROR,
    PARAM_FBB_ADDRESS,
    PARAM_FBB_ADDRESSING,
    PARAM_GROUP_MODE,
    PARAM_HEMISPHERE,
    PARAM_LENGTHS,
    PARAM_POSITION_SCALING,
    PARAM_RATE,
    PARAM_RATE_COUNT,
    PARAM_SOFTWARE_REVISION,
    PARAM_STATUS,
    PARAM_SYSTEM_STATUS,
    FlockConfig,
    encode_record,
    measurement_rate_hz,
)
from .base import MotionSource, PtyEmulator

_DATA_LEN = {0x4D: 1, 0x4C: 2, 0x41: 1, 0x30: 1, EXAMINE: 1}  # CHANGE: param + its length
_HEMI_OF_BYTES = {v: k for k, v in HEMISPHERES.items()}


class FlockEmulator(PtyEmulator):
    name = "flock"

    def __init__(self, source: MotionSource, frame: DeviceFrame | None = None, *, ert: bool = False,
                 crystal_mhz: int = 32, rate_count: int = 9700, autoconfig_s: float = 0.05) -> None:
        super().__init__()
        self.source = source
        self.frame = (frame or transmitter_frame()).with_unit("in")
        self.ert = ert
        self.crystal_mhz = crystal_mhz
        self.rate_count = rate_count
        self.rate_hz = measurement_rate_hz(bytes([crystal_mhz, 0, rate_count & 0xFF, rate_count >> 8])) or 100.0
        self.autoconfig_s = autoconfig_s
        self.birds = tuple(sorted(source.stations))
        self.master = self.birds[0]
        self._power_on()

    def _power_on(self) -> None:
        self.formats = {a: "POSITION/ANGLES" for a in self.birds}
        self.hemispheres = {a: "forward" for a in self.birds}
        self.buttons = {a: False for a in self.birds}
        self.group = False
        self.scaling = 0
        self.fbb_running = False
        self.streaming = False
        self.paused = False
        self._target: int | None = None
        self._pending: bytearray | None = None  # a command waiting for its data bytes
        self._need = 0
        self._due: float | None = None
        self._t_stream0 = time.monotonic()

    @property
    def range_in(self) -> float:
        return 144.0 if self.ert else (72.0 if self.scaling else 36.0)

    # output --------------------------------------------------------------------------------

    def _record(self, address: int, now: float) -> None:
        pos_m, quat, index = self.source.pose(address, now - self._t_stream0)
        p = np.array(self.frame.native_position(pos_m))
        h = np.array(HEMISPHERE_VECTORS[self.hemispheres[address]], dtype=float)
        if float(p @ h) < 0:
            p = -p
        cfg = FlockConfig(receivers=(address,), data_format=self.formats[address], group=self.group,
                          buttons=self.buttons[address], range_in=self.range_in)
        data = encode_record(cfg, p, self.frame.native_orientation(quat), address=address)
        self._send_record(address, index, pos_m, quat, data)

    def _point(self, now: float) -> None:
        for a in (self.birds if self.group else (self._target or self.master,)):
            self._record(a, now)

    def _next_due(self) -> float | None:
        return self._due if self.streaming and not self.paused else None

    def _emit(self, now: float) -> None:
        self._point(now)
        self._due = (self._due or now) + 1.0 / self.rate_hz
        if now - self._due > 0.1:
            self._due = now

    def _examine(self, param: int) -> bytes:
        if param == PARAM_STATUS:
            return struct.pack("<H", 0x8000 | (0x0400 if self.fbb_running else 0))
        if param == PARAM_SOFTWARE_REVISION:
            return bytes([67, 3])
        if param == PARAM_CRYSTAL:
            return bytes([self.crystal_mhz, 0])
        if param == PARAM_POSITION_SCALING:
            return bytes([self.scaling, 0])
        if param == PARAM_RATE_COUNT:
            return struct.pack("<H", self.rate_count)
        if param == PARAM_RATE:
            return struct.pack("<H", int(round(self.rate_hz * 256)) & 0xFFFF)
        if param in (PARAM_ERROR, PARAM_FBB_ADDRESSING):
            return b"\x00"
        if param == PARAM_EXPANDED_ERROR:
            return b"\x00\x00"
        if param == PARAM_FBB_ADDRESS:
            return bytes([self._target or self.master])
        if param == PARAM_HEMISPHERE:
            return HEMISPHERES[self.hemispheres[self._target or self.master]]
        if param == PARAM_GROUP_MODE:
            return bytes([int(self.group)])
        if param == PARAM_SYSTEM_STATUS:
            out = bytearray(14)
            for a in self.birds:
                if 1 <= a <= 14:
                    out[a - 1] = 0x80 | (0x40 if self.fbb_running else 0) | 0x20 | (0x10 if self.ert and a == 1 else 0)
            return bytes(out)
        if param == PARAM_AUTOCONFIG:
            return bytes([len(self.birds)])
        return bytes(PARAM_LENGTHS.get(param, 2))

    # input ---------------------------------------------------------------------------------

    def _on_input(self, data: bytes, now: float) -> None:
        for b in data:
            if self._pending is not None:
                self._pending.append(b)
                if self._pending[0] == CHANGE and len(self._pending) == 2:
                    self._need = PARAM_LENGTHS.get(b, 2)
                    continue
                self._need -= 1
                if self._need <= 0:
                    cmd, self._pending = bytes(self._pending), None
                    self._command(cmd, now)
                continue
            if self._target == -1:  # after 0xA0: the address byte
                self._target = b
                continue
            if 0xF1 <= b <= 0xFE:
                self._target = b - 0xF0
                continue
            if 0xE0 <= b <= 0xEF:
                self._target = b - 0xE0 + 16
                continue
            if b == 0xA0:
                self._target = -1
                continue
            if b in _DATA_LEN or b == CHANGE:
                self._pending = bytearray([b])
                self._need = _DATA_LEN.get(b, 1)
                continue
            self._command(bytes([b]), now)

    def _command(self, cmd: bytes, now: float) -> None:
        target = self._target if self._target and self._target in self.birds else self.master
        self._target = None
        c = cmd[0]
        if c == 0x42:  # B: point (and stop streaming)
            self.streaming = False
            self._point(now)
        elif c == 0x40:  # @: stream
            if not self.streaming:
                self.streaming = True
                self._due = now
        elif c in FORMAT_OF_COMMAND:
            self.formats[target] = FORMAT_OF_COMMAND[c]
        elif c == 0x4D:
            self.buttons[target] = bool(cmd[1])
        elif c == 0x4E:  # N: button read
            self._send(b"\x00")
        elif c == 0x4C:
            self.hemispheres[target] = _HEMI_OF_BYTES.get(cmd[1:3], self.hemispheres[target])
        elif c == 0x47:  # G: sleep
            self.streaming = False
        elif c == 0x2F:  # /: FBB reset
            self.fbb_running = False
            self._busy(self.autoconfig_s, now)
        elif c == 0x13:
            self.paused = True
        elif c == 0x11:
            self.paused = False
        elif c == EXAMINE:
            self._send(self._examine(cmd[1]))
        elif c == CHANGE:
            param, value = cmd[1], cmd[2:]
            if param == PARAM_AUTOCONFIG:
                self.fbb_running = value[0] >= len(self.birds) if value else False
                self._busy(self.autoconfig_s, now)
            elif param == PARAM_GROUP_MODE:
                self.group = bool(value[0])
            elif param == PARAM_POSITION_SCALING:
                self.scaling = 1 if value and value[0] else 0
        # F (run), Q R S T (report rate), A (CRT sync), 0 (next transmitter): accepted
