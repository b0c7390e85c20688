"""Polhemus LIBERTY / PATRIOT (and LATUS) binary mode (``F1``): frames, parser, startup.

Wire format (shared/docs/trackers.md section 2; as implemented: docs/devices.md): each
station's record is an 8-byte header, ``preamble`` (2 ASCII bytes: ``LY`` Liberty, ``PA``
Patriot, ``LU`` Latus), station (binary 1..16), initiating command (``'C'`` continuous,
``'P'`` single), error code (0 or 0x20 = none), reserved, uint16 LE payload size; then the
items of the station's ``O`` list: 0 space, 1 CR LF, 2/3 position (3 x float32), 4/5 Euler
(az, el, roll deg, 3 x float32), 7 quaternion (w, x, y, z, 4 x float32), 8 timestamp
(uint32 ms), 9 frame count (uint32), 10 stylus (uint32), 11 distortion (int32); little-endian.

Native frame: assumed the FASTRAK's (+X forward, +Y right, +Z down); inches (``U0``) or
cm (``U1``). Rate: Liberty 240 Hz, Patriot 60 Hz (unverified), every sensor each frame.

Resync: hunt the preamble; the station must be enabled, the command byte 'C' or 'P'
(either case), the error byte a known code, the size field equal to that station's payload
length; then the terminator, finite floats, |q| = 1 +- 0.01 and |position| <= 400 cm. On
failure drop one byte. Frames with other command bytes (e.g. the ``^U`` station-state reply)
are dropped byte by byte like any garbage.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field

from ..errors import UsageError
from .common import (
    BAD,
    NEED_MORE,
    SKIP,
    DeviceFrame,
    Record,
    Step,
    StreamParser,
    azelroll_deg_from_quat_wxyz,
    quat_wxyz_from_azelroll_deg,
    transmitter_frame,
)

PREAMBLES = {"liberty": b"LY", "patriot": b"PA", "latus": b"LU"}
RATE_HZ = {"liberty": 240.0, "patriot": 60.0, "latus": 240.0}
"""Frames per second (every enabled sensor each frame). Patriot: unverified; Latus: not in the reference (Liberty's)."""
HEADER_LEN = 8
STATION_STATE_CMD = 0x15  # ^U

# item -> (kind, bytes, struct code)
ITEMS: dict[int, tuple[str, int, str]] = {
    0: ("space", 1, "c"),
    1: ("crlf", 2, "2s"),
    2: ("pos", 12, "3f"),
    3: ("pos", 12, "3f"),
    4: ("euler", 12, "3f"),
    5: ("euler", 12, "3f"),
    7: ("quat", 16, "4f"),
    8: ("time", 4, "I"),
    9: ("frame", 4, "I"),
    10: ("stylus", 4, "I"),
    11: ("distortion", 4, "i"),
}
_DATA_CMDS = frozenset(b"CPcp")
_ERRORS_OK = frozenset([0x00, 0x20, *range(1, 37), *b"abcdefgABCDEFGuI"])
MAX_POSITION_CM = 400.0
_UNIT_PER_CM = {"in": 1 / 2.54, "cm": 1.0}


def check_items(items) -> tuple[int, ...]:
    items = tuple(int(i) for i in items)
    unknown = [i for i in items if i not in ITEMS]
    if unknown:
        raise UsageError(f"Liberty output items {unknown} are not supported; supported: {sorted(ITEMS)}")
    kinds = [ITEMS[i][0] for i in items]
    if len(set(kinds)) != len(kinds):
        raise UsageError(f"Liberty output list {items} repeats a kind of item")
    if "pos" not in kinds or not ({"quat", "euler"} & set(kinds)):
        raise UsageError(f"Liberty output list {items} needs a position (2) and an orientation (7 or 4)")
    return items


def payload_length(items) -> int:
    return sum(ITEMS[i][1] for i in items)


@dataclass(frozen=True)
class LibertyConfig:
    """How the driver sets the tracker up, and therefore what the parser expects.

    model: "liberty", "patriot" or "latus" (the preamble). stations: enabled sensors (1..16).
    items: the output list (``O*``); station_items: per-station overrides. unit: "in" or "cm".
    hemisphere: the ``H*`` vector, None to leave it.
    """

    model: str = "liberty"
    stations: tuple[int, ...] = (1, 2, 3, 4)
    items: tuple[int, ...] = (2, 7, 8, 9, 0)
    station_items: Mapping[int, tuple[int, ...]] = field(default_factory=dict)
    unit: str = "in"
    hemisphere: tuple[float, float, float] | None = (0.0, 0.0, 1.0)
    filters: tuple[str, str] | None = None  # e.g. ("X0.2,0.2,0.8,0.8", "Y0.2,0.2,0.8,0.8")
    continuous: bool = True
    frame: DeviceFrame = field(default_factory=transmitter_frame)

    def __post_init__(self) -> None:
        if self.model not in PREAMBLES:
            raise UsageError(f"Liberty model must be one of {sorted(PREAMBLES)}, got {self.model!r}")
        if self.unit not in _UNIT_PER_CM:
            raise UsageError(f"Liberty unit must be 'in' or 'cm', not {self.unit!r}")
        if not self.stations or any(not 1 <= s <= 16 for s in self.stations):
            raise UsageError(f"Liberty stations must be in 1..16, got {self.stations}")
        for s in self.stations:
            check_items(self.items_of(s))

    @property
    def preamble(self) -> bytes:
        return PREAMBLES[self.model]

    @property
    def rate_hz(self) -> float:
        return RATE_HZ[self.model]

    def items_of(self, station: int) -> tuple[int, ...]:
        return tuple(self.station_items.get(station, self.items))


def encode_record(station: int, items, position, orientation_wxyz, *, preamble: bytes = b"LY", command: int = 0x43,
                  error: int = 0, timestamp_ms: int = 0, frame: int = 0, stylus: int = 0,
                  distortion: int = 0) -> bytes:
    """One binary record. position: native (device axes and unit); orientation_wxyz: native
    device_from_receiver (Euler items are computed from it)."""
    body = bytearray()
    for item in items:
        kind, _, code = ITEMS[item]
        if kind == "space":
            body += b" "
        elif kind == "crlf":
            body += b"\r\n"
        elif kind == "pos":
            body += struct.pack("<3f", *(float(v) for v in position))
        elif kind == "euler":
            body += struct.pack("<3f", *azelroll_deg_from_quat_wxyz(orientation_wxyz))
        elif kind == "quat":
            body += struct.pack("<4f", *(float(v) for v in orientation_wxyz))
        else:
            value = {"time": timestamp_ms, "frame": frame, "stylus": stylus, "distortion": distortion}[kind]
            body += struct.pack("<" + code, int(value) & 0xFFFFFFFF if code == "I" else int(value))
    return preamble + struct.pack("<BBBBH", station, command, error, 0, len(body)) + bytes(body)


def encode_station_state(detected: int, active: int, *, preamble: bytes = b"LY") -> bytes:
    """The binary reply to ``^U0``: header (command 0x15, size 4), uint16 detected bitmap, uint16 active."""
    return preamble + struct.pack("<BBBBHHH", 0, STATION_STATE_CMD, 0, 0, 4, detected & 0xFFFF, active & 0xFFFF)


def parse_station_state(reply: bytes, preamble: bytes = b"LY") -> tuple[int, int] | None:
    """(detected, active) bitmaps (bit n-1 = station n) from a ``^U0`` reply, or None."""
    if len(reply) != 12 or reply[:2] != preamble or reply[3] != STATION_STATE_CMD:
        return None
    size, detected, active = struct.unpack_from("<HHH", reply, 6)
    if size != 4:
        return None
    return detected, active


class _Layout:
    """One station's output list: its struct and where each item's values sit in the unpacked tuple."""

    def __init__(self, items: tuple[int, ...]) -> None:
        self.items = items
        self.size = payload_length(items)
        self.length = HEADER_LEN + self.size
        self.struct = struct.Struct("<" + "".join(ITEMS[i][2] for i in items))
        where: dict[str, int | slice] = {}
        k = 0
        for i in items:
            kind = ITEMS[i][0]
            n = {"pos": 3, "euler": 3, "quat": 4}.get(kind, 1)
            where[kind] = slice(k, k + n) if n > 1 else k
            k += n
        self.text = [(where[kind], want) for kind, want in (("space", b" "), ("crlf", b"\r\n")) if kind in where]
        self.floats = [where[kind] for kind in ("pos", "quat", "euler") if kind in where]
        self.pos, self.quat, self.euler = where["pos"], where.get("quat"), where.get("euler")
        self.time, self.frame, self.stylus = where.get("time"), where.get("frame"), where.get("stylus")


class LibertyParser(StreamParser):
    """LIBERTY / PATRIOT binary records -> :class:`Record` (station = sensor number)."""

    def __init__(self, config: LibertyConfig | None = None, keep_raw: bool = False) -> None:
        super().__init__(keep_raw)
        self.config = config = config or LibertyConfig()
        self.frame = config.frame.with_unit(config.unit)
        self._pre = config.preamble
        self._layouts = {s: _Layout(config.items_of(s)) for s in config.stations}
        self.max_record_len = max(lay.length for lay in self._layouts.values())
        self.min_record_len = min(lay.length for lay in self._layouts.values())
        self._pos_limit = MAX_POSITION_CM * _UNIT_PER_CM[config.unit]

    def _hunt(self, buf: bytearray, i: int) -> int:
        j = buf.find(self._pre, i)
        if j >= 0:
            return j
        n = len(buf)
        return n - 1 if n > i and buf[n - 1] == self._pre[0] else n

    def _at(self, buf: bytearray, i: int, t: float):
        n = len(buf) - i
        if n < HEADER_LEN:
            # reject early what can already be rejected
            if n >= 2 and buf[i + 1] != self._pre[1]:
                return SKIP, 1
            if n >= 3 and buf[i + 2] not in self._layouts:
                return SKIP, 1
            if n >= 4 and buf[i + 3] not in _DATA_CMDS:
                return SKIP, 1
            return NEED_MORE, None
        if buf[i + 1] != self._pre[1]:
            return SKIP, 1
        lay = self._layouts.get(buf[i + 2])
        if lay is None or buf[i + 3] not in _DATA_CMDS or buf[i + 4] not in _ERRORS_OK:
            return SKIP, 1
        if buf[i + 6] | buf[i + 7] << 8 != lay.size:
            return SKIP, 1
        if n < lay.length:
            return NEED_MORE, None
        rec = self._decode(buf, i, lay, t)
        if rec is None:
            return BAD, 1
        return lay.length, rec

    def _decode(self, buf: bytearray, i: int, lay: _Layout, t: float) -> Record | None:
        v = lay.struct.unpack_from(buf, i + HEADER_LEN)
        for k, want in lay.text:
            if v[k] != want:
                return None
        for k in lay.floats:
            if not math.isfinite(sum(v[k])):  # float32 sums cannot overflow: inf or nan means one was
                return None
        pos = v[lay.pos]
        lim = self._pos_limit
        if not (-lim <= pos[0] <= lim and -lim <= pos[1] <= lim and -lim <= pos[2] <= lim):
            return None
        if lay.quat is not None:
            native = native_q = v[lay.quat]
            w, x, y, z = native_q
            if abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) > 0.01:
                return None
        else:
            native = az, el, roll = v[lay.euler]
            if not (abs(az) <= 180.5 and abs(el) <= 90.5 and abs(roll) <= 180.5):
                return None
            native_q = quat_wxyz_from_azelroll_deg(az, el, roll)
        err = buf[i + 4]
        frame = self.frame
        return Record(buf[i + 2], t, frame.position_m(pos), frame.orientation_wxyz(native_q), pos, native,
                      0 if err in (0, 0x20) else err, 0 if lay.stylus is None else v[lay.stylus],
                      None if lay.time is None else v[lay.time] / 1000.0,
                      None if lay.frame is None else v[lay.frame],
                      bytes(buf[i:i + lay.length]) if self.keep_raw else None)


# --- startup ------------------------------------------------------------------------------------


def _num(v: float) -> str:
    return f"{v:g}"


def is_whoami(reply: bytes) -> bool:
    """VRPN only checks that the WhoAmI text starts with '0'."""
    return reply[:1] == b"0"


def startup_steps(config: LibertyConfig | None = None, attempt: int = 1, whoami_len: int = 195) -> list[Step]:
    """Section 2.3: stop (CR, ``F0``, CR, ``P``; on retries ``^Y`` and a 20 s wait), WhoAmI,
    output lists, filters, units, binary, active-sensor check, hemisphere, ``Q0``, continuous.

    Differs from VRPN's order in one way: ``^U0`` (its binary reply) and ``Q0`` come before
    ``C`` so that no reply is interleaved with the stream."""
    cfg = config or LibertyConfig()
    steps = [Step(b"\r", 0.1), Step(b"F0\r", 0.1, note="ASCII"), Step(b"\r", 0.1),
             Step(b"P", 0.5, flush_after=True, note="polled (P also stops continuous output)")]
    if attempt >= 2:
        steps = [Step(b"\x19\r", 20.0, flush_after=True, note="^Y re-initialise")] + steps
    steps.append(Step(b"\x16\r", 1.0, reply_len=whoami_len, check=is_whoami, flush_before=True,
                      note="^V WhoAmI: ASCII text starting with '0'"))
    same = all(cfg.items_of(s) == cfg.items for s in cfg.stations)
    if same:
        steps.append(Step(("O*," + ",".join(map(str, cfg.items)) + "\r").encode(), 0.05, note="output list"))
    else:
        for s in cfg.stations:
            steps.append(Step((f"O{s}," + ",".join(map(str, cfg.items_of(s))) + "\r").encode(), 0.05))
    if cfg.filters:
        for f in cfg.filters:
            steps.append(Step(f"{f}\r".encode(), 0.1, note="filter"))
    steps.append(Step(b"U0\r" if cfg.unit == "in" else b"U1\r", 0.05, note="units"))
    steps.append(Step(b"F1\r", 0.05, note="binary output"))
    mask = sum(1 << (s - 1) for s in cfg.stations)
    pre = cfg.preamble

    def _active(reply: bytes) -> bool:
        got = parse_station_state(reply, pre)
        return got is not None and got[1] & mask == mask

    steps.append(Step(b"\x150\r", 0.5, reply_len=12, check=_active, flush_before=True,
                      note="^U0 active sensors: every configured one must be active"))
    if cfg.hemisphere is not None:
        x, y, z = cfg.hemisphere
        steps.append(Step(f"H*,{_num(x)},{_num(y)},{_num(z)}\r".encode(), 0.05, note="hemisphere"))
    steps.append(Step(b"Q0\r", 0.05, note="VRPN: reset the clock / counters (semantics unverified)"))
    if cfg.continuous:
        steps.append(Step(b"C\r", 0.0, note="continuous output"))
    return steps


POLL = b"P"
