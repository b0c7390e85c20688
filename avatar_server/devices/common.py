"""What every tracker driver shares: the parsed record, the frame conversion at the
driver edge, the resynchronising stream-parser skeleton, startup steps, and the
magnetic-tracker filter (hemisphere flips and impossible jumps).

Pure: bytes and timestamps in, values out. No clock, no thread, no device
(docs/style.md section 1). Byte layouts per device: docs/devices.md.

**Frames.** Polhemus and Ascension report in the transmitter's frame: +X forward,
+Y right, +Z down, right-handed, in inches or centimetres. Ours is right-handed,
+X left, +Y up, +Z forward, metres (docs/conventions.md). :class:`DeviceFrame` holds
``world_from_device`` (a rotation), the transmitter's position in our world, and
``receiver_from_sensor``, the relabelling of the receiver's own axes into ours, so
that a receiver aligned with an upright transmitter reads identity::

    position_m        = world_from_device @ (native_position * metres_per_unit) + origin_m
    world_from_sensor = world_from_device @ device_from_receiver @ receiver_from_sensor

**Resync.** :class:`StreamParser` keeps a buffer and asks its device subclass, at
each candidate start, for one of: a record (consume it), "need more bytes", or
"drop k bytes" (garbage, or a complete candidate that failed validation, which is
also counted in ``bad_records``). It never raises on device bytes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import UsageError
from ..sensors import Role, SensorSample
from ..transforms import quat_from_matrix

METRES_PER_UNIT = {"in": 0.0254, "cm": 0.01, "mm": 0.001, "m": 1.0}

# ours_from_device for a device frame with +X forward, +Y right, +Z down:
# our x (left) = -device y, our y (up) = -device z, our z (forward) = device x.
OURS_FROM_XFWD_YRIGHT_ZDOWN = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

Quat = tuple[float, float, float, float]


# --- small float quaternion math (per record, faster than numpy on 4 numbers) ---------------


def qmul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b, (w, x, y, z): rotate by b, then by a."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def qconj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_wxyz_from_azelroll_deg(az: float, el: float, roll: float) -> Quat:
    """R = Rz(az) @ Ry(el) @ Rx(roll) (Polhemus/Ascension Euler angles, degrees) as (w, x, y, z)."""
    h = math.pi / 360.0
    cz, sz = math.cos(az * h), math.sin(az * h)
    cy, sy = math.cos(el * h), math.sin(el * h)
    cx, sx = math.cos(roll * h), math.sin(roll * h)
    w1, x1, y1, z1 = cz * cy, -sz * sy, cz * sy, sz * cy
    return (w1 * cx - x1 * sx, w1 * sx + x1 * cx, y1 * cx + z1 * sx, z1 * cx - y1 * sx)


def azelroll_deg_from_quat_wxyz(q) -> tuple[float, float, float]:
    """Inverse of :func:`quat_wxyz_from_azelroll_deg`: (az, el, roll) degrees, el in [-90, 90]."""
    w, x, y, z = (float(v) for v in q)
    az = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    el = math.asin(max(-1.0, min(1.0, 2 * (w * y - x * z))))
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return (math.degrees(az), math.degrees(el), math.degrees(roll))


def quat_wxyz_from_columns(c0, c1, c2) -> Quat:
    """Quaternion of the rotation whose columns are the receiver's x, y, z axes (direction cosines)."""
    m = np.array([c0, c1, c2], dtype=float).T
    return tuple(float(v) for v in quat_from_matrix(m))  # type: ignore[return-value]


def _quat_of_rotation(m) -> Quat:
    m = np.asarray(m, dtype=float)
    if m.shape != (3, 3) or not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0.5:
        raise UsageError(f"a device frame needs a proper rotation matrix, got {m.tolist()}")
    return tuple(float(v) for v in quat_from_matrix(m))  # type: ignore[return-value]


# --- frame conversion ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DeviceFrame:
    """How a device's native frame and units map to ours (see the module docstring).

    world_from_device: (3, 3) rotation, the transmitter's axes in our world frame.
    origin_m: (3,) the transmitter's origin in our world frame, metres.
    receiver_from_sensor: (3, 3) rotation relabelling the receiver's axes into ours.
    unit: native position unit, one of "in", "cm", "mm", "m".
    """

    world_from_device: np.ndarray = field(default_factory=lambda: OURS_FROM_XFWD_YRIGHT_ZDOWN.copy())
    origin_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    receiver_from_sensor: np.ndarray = field(default_factory=lambda: OURS_FROM_XFWD_YRIGHT_ZDOWN.T.copy())
    unit: str = "in"

    def __post_init__(self) -> None:
        if self.unit not in METRES_PER_UNIT:
            raise UsageError(f"unknown position unit {self.unit!r}; expected one of {sorted(METRES_PER_UNIT)}")
        w = np.asarray(self.world_from_device, dtype=float)
        s = np.asarray(self.receiver_from_sensor, dtype=float)
        o = np.asarray(self.origin_m, dtype=float).reshape(3)
        object.__setattr__(self, "world_from_device", w)
        object.__setattr__(self, "receiver_from_sensor", s)
        object.__setattr__(self, "origin_m", o)
        qw, qs = _quat_of_rotation(w), _quat_of_rotation(s)
        object.__setattr__(self, "_qw", qw)
        object.__setattr__(self, "_qs", qs)
        # qw * q * qs is linear in q: its 4x4 matrix, row by row, so a record costs 16 products
        basis = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        columns = [qmul(qmul(qw, e), qs) for e in basis]
        object.__setattr__(self, "_qm", tuple(col[r] for r in range(4) for col in columns))
        k = METRES_PER_UNIT[self.unit]
        # metres_per_unit * world_from_device, row by row, then the origin: one flat tuple
        object.__setattr__(self, "_mo", tuple(float(v) * k for v in w.reshape(9)) + tuple(float(v) for v in o))

    def with_unit(self, unit: str) -> DeviceFrame:
        return replace(self, unit=unit)

    def position_m(self, p) -> np.ndarray:
        """(3,) our world position, metres, from a native position (device axes and unit)."""
        a, b, c, d, e, f, g, h, i, ox, oy, oz = self._mo  # type: ignore[attr-defined]
        x, y, z = p
        return np.array((a * x + b * y + c * z + ox, d * x + e * y + f * z + oy, g * x + h * y + i * z + oz))

    def orientation_wxyz(self, q: Quat) -> np.ndarray:
        """(4,) unit world_from_sensor (w, x, y, z) from device_from_receiver (w, x, y, z), normalised."""
        m00, m01, m02, m03, m10, m11, m12, m13, m20, m21, m22, m23, m30, m31, m32, m33 = self._qm  # type: ignore
        a, b, c, d = q
        w = m00 * a + m01 * b + m02 * c + m03 * d
        x = m10 * a + m11 * b + m12 * c + m13 * d
        y = m20 * a + m21 * b + m22 * c + m23 * d
        z = m30 * a + m31 * b + m32 * c + m33 * d
        n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
        if w < 0:
            n = -n
        return np.array((w / n, x / n, y / n, z / n))

    def native_position(self, position_m) -> tuple[float, float, float]:
        """Inverse of :meth:`position_m` (for emulators)."""
        v = (np.asarray(position_m, dtype=float) - self.origin_m) / METRES_PER_UNIT[self.unit]
        return tuple(float(c) for c in self.world_from_device.T @ v)  # type: ignore[return-value]

    def native_orientation(self, orientation_wxyz) -> Quat:
        """Inverse of :meth:`orientation_wxyz`: device_from_receiver (w, x, y, z) (for emulators)."""
        q = tuple(float(v) for v in orientation_wxyz)
        return qmul(qmul(qconj(self._qw), q), qconj(self._qs))  # type: ignore[attr-defined, arg-type]


def transmitter_frame(origin_m=(0.0, 0.0, 0.0), unit: str = "in", turned_deg: float = 0.0) -> DeviceFrame:
    """A Polhemus/Ascension transmitter standing upright (+Z down) at ``origin_m``, its +X along our
    +Z turned ``turned_deg`` about our +Y (heading). Receivers aligned with it read identity."""
    a = math.radians(turned_deg)
    c, s = math.cos(a), math.sin(a)
    yaw = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return DeviceFrame(yaw @ OURS_FROM_XFWD_YRIGHT_ZDOWN, np.asarray(origin_m, dtype=float),
                       OURS_FROM_XFWD_YRIGHT_ZDOWN.T.copy(), unit)


# --- the parsed record ---------------------------------------------------------------------------


@dataclass(slots=True, eq=False)
class Record:
    """One sensor reading as parsed, converted to our frame at the edge. Read-only by convention,
    not frozen: a frozen dataclass's ``__init__`` costs a quarter of a parse.

    station: the device's station / bird address / controller index (1-based for serial
    devices). t_s: host monotonic time of the arrival of the record's first byte.
    position_m: (3,) our world frame, metres. orientation_wxyz: (4,) unit world_from_sensor.
    native_position: as on the wire (device axes, device unit). native_orientation: as on the
    wire: quaternion (w, x, y, z), or (az, el, roll) degrees, or 9 direction cosines.
    status: the device's status/error byte, 0 when it said "OK" (a non-zero status is a warning:
    the record is still used, as VRPN does). buttons: stylus / button bits. device_time_s and
    frame_count: when the device sends them. raw: the record's bytes if the parser keeps them.
    valid: False when a filter flagged the reading.
    """

    station: int
    t_s: float
    position_m: np.ndarray
    orientation_wxyz: np.ndarray
    native_position: tuple[float, ...] = ()
    native_orientation: tuple[float, ...] = ()
    status: int = 0
    buttons: int = 0
    device_time_s: float | None = None
    frame_count: int | None = None
    raw: bytes | None = None
    valid: bool = True

    def to_sample(self, role: Role, sensor_id: int | None = None, grip: float | None = None) -> SensorSample:
        """The :class:`SensorSample` of this record; ``sensor_id`` defaults to the station."""
        return SensorSample(role, self.position_m, self.orientation_wxyz, self.t_s, self.valid, grip,
                            self.station if sensor_id is None else sensor_id)


def samples_from_records(records: Iterable[Record], roles: dict[int, Role]) -> list[SensorSample]:
    """Samples of the records whose station has a role (others are skipped); sensor_id = station."""
    return [r.to_sample(roles[r.station]) for r in records if r.station in roles]


# --- counters and the stream-parser skeleton -----------------------------------------------------


@dataclass(frozen=True)
class ParserCounters:
    """records: good records out. dropped_bytes: bytes skipped while hunting or resynchronising
    (never part of a good record). bad_records: complete candidates that failed validation."""

    records: int = 0
    dropped_bytes: int = 0
    bad_records: int = 0


NEED_MORE = -1
SKIP = -2  # drop ``k`` bytes: no record starts here
BAD = -3  # drop ``k`` bytes: a complete candidate failed validation (counted)


class StreamParser:
    """Resynchronising byte-stream parser; subclasses define where records may start and what one is.

    ``feed(data, t_arrival_s)`` returns the complete good records, in order. Each record is
    stamped with the arrival time of the chunk that held its first byte. A candidate that
    still needs bytes is abandoned early (one byte dropped) when a complete good record
    already lies inside its span, so a stray header before the last record of a burst does
    not hold that record back.
    """

    max_record_len: int = 1
    min_record_len: int = 1
    """The shortest record the parser accepts (subclasses set both from their config)."""

    def __init__(self, keep_raw: bool = False) -> None:
        self.keep_raw = keep_raw
        self.records = 0
        self.dropped_bytes = 0
        self.bad_records = 0
        self._buf = bytearray()
        self._base = 0  # absolute stream offset of _buf[0]
        self._chunks: deque[tuple[int, float]] = deque()

    @property
    def counters(self) -> ParserCounters:
        return ParserCounters(self.records, self.dropped_bytes, self.bad_records)

    @property
    def pending_bytes(self) -> int:
        """Bytes held for a record that is not complete yet."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect); counters are kept."""
        self._base += len(self._buf)
        self._buf.clear()
        self._chunks.clear()

    # subclass interface --------------------------------------------------------------------

    def _hunt(self, buf: bytearray, i: int) -> int:
        """Index of the next byte at or after i where a record could start (len(buf) if none)."""
        raise NotImplementedError

    def _at(self, buf: bytearray, i: int, t: float) -> tuple[int, Record | int | None]:
        """At a candidate start i: (length, Record), (NEED_MORE, None), (SKIP, k) or (BAD, k)."""
        raise NotImplementedError

    # the loop ------------------------------------------------------------------------------

    def _time_at(self, pos: int) -> float:
        chunks = self._chunks
        while len(chunks) > 1 and chunks[1][0] <= pos:
            chunks.popleft()
        return chunks[0][1]

    def _complete_record_inside(self, buf: bytearray, i: int) -> bool:
        n = len(buf)
        if n - (i + 1) < self.min_record_len:
            return False  # no room for one (the usual case: the tail of a read)
        j = self._hunt(buf, i + 1)
        while j < n:
            code, _ = self._at(buf, j, 0.0)
            if code > 0:
                return True
            j = self._hunt(buf, j + 1)
        return False

    def feed(self, data: bytes, t_arrival_s: float) -> list[Record]:
        """Parse ``data`` (which arrived at host monotonic time ``t_arrival_s``); never raises."""
        if not data:
            return []
        buf = self._buf
        self._chunks.append((self._base + len(buf), float(t_arrival_s)))
        buf += data
        out: list[Record] = []
        hunt, at, time_at, base, chunks = self._hunt, self._at, self._time_at, self._base, self._chunks
        n = len(buf)
        i = 0
        while i < n:
            j = hunt(buf, i)
            if j > i:
                self.dropped_bytes += j - i
                i = j
                if i >= n:
                    break
            code, value = at(buf, i, chunks[0][1] if len(chunks) == 1 else time_at(base + i))
            if code > 0:
                out.append(value)  # type: ignore[arg-type]
                self.records += 1
                i += code
            elif code == NEED_MORE:
                if self._complete_record_inside(buf, i):
                    self.dropped_bytes += 1
                    i += 1
                    continue
                break
            else:
                k = max(1, int(value))  # type: ignore[arg-type]
                if code == BAD:
                    self.bad_records += 1
                self.dropped_bytes += k
                i += k
        if i:
            del buf[:i]
            self._base += i
        if not buf:
            self._chunks.clear()
        return out


# --- startup steps -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """One step of a driver's startup (or reset) sequence; a transport executes it.

    In order: set RTS to ``rts`` if not None (best effort: a pty has no modem lines),
    discard pending input if ``flush_before``, write ``send``, read exactly ``reply_len`` bytes
    (waiting up to ``wait_s`` plus a margin) and check them with ``check``; otherwise pause
    ``wait_s`` seconds. ``flush_after`` discards input after the pause. ``note`` says why.
    """

    send: bytes = b""
    wait_s: float = 0.0
    reply_len: int = 0
    check: Callable[[bytes], bool] | None = None
    flush_before: bool = False
    flush_after: bool = False
    rts: bool | None = None
    note: str = ""


# --- the magnetic-tracker filter -----------------------------------------------------------------


@dataclass
class FilterCounters:
    flips: int = 0
    jumps: int = 0
    reacquired: int = 0


def _norm(v: np.ndarray) -> float:
    """np.linalg.norm of a 1-D vector (the same dot product and square root), without its overhead."""
    return math.sqrt(v.dot(v))


class MagneticFilter:
    """Hemisphere-flip correction and an impossible-jump flag for one sensor (pure, per sample).

    Magnetic fields are symmetric about the transmitter, so when a receiver crosses the
    hemisphere boundary its position comes back mirrored through the transmitter
    (``p -> -p`` about ``center_m``). Rule (VRPN's, for the Hydra): keep a sign per sensor;
    if the mirrored reading is closer to the last trusted position than the reading as
    corrected so far, toggle the sign. With ``side`` (a world direction the sensors are
    always on, seen from the transmitter, e.g. down for an overhead transmitter) the sign is
    instead chosen absolutely: the reading is mirrored whenever it lies on the wrong side.

    After correction, a reading further from the last trusted one than
    ``max_speed_m_s * dt + slack_m`` is flagged (``trusted`` False) and does not move the
    reference. ``reacquire`` consecutive flagged readings that agree with each other (each
    within the same bound of the previous one) are accepted as the sensor's new place.
    ``min_dt_s`` floors dt (the sensor's record period): records that reach the host in one
    burst carry the same arrival time, which would otherwise leave only ``slack_m``.
    """

    def __init__(self, center_m=(0.0, 0.0, 0.0), *, max_speed_m_s: float = 15.0, slack_m: float = 0.05,
                 side=None, reacquire: int = 3, min_dt_s: float = 0.0) -> None:
        self.center = np.asarray(center_m, dtype=float).reshape(3)
        self.max_speed_m_s = float(max_speed_m_s)
        self.slack_m = float(slack_m)
        self.side = None if side is None else np.asarray(side, dtype=float).reshape(3)
        self.reacquire = int(reacquire)
        self.min_dt_s = float(min_dt_s)
        self.sign = 1.0
        self.counters = FilterCounters()
        self._last: np.ndarray | None = None  # last trusted position relative to the center
        self._last_t = 0.0
        self._pending: list[tuple[float, np.ndarray]] = []

    def _bound(self, dt: float) -> float:
        return self.max_speed_m_s * max(dt, self.min_dt_s) + self.slack_m

    def apply(self, t_s: float, position_m) -> tuple[np.ndarray, bool]:
        """(corrected position (3,) m, trusted) for one reading at time t_s."""
        rel = np.asarray(position_m, dtype=float) - self.center
        if self.side is not None:
            sign = -1.0 if float(rel @ self.side) < 0.0 else 1.0
            if sign != self.sign:
                self.counters.flips += 1
                self.sign = sign
        elif self._last is not None:
            a = self.sign * rel
            if _norm(-a - self._last) < _norm(a - self._last):
                self.sign = -self.sign
                self.counters.flips += 1
        p = self.sign * rel
        if self._last is None:
            self._last, self._last_t = p, t_s
            return p + self.center, True
        if _norm(p - self._last) <= self._bound(t_s - self._last_t):
            self._last, self._last_t = p, t_s
            self._pending.clear()
            return p + self.center, True
        self.counters.jumps += 1
        if self._pending and _norm(p - self._pending[-1][1]) > self._bound(t_s - self._pending[-1][0]):
            self._pending.clear()
        self._pending.append((t_s, p))
        if len(self._pending) >= self.reacquire:
            self._last, self._last_t = p, t_s
            self._pending.clear()
            self.counters.reacquired += 1
            return p + self.center, True
        return p + self.center, False


class SampleFilter:
    """:class:`MagneticFilter` per sensor_id over :class:`SensorSample` (or :class:`Record`, by station).

    Returns the sample with the corrected position, and ``valid`` False when flagged.
    Invalid input samples pass through untouched.
    """

    def __init__(self, **filter_kwargs) -> None:
        self._kwargs = filter_kwargs
        self.filters: dict[int, MagneticFilter] = {}

    def __call__(self, sample):
        if not sample.valid:
            return sample
        key = sample.station if isinstance(sample, Record) else sample.sensor_id
        f = self.filters.get(key)
        if f is None:
            f = self.filters[key] = MagneticFilter(**self._kwargs)
        p, ok = f.apply(sample.t_s, sample.position_m)
        if type(sample) is SensorSample:  # the daemon's case: cheaper than dataclasses.replace
            return SensorSample(sample.role, p, sample.orientation_wxyz, sample.t_s, ok, sample.grip,
                                sample.sensor_id)
        return replace(sample, position_m=p, valid=ok)

    def apply_all(self, samples: Iterable) -> list:
        return [self(s) for s in samples]
