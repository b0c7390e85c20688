"""Polhemus FASTRAK (and InterSense IS-900/IS-300 in Fastrak mode): records, parser, startup.

Wire format (shared/docs/trackers.md section 1; as implemented: docs/devices.md):
a data record is ``'0'``, the station char (``'1'``..``'4'``; hex up to ``'C'`` for IS-900),
a status char (space = OK, a letter = a warning; the record is still used), then the items
of that station's output list (``O`` command) in order. ASCII mode (``F``) writes fixed-width
fields (``Sxxx.xx`` / ``Sx.xxxx``, 7 chars; extended items 13 chars); binary mode (``f``)
writes each number as a little-endian IEEE-754 float32. Items 0 (space), 1 (CR LF) and 16
(stylus ``'0'``/``'1'``) stay ASCII in both modes.

Native frame: transmitter axes, +X forward, +Y right, +Z down; inches (``U``) or cm (``u``);
Euler (az, el, roll) degrees with R = Rz(az) Ry(el) Rx(roll); quaternion item 11 is
(w, x, y, z) of device_from_receiver. :class:`~.common.DeviceFrame` converts to ours.

Resync (section 1.9): hunt ``'0'``; the next byte must be an enabled station, the next a
space or a letter; take that station's record length; validate the terminator (CR LF or
space: the list must end with item 1 or 0), the number fields (finite, |q| = 1 +- 0.01,
|position| <= 400 cm, angles in range); on failure drop one byte and hunt again.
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
    quat_wxyz_from_columns,
    transmitter_frame,
)

SYSTEM_RATE_HZ = 120.0
"""One record per system cycle (8.33 ms); with N stations each station gets 120/N Hz."""

STATUS_RECORD_LEN = 55

# item -> (kind, ASCII length, binary length)
ITEMS: dict[int, tuple[str, int, int]] = {
    0: ("space", 1, 1),
    1: ("crlf", 2, 2),
    2: ("pos", 21, 12),
    4: ("euler", 21, 12),
    5: ("cosx", 21, 12),
    6: ("cosy", 21, 12),
    7: ("cosz", 21, 12),
    11: ("quat", 28, 16),
    16: ("stylus", 1, 1),
    52: ("pos", 39, 12),
    54: ("euler", 39, 12),
    55: ("cosx", 39, 12),
    56: ("cosy", 39, 12),
    57: ("cosz", 39, 12),
    61: ("quat", 52, 16),
}
EXTENDED = {52, 54, 55, 56, 57, 61}
_N_VALUES = {"pos": 3, "euler": 3, "cosx": 3, "cosy": 3, "cosz": 3, "quat": 4}
_BIN_CODE = {"space": "c", "crlf": "2s", "stylus": "c", "pos": "3f", "euler": "3f",
             "cosx": "3f", "cosy": "3f", "cosz": "3f", "quat": "4f"}
MAX_POSITION_CM = 400.0
_UNIT_PER_CM = {"in": 1 / 2.54, "cm": 1.0}
_STATUS_OK = frozenset(b" ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz")


def station_char(station: int) -> int:
    """The station's byte in a record header: ASCII '1'..'9', then 'A'..'C' (IS-900)."""
    return ord(format(station, "X"))


def record_length(items, binary: bool) -> int:
    """3 header bytes plus the items' sizes."""
    return 3 + sum(ITEMS[i][2 if binary else 1] for i in items)


def check_items(items) -> tuple[int, ...]:
    """The output list as a tuple; raises UsageError unless it is one we can parse."""
    items = tuple(int(i) for i in items)
    unknown = [i for i in items if i not in ITEMS]
    if unknown:
        raise UsageError(f"FASTRAK output items {unknown} are not supported; supported: {sorted(ITEMS)}")
    kinds = [ITEMS[i][0] for i in items]
    if len(set(kinds)) != len(kinds):
        raise UsageError(f"FASTRAK output list {items} repeats a kind of item")
    if not items or items[-1] not in (0, 1):
        raise UsageError(f"FASTRAK output list {items} must end with item 1 (CR LF) or 0 (space): "
                         "a record needs a terminator to resynchronise on")
    if "pos" not in kinds:
        raise UsageError(f"FASTRAK output list {items} has no position item (2 or 52)")
    if not ("quat" in kinds or "euler" in kinds or {"cosx", "cosy", "cosz"} <= set(kinds)):
        raise UsageError(f"FASTRAK output list {items} has no orientation item (11, 61, 4, 54 or 5+6+7)")
    if len(items) > 32 or record_length(items, False) - 3 > 254:
        raise UsageError(f"FASTRAK output list {items} is longer than the device allows")
    return items


@dataclass(frozen=True)
class FastrakConfig:
    """How the driver sets the FASTRAK up, and therefore what the parser expects.

    stations: enabled stations (1..4). items: the output list for every station,
    station_items: per-station overrides. binary: ``f`` (True) or ``F``. unit: "in" (``U``)
    or "cm" (``u``). hemisphere: the ``H`` vector sent per station, None to leave it.
    frame: where the transmitter is (its unit is replaced by ``unit``).
    """

    stations: tuple[int, ...] = (1, 2, 3, 4)
    items: tuple[int, ...] = (2, 11, 1)
    station_items: Mapping[int, tuple[int, ...]] = field(default_factory=dict)
    binary: bool = True
    unit: str = "in"
    hemisphere: tuple[float, float, float] | None = (0.0, 0.0, 1.0)
    continuous: bool = True
    filters: tuple[str, str] | None = None  # e.g. ("x0.2,0.2,0.8,0.8", "v0.2,0.2,0.8,0.8")
    set_active_stations: bool = True
    frame: DeviceFrame = field(default_factory=transmitter_frame)

    def __post_init__(self) -> None:
        if self.unit not in _UNIT_PER_CM:
            raise UsageError(f"FASTRAK unit must be 'in' or 'cm', not {self.unit!r}")
        if not self.stations or any(not 1 <= s <= 12 for s in self.stations):
            raise UsageError(f"FASTRAK stations must be in 1..4 (IS-900: ..12), got {self.stations}")
        for s in self.stations:
            check_items(self.items_of(s))

    def items_of(self, station: int) -> tuple[int, ...]:
        return tuple(self.station_items.get(station, self.items))


# --- encoding (emulator, tests) -------------------------------------------------------------


def _ascii(v: float, kind: str, extended: bool) -> bytes:
    if extended:
        v = max(-9.99999e98, min(9.99999e98, v))
        return f"{v: .5E} ".encode()
    if kind in ("pos", "euler"):
        return f"{max(-999.99, min(999.99, v)):7.2f}".encode()
    return f"{max(-9.9999, min(9.9999, v)):7.4f}".encode()


def encode_record(station: int, items, position, orientation_wxyz, *, binary: bool, status: bytes = b" ",
                  stylus: int = 0) -> bytes:
    """One data record. position: native (x, y, z) in the device unit; orientation_wxyz:
    device_from_receiver; the Euler and direction-cosine items are computed from it."""
    out = bytearray(b"0")
    out.append(station_char(station))
    out += status[:1]
    q = tuple(float(v) for v in orientation_wxyz)
    for item in items:
        kind = ITEMS[item][0]
        if kind == "space":
            out += b" "
            continue
        if kind == "crlf":
            out += b"\r\n"
            continue
        if kind == "stylus":
            out += b"1" if stylus else b"0"
            continue
        if kind == "pos":
            values = tuple(float(v) for v in position)
        elif kind == "quat":
            values = q
        elif kind == "euler":
            values = azelroll_deg_from_quat_wxyz(q)
        else:
            w, x, y, z = q
            col = {"cosx": (1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)),
                   "cosy": (2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)),
                   "cosz": (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))}
            values = col[kind]
        if binary:
            out += struct.pack(f"<{len(values)}f", *values)
        else:
            for v in values:
                out += _ascii(v, kind, item in EXTENDED)
    return bytes(out)


# --- parsing ---------------------------------------------------------------------------------


_NUMBER_CHARS = b"0123456789+-.eE "


class _Layout:
    """Where each item of one station's list sits in its record: ``text`` (where, expected) for
    the space and CR LF items, ``stylus``, and per numeric kind where its values are (binary:
    a slice of the unpacked tuple; ASCII: the (start, end) of each fixed-width field)."""

    def __init__(self, items: tuple[int, ...], binary: bool) -> None:
        self.items = items
        self.binary = binary
        self.length = record_length(items, binary)
        self.struct = struct.Struct("<" + "".join(_BIN_CODE[ITEMS[i][0]] for i in items))
        self.text: list[tuple[int | slice, bytes]] = []
        self.stylus: int | slice | None = None
        self.numbers: dict[str, slice | list[tuple[int, int]]] = {}
        self.number_spans: list[tuple[int, int]] = []  # ASCII: the numeric fields' bytes, for one charset check
        off, k = 3, 0  # byte offset (ASCII), index into the unpacked tuple (binary)
        for i in items:
            kind, alen, blen = ITEMS[i]
            size = blen if binary else alen
            n = _N_VALUES.get(kind, 1)
            if kind in _N_VALUES:
                width = size // n
                self.numbers[kind] = (slice(k, k + n) if binary
                                      else [(off + c * width, off + (c + 1) * width) for c in range(n)])
                if not binary:
                    self.number_spans.append((off, off + size))
            else:
                at = k if binary else slice(off, off + size)
                if kind == "stylus":
                    self.stylus = at
                else:
                    self.text.append((at, b" " if kind == "space" else b"\r\n"))
            off += size
            k += n


class FastrakParser(StreamParser):
    """FASTRAK data records (ASCII or binary, as configured) -> :class:`Record`."""

    def __init__(self, config: FastrakConfig | None = None, keep_raw: bool = False) -> None:
        super().__init__(keep_raw)
        self.config = config = config or FastrakConfig()
        self.frame = config.frame.with_unit(config.unit)
        self._layouts = {station_char(s): (s, _Layout(config.items_of(s), config.binary)) for s in config.stations}
        self.max_record_len = max(lay.length for _, lay in self._layouts.values())
        self.min_record_len = min(lay.length for _, lay in self._layouts.values())
        self._pos_limit = MAX_POSITION_CM * _UNIT_PER_CM[config.unit]

    def _hunt(self, buf: bytearray, i: int) -> int:
        j = buf.find(b"0", i)
        return len(buf) if j < 0 else j

    def _at(self, buf: bytearray, i: int, t: float):
        n = len(buf) - i
        if n < 2:
            return NEED_MORE, None
        entry = self._layouts.get(buf[i + 1])
        if entry is None:
            return SKIP, 1
        if n < 3:
            return NEED_MORE, None
        status = buf[i + 2]
        if status not in _STATUS_OK:
            return SKIP, 1
        station, lay = entry
        if n < lay.length:
            return NEED_MORE, None
        rec = self._decode(buf, i, station, lay, status, t)
        if rec is None:
            return BAD, 1
        return lay.length, rec

    def _decode(self, buf: bytearray, i: int, station: int, lay: _Layout, status: int,
                t: float) -> Record | None:
        got = _binary_values(buf, i, lay) if lay.binary else _ascii_values(buf, i, lay)
        if got is None:
            return None
        values, stylus = got
        pos = values["pos"]
        lim = self._pos_limit
        if not (-lim <= pos[0] <= lim and -lim <= pos[1] <= lim and -lim <= pos[2] <= lim):
            return None
        if "quat" in values:
            q = values["quat"]
            norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            if abs(norm - 1.0) > 0.01:
                return None
            native_q = q
        elif "euler" in values:
            az, el, roll = q = values["euler"]
            if not (abs(az) <= 180.5 and abs(el) <= 90.5 and abs(roll) <= 180.5):
                return None
            native_q = quat_wxyz_from_azelroll_deg(az, el, roll)
        else:
            cols = (values["cosx"], values["cosy"], values["cosz"])
            for col in cols:
                if abs(math.sqrt(sum(c * c for c in col)) - 1.0) > 0.02:
                    return None
            q = cols[0] + cols[1] + cols[2]
            native_q = quat_wxyz_from_columns(*cols)
        frame = self.frame
        return Record(station, t, frame.position_m(pos), frame.orientation_wxyz(native_q), pos, q,
                      0 if status == 0x20 else status, stylus,
                      raw=bytes(buf[i:i + lay.length]) if self.keep_raw else None)


def _stylus_if_text_ok(parts, lay: _Layout) -> int | None:
    """The stylus bit (0 when it is not listed) if the space and CR LF items hold what they must and
    the stylus is '0' or '1', else None. ``parts``: the unpacked tuple (binary) or the record's bytes
    (ASCII); either gives the items' bytes at ``lay``'s places."""
    for at, want in lay.text:
        if parts[at] != want:
            return None
    if lay.stylus is None:
        return 0
    b = parts[lay.stylus]
    return 1 if b == b"1" else 0 if b == b"0" else None


def _binary_values(buf: bytearray, i: int, lay: _Layout):
    """({kind: floats}, stylus) of a binary record; None unless its text items and floats are good."""
    v = lay.struct.unpack_from(buf, i + 3)
    stylus = _stylus_if_text_ok(v, lay)
    if stylus is None:
        return None
    values = {kind: v[at] for kind, at in lay.numbers.items()}
    for vals in values.values():
        if not math.isfinite(sum(vals)):  # float32 sums cannot overflow: inf or nan means one was
            return None
    return values, stylus


def _ascii_values(buf: bytearray, i: int, lay: _Layout):
    """({kind: floats}, stylus) of an ASCII record; None unless every field is good. A number is its
    field with the blanks removed (leading digits may be blank): a sign or none, digits with at most
    one point (at least one digit), an exponent (E, sign, digits) or none. float() reads exactly that
    once the charset check has kept out what else it takes (inf, nan, underscores, other whitespace)."""
    raw = bytes(buf[i:i + lay.length])
    stylus = _stylus_if_text_ok(raw, lay)
    if stylus is None:
        return None
    for a, b in lay.number_spans:
        if raw[a:b].translate(None, _NUMBER_CHARS):
            return None
    values = {}
    try:
        for kind, fields in lay.numbers.items():
            values[kind] = tuple([float(raw[a:b].replace(b" ", b"")) for a, b in fields])
    except ValueError:
        return None
    return values, stylus


# --- status record (`S`) ----------------------------------------------------------------------


def status_flags(*, binary: bool, cm: bool, continuous: bool, compensation: bool = False) -> int:
    """System flags of the ``S`` record: bit 0 binary, 1 cm, 2 compensation, 3 continuous, 4..9 set."""
    return 0x3F0 | int(binary) | int(cm) << 1 | int(compensation) << 2 | int(continuous) << 3


def encode_status_record(*, station: int = 1, flags: int = 0x3F0, stations_fitted: int = 0xF,
                         firmware: str = "  4.00", system_id: str = "avatar-server FASTRAK emulator") -> bytes:
    """The 55-byte ``S`` reply: '2', station, 'S', 3 hex flag chars, 3-char BIT error (blank = none),
    blank, 'F3', 1-char receiver map (hex), 2 blanks, 6-char firmware, 32-char system id, CR LF."""
    rec = (b"2" + bytes([station_char(station)]) + b"S" + f"{flags & 0xFFF:03X}".encode() + b"   " + b" "
           + b"F3" + f"{stations_fitted & 0xF:X}".encode() + b"  " + firmware.encode()[:6].rjust(6)
           + system_id.encode()[:32].ljust(32) + b"\r\n")
    assert len(rec) == STATUS_RECORD_LEN
    return rec


def parse_status_record(data: bytes) -> dict | None:
    """The fields of an ``S`` reply, or None if it is not one (length 55, '2' ... 'S' ... LF)."""
    if len(data) != STATUS_RECORD_LEN or data[0:1] != b"2" or data[2:3] != b"S" or data[-2:] != b"\r\n":
        return None
    try:
        flags = int(data[3:6], 16)
    except ValueError:
        return None
    return {"station": chr(data[1]), "flags": flags, "binary": bool(flags & 1), "cm": bool(flags & 2),
            "continuous": bool(flags & 8), "bit_error": data[6:9].decode("latin-1"),
            "id": data[10:12].decode("latin-1"), "firmware": data[15:21].decode("latin-1").strip(),
            "system_id": data[21:53].decode("latin-1").rstrip()}


def is_status_record(data: bytes) -> bool:
    return parse_status_record(data) is not None


# --- startup ----------------------------------------------------------------------------------


def _num(v: float) -> str:
    return f"{v:g}"


def reset_steps(attempt: int = 1) -> list[Step]:
    """The escalating stop/reset of section 1.10 step 2: attempt 1 sends ``c``; from attempt 2 a CR
    first, 3+ ``^Y`` (then a 20 s wait), 5+ ``t``, 6+ ``Y``, in the byte order CR, Y, t, ^Y, c,
    each followed by a 2 s pause. Then the input is flushed."""
    steps = []
    if attempt >= 2:
        steps.append(Step(b"\r", 2.0, note="abort a half-typed command"))
    if attempt >= 6:
        steps.append(Step(b"Y", 2.0, note="VRPN escalation (attempt 6+)"))
    if attempt >= 5:
        steps.append(Step(b"t", 2.0, note="VRPN escalation (attempt 5+)"))
    if attempt >= 3:
        steps.append(Step(b"\x19", 20.0, note="^Y re-initialise; silent for seconds"))
    steps.append(Step(b"c", 2.0, flush_after=True, note="stop continuous output, then flush"))
    return steps


def startup_steps(config: FastrakConfig | None = None, attempt: int = 1) -> list[Step]:
    """Section 1.10: stop, check the ``S`` record, station on/off, output lists, hemisphere,
    filters, units, binary/ASCII, continuous."""
    config = config or FastrakConfig()
    steps = reset_steps(attempt)
    steps.append(Step(b"S", 1.0, reply_len=STATUS_RECORD_LEN, check=is_status_record, flush_before=True,
                      note="status record: 55 bytes, '2' first, LF last"))
    if config.set_active_stations:
        for n in range(1, 5):
            on = 1 if n in config.stations else 0
            steps.append(Step(f"l{n},{on}\r".encode(), 0.05, note="station on/off"))
    for n in config.stations:
        items = ",".join(str(i) for i in config.items_of(n))
        steps.append(Step(f"O{n},{items}\r".encode(), 0.05, note="output list"))
    if config.hemisphere is not None:
        x, y, z = config.hemisphere
        for n in config.stations:
            steps.append(Step(f"H{n},{_num(x)},{_num(y)},{_num(z)}\r".encode(), 0.05, note="hemisphere"))
    if config.filters:
        for f in config.filters:
            steps.append(Step(f"{f}\r".encode(), 1.0, note="adaptive filter"))
    steps.append(Step(b"U" if config.unit == "in" else b"u", 0.05, note="units"))
    steps.append(Step(b"f" if config.binary else b"F", 0.05, note="binary / ASCII output"))
    if config.continuous:
        steps.append(Step(b"C", 0.0, note="continuous output: streaming starts now"))
    return steps


POLL = b"P"
"""In polled mode (``continuous=False``) each ``P`` yields one record per enabled station."""
