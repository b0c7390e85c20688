"""Razer Hydra (Sixense) over USB HID: the 52-byte motion report, the mode-switch feature report.

Wire format (shared/docs/trackers.md section 4; as implemented: docs/devices.md): the
report has no report-id byte. Bytes 0..6 unknown, byte 7 a sequence counter (+1 per report,
wraps at 256), then two 22-byte controller blocks at 8 (controller 0, left) and 30 (1, right):
int16 LE position x, y, z (mm), int16 LE quaternion w, x, y, z (/ 32768, normalised), u8
buttons (bit 7 is always set: masked off), int16 LE joystick x, y (/ 32768), u8 trigger
(/ 255), 2 unknown bytes. HID delivers whole reports, so there is no byte resync: a report
of any other length is counted bad (the device is not, or no longer, in motion mode).

Native frame: VRPN's reading (the drivers DISAGREE): position kept (mm -> m), quaternion
(w, x, -y, -z). Then ``frame`` (default identity: no axis swap) maps to our world; the
heading is left to calibration. Hemisphere: positions can come back mirrored through the
base; run the samples through :class:`~.common.SampleFilter` (centre = the base).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np

from ..sensors import Role, SensorSample
from .common import DeviceFrame

VENDOR_ID = 0x1532
PRODUCT_ID = 0x0300
REPORT_LEN = 52
FEATURE_LEN = 91  # report id 0 + 90 data bytes
RATE_HZ = 250.0
"""Interrupt endpoint interval 4 ms (Monado's comment says 60 Hz: DISAGREE)."""

BUTTONS = {"bumper": 0x01, "3": 0x02, "1": 0x04, "2": 0x08, "4": 0x10, "start": 0x20, "joystick": 0x40}

_BLOCK = "3h4hB2hB2x"
_REPORT = struct.Struct("<7xB" + _BLOCK + _BLOCK)


def hydra_frame() -> DeviceFrame:
    """Identity axes, millimetres: the raw axes are taken as ours (calibration fixes the heading)."""
    return DeviceFrame(np.eye(3), np.zeros(3), np.eye(3), "mm")


def feature_report(motion: bool = True) -> bytes:
    """The 91-byte SET_FEATURE buffer (report id 0 first) that switches to motion (or gamepad) mode."""
    buf = bytearray(FEATURE_LEN)
    buf[6] = 0x01
    buf[8] = 0x04
    buf[9] = 0x03 if motion else 0x00
    buf[89] = 0x06 if motion else 0x05
    return bytes(buf)


def parse_feature_report(buf: bytes) -> str | None:
    """"motion" or "gamepad" for a mode-switch feature report (91 bytes with the id, or 90 without), else None."""
    if len(buf) == FEATURE_LEN - 1:
        buf = b"\x00" + buf
    if len(buf) != FEATURE_LEN or buf[0] != 0:
        return None
    for mode, motion in (("motion", True), ("gamepad", False)):
        if buf == feature_report(motion):
            return mode
    return None


@dataclass(slots=True, eq=False)
class HydraController:
    """One controller of a report. position_m (3,), orientation_wxyz (4,): our frame.
    native_position_mm / native_quat: as on the wire (counts / 32768, not normalised).
    buttons: bit mask (:data:`BUTTONS`), joystick: (x, y) in -1..1, trigger: 0..1.
    valid: the quaternion was close to unit (a zero quaternion means no data). Read-only by
    convention, not frozen: a frozen dataclass's ``__init__`` is a quarter of the parse time."""

    position_m: np.ndarray
    orientation_wxyz: np.ndarray
    native_position_mm: tuple[int, int, int]
    native_quat: tuple[float, float, float, float]
    buttons: int
    joystick: tuple[float, float]
    trigger: float
    valid: bool = True

    def pressed(self, name: str) -> bool:
        return bool(self.buttons & BUTTONS[name])


@dataclass(slots=True, eq=False)
class HydraReport:
    """One 52-byte motion report: sequence counter, host arrival time, both controllers (read-only,
    not frozen, as :class:`HydraController`)."""

    sequence: int
    t_s: float
    controllers: tuple[HydraController, HydraController]
    raw: bytes | None = None

    def samples(self, roles: tuple[Role, Role] = (Role.LEFT_HAND, Role.RIGHT_HAND),
                sensor_ids: tuple[int, int] = (0, 1)) -> tuple[SensorSample, SensorSample]:
        """The two hand samples; grip = the analog trigger (0..1)."""
        return tuple(SensorSample(role, c.position_m, c.orientation_wxyz, self.t_s, c.valid, c.trigger, sid)
                     for role, c, sid in zip(roles, self.controllers, sensor_ids, strict=True))  # type: ignore


def encode_report(sequence: int, controllers) -> bytes:
    """A 52-byte report. controllers: two dicts with ``position_mm`` (3 ints), ``quat`` (4 floats,
    scaled by 32768 and saturated), optional ``buttons`` (bit 7 is set as the device does),
    ``joystick`` (2 floats -1..1) and ``trigger`` (0..1)."""
    def counts(v: float) -> int:
        return max(-32768, min(32767, int(round(v * 32768.0))))

    values: list[int] = [sequence & 0xFF]
    for c in controllers:
        values += [int(v) for v in c["position_mm"]]
        values += [counts(v) for v in c["quat"]]
        values.append(0x80 | (int(c.get("buttons", 0)) & 0x7F))
        values += [counts(v) for v in c.get("joystick", (0.0, 0.0))]
        values.append(max(0, min(255, int(round(float(c.get("trigger", 0.0)) * 255)))))
    return _REPORT.pack(*values)


class HydraParser:
    """52-byte HID reports -> :class:`HydraReport`. Counters: ``records`` (good reports),
    ``bad_records`` (wrong length), ``dropped_bytes`` (their bytes), ``lost_reports`` (sequence gaps)."""

    def __init__(self, frame: DeviceFrame | None = None, keep_raw: bool = False) -> None:
        self.frame = frame or hydra_frame()
        self.keep_raw = keep_raw
        self.records = 0
        self.dropped_bytes = 0
        self.bad_records = 0
        self.lost_reports = 0
        self._last_seq: int | None = None

    def feed(self, data: bytes, t_arrival_s: float) -> list[HydraReport]:
        """One HID read (one whole report); never raises."""
        report = self.parse(data, t_arrival_s)
        return [] if report is None else [report]

    def parse(self, data: bytes, t_arrival_s: float) -> HydraReport | None:
        if len(data) != REPORT_LEN:
            self.bad_records += 1
            self.dropped_bytes += len(data)
            return None
        v = _REPORT.unpack(data)
        seq = v[0]
        if self._last_seq is not None:
            self.lost_reports += (seq - self._last_seq - 1) % 256
        self._last_seq = seq
        ctrls = (self._controller(v[1:12]), self._controller(v[12:23]))
        self.records += 1
        return HydraReport(seq, float(t_arrival_s), ctrls, bytes(data) if self.keep_raw else None)

    def _controller(self, v) -> HydraController:
        px, py, pz, qw, qx, qy, qz, buttons, jx, jy, trig = v
        w, x, y, z = native_q = (qw / 32768.0, qx / 32768.0, qy / 32768.0, qz / 32768.0)
        valid = abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) < 0.1
        q = (w, x, -y, -z) if valid else (1.0, 0.0, 0.0, 0.0)
        pos = (px, py, pz)
        frame = self.frame
        return HydraController(frame.position_m(pos), frame.orientation_wxyz(q), pos, native_q, buttons & 0x7F,
                               (jx / 32768.0, jy / 32768.0), trig / 255.0, valid)


@dataclass
class HydraModeSwitch:
    """The connect state machine of section 4.2, pure: the transport reports what it saw and
    the time; this says what to send. Listen ``listen_s`` for reports; if none came, send the
    motion feature report and listen ``retry_s``, then repeat."""

    listen_s: float = 1.0
    retry_s: float = 5.0
    state: str = "listening"
    was_gamepad: bool = False
    _deadline: float | None = field(default=None, repr=False)

    def step(self, now_s: float, got_report: bool) -> bytes | None:
        """Call on each read (or timeout). Returns a feature report to send, or None."""
        if got_report:
            self.state = "motion"
            return None
        if self.state == "motion":
            return None
        if self._deadline is None:
            self._deadline = now_s + self.listen_s
            return None
        if now_s >= self._deadline:
            self.was_gamepad = True
            self.state = "switching"
            self._deadline = now_s + self.retry_s
            return feature_report(True)
        return None

    def on_exit(self) -> bytes | None:
        """The gamepad feature report to send when closing, if the device was in gamepad mode."""
        return feature_report(False) if self.was_gamepad else None
