"""Ascension Flock of Birds: 14-bit phasing-bit records, parser, command bytes, startup.

Wire format (shared/docs/trackers.md section 3; as implemented: docs/devices.md): every
data word is two bytes, LS byte first. The LS byte carries word bits 8..2 in its low 7 bits
and, in bit 7, the *phasing bit*: 1 on the first byte of a record, 0 on every other byte.
The MS byte carries word bits 15..9. ``word = int16(((MS & 0x7F) << 9) | ((LS & 0x7F) << 2))``.
After the words: a button byte if BUTTON MODE is on, then in group mode the address byte
(the FBB address of the bird that measured it). Bit 7 of those bytes is 0.

Scaling: position word * R / 32768 inches (R = 36, 72, or 144 with an Extended Range
Transmitter); angles word * 180 / 32768 degrees (az, el, roll; R = Rz Ry Rx); quaternion
word / 32768 (q0 = w first). Native frame as the FASTRAK: +X forward, +Y right, +Z down.

Resync (section 3.6): hunt a byte with bit 7 set; take the fixed record length; if a later
byte in it has bit 7 set, a byte was lost: restart at that byte (the truncated candidate
counts as a bad record). Then check the address byte is a configured receiver, the button
byte is one of 0x00/0x10/0x30/0x70 and a quaternion is unit (+- 0.02: ours, the device has
no checksum); on failure drop one byte.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from ..errors import UsageError
from .common import (
    BAD,
    NEED_MORE,
    DeviceFrame,
    Record,
    Step,
    StreamParser,
    azelroll_deg_from_quat_wxyz,
    quat_wxyz_from_azelroll_deg,
    transmitter_frame,
)

# format name -> (command byte, words, has position, orientation kind)
FORMATS: dict[str, tuple[int, int, bool, str | None]] = {
    "POSITION": (0x56, 3, True, None),
    "ANGLES": (0x57, 3, False, "angles"),
    "POSITION/ANGLES": (0x59, 6, True, "angles"),
    "QUATERNION": (0x5C, 4, False, "quat"),
    "POSITION/QUATERNION": (0x5D, 7, True, "quat"),
}
"""Formats this driver decodes. MATRIX (``X``) and POSITION/MATRIX (``Z``) are not used."""
FORMAT_OF_COMMAND = {v[0]: k for k, v in FORMATS.items()}

# Command bytes (section 3.2)
POINT = b"B"
STREAM = b"@"
RUN = b"F"
SLEEP = b"G"
BUTTON_MODE = 0x4D
BUTTON_READ = b"N"
HEMISPHERE = 0x4C
EXAMINE = 0x4F
CHANGE = 0x50
FBB_RESET = b"/"
REPORT_RATE = {1: b"Q", 2: b"R", 8: b"S", 32: b"T"}

PARAM_STATUS = 0
PARAM_SOFTWARE_REVISION = 1
PARAM_CRYSTAL = 2
PARAM_POSITION_SCALING = 3
PARAM_FILTER = 4
PARAM_RATE_COUNT = 6
PARAM_RATE = 7
PARAM_ERROR = 10
PARAM_EXPANDED_ERROR = 16
PARAM_FBB_ADDRESSING = 19
PARAM_FBB_ADDRESS = 21
PARAM_HEMISPHERE = 22
PARAM_GROUP_MODE = 35
PARAM_SYSTEM_STATUS = 36
PARAM_AUTOCONFIG = 50

PARAM_LENGTHS = {PARAM_STATUS: 2, PARAM_SOFTWARE_REVISION: 2, PARAM_CRYSTAL: 2, PARAM_POSITION_SCALING: 2,
                 PARAM_FILTER: 2, PARAM_RATE_COUNT: 2, PARAM_RATE: 2, PARAM_ERROR: 1, PARAM_EXPANDED_ERROR: 2,
                 PARAM_FBB_ADDRESSING: 1, PARAM_FBB_ADDRESS: 1, PARAM_HEMISPHERE: 2, PARAM_GROUP_MODE: 1,
                 PARAM_SYSTEM_STATUS: 14, PARAM_AUTOCONFIG: 1}
"""Bytes of each parameter, for EXAMINE replies and CHANGE data (unlisted parameters: a word)."""

HEMISPHERES: dict[str, bytes] = {
    "forward": b"\x00\x00", "aft": b"\x00\x01", "right": b"\x06\x00",
    "left": b"\x06\x01", "lower": b"\x0c\x00", "upper": b"\x0c\x01",
}
"""Hemisphere name -> the two data bytes after ``L`` (axis, sign)."""
HEMISPHERE_VECTORS = {"forward": (1, 0, 0), "aft": (-1, 0, 0), "right": (0, 1, 0), "left": (0, -1, 0),
                      "lower": (0, 0, 1), "upper": (0, 0, -1)}

BUTTON_VALUES = (0x00, 0x10, 0x30, 0x70)
RANGES_IN = (36.0, 72.0, 144.0)
STREAM_RATE_HZ = 100.0


def to_fbb(address: int) -> bytes:
    """The RS232-TO-FBB prefix that sends the next command to bird ``address``."""
    if 1 <= address <= 15:
        return bytes([0xF0 + address])
    if 16 <= address <= 30:
        return bytes([0xE0 + address - 16])
    raise UsageError(f"FBB address must be 1..30, got {address}")


# --- the 14-bit words ---------------------------------------------------------------------------


def decode_word(ls: int, ms: int) -> int:
    """The signed 16-bit word of one LS/MS byte pair (the phasing bit is ignored)."""
    w = ((ms & 0x7F) << 9) | ((ls & 0x7F) << 2)
    return w - 0x10000 if w & 0x8000 else w


def decode_words(pairs: bytes | bytearray) -> list[int]:
    """:func:`decode_word` of every LS/MS byte pair in ``pairs`` (an even number of bytes), in one pass."""
    return [((((ms & 0x7F) << 9) | ((ls & 0x7F) << 2)) ^ 0x8000) - 0x8000
            for ls, ms in zip(pairs[0::2], pairs[1::2], strict=True)]


def encode_words(words, first: bool = True) -> bytes:
    """Words (ints, -32768..32767) as LS/MS byte pairs; the phasing bit on the first byte if ``first``."""
    out = bytearray()
    for w in words:
        w &= 0xFFFF
        out.append((w >> 2) & 0x7F)
        out.append((w >> 9) & 0x7F)
    if first and out:
        out[0] |= 0x80
    return bytes(out)


def word_of(value: float, full_scale: float) -> int:
    """The nearest representable word (multiple of 4 counts) of value * 32768 / full_scale, saturated."""
    w = int(round(value * 32768.0 / full_scale / 4.0)) * 4
    return max(-32768, min(32764, w))


@dataclass(frozen=True)
class FlockConfig:
    """How the driver sets the Flock up, and therefore what the parser expects.

    receivers: FBB addresses of the birds with a receiver (one per body sensor).
    data_format: one of :data:`FORMATS`. group: group mode (one address byte per record).
    buttons: BUTTON MODE on. range_in: position full scale, 36, 72 or 144 (ERT).
    hemisphere: a name of :data:`HEMISPHERES`. units on the wire are inches.
    stream: ``@`` after setup (else point mode: the host sends ``B`` per set).
    units: the number of FBB units for auto-configuration (default: the highest address).
    """

    receivers: tuple[int, ...] = (1, 2, 3, 4)
    data_format: str = "POSITION/QUATERNION"
    group: bool = True
    buttons: bool = False
    range_in: float = 36.0
    hemisphere: str = "forward"
    stream: bool = True
    units: int | None = None
    invert_quaternion: bool = False
    frame: DeviceFrame = field(default_factory=transmitter_frame)

    def __post_init__(self) -> None:
        if self.data_format not in FORMATS:
            raise UsageError(f"Flock format {self.data_format!r} not supported; one of {sorted(FORMATS)}")
        if float(self.range_in) not in RANGES_IN:
            raise UsageError(f"Flock range must be one of {RANGES_IN} inches, got {self.range_in}")
        if self.hemisphere not in HEMISPHERES:
            raise UsageError(f"Flock hemisphere must be one of {sorted(HEMISPHERES)}, got {self.hemisphere!r}")
        if not self.receivers or any(not 1 <= a <= 30 for a in self.receivers):
            raise UsageError(f"Flock receiver addresses must be 1..30, got {self.receivers}")
        if not self.group and len(self.receivers) != 1:
            raise UsageError("without group mode a Flock record has no address byte: configure one receiver")

    @property
    def words(self) -> int:
        return FORMATS[self.data_format][1]

    @property
    def record_length(self) -> int:
        return 2 * self.words + int(self.buttons) + int(self.group)


def encode_record(config: FlockConfig, position_in=(0.0, 0.0, 0.0), orientation_wxyz=(1.0, 0.0, 0.0, 0.0), *,
                  address: int | None = None, button: int = 0) -> bytes:
    """One record in ``config``'s format. position_in: native inches; orientation_wxyz: native
    device_from_receiver (angles are computed from it for the ANGLES formats)."""
    _, _, has_pos, orient = FORMATS[config.data_format]
    words: list[int] = []
    if has_pos:
        words += [word_of(v, config.range_in) for v in position_in]
    if orient == "quat":
        q = tuple(float(v) for v in orientation_wxyz)
        if config.invert_quaternion:
            q = (q[0], -q[1], -q[2], -q[3])
        words += [word_of(v, 1.0) for v in q]
    elif orient == "angles":
        # angles wrap: +180 degrees is the word -32768
        words += [(int(round(a * 32768.0 / 180.0 / 4.0)) * 4 + 32768) % 65536 - 32768
                  for a in azelroll_deg_from_quat_wxyz(orientation_wxyz)]
    out = bytearray(encode_words(words))
    if config.buttons:
        out.append(button & 0x7F)
    if config.group:
        out.append((config.receivers[0] if address is None else address) & 0x7F)
    return bytes(out)


_PHASING = re.compile(rb"[\x80-\xff]")


class FlockParser(StreamParser):
    """Flock of Birds records (one format for every bird) -> :class:`Record` (station = FBB address)."""

    def __init__(self, config: FlockConfig | None = None, keep_raw: bool = False) -> None:
        super().__init__(keep_raw)
        self.config = config = config or FlockConfig()
        self.frame = config.frame.with_unit("in")
        self.max_record_len = self.min_record_len = self._len = config.record_length
        self._nwords = config.words
        _, _, self._has_pos, self._orient = FORMATS[config.data_format]
        self._addresses = frozenset(config.receivers)
        self._pos_scale = float(config.range_in) / 32768.0

    def _hunt(self, buf: bytearray, i: int) -> int:
        m = _PHASING.search(buf, i)
        return len(buf) if m is None else m.start()

    def _at(self, buf: bytearray, i: int, t: float):
        n = len(buf)
        end = min(i + self._len, n)
        m = _PHASING.search(buf, i + 1, end)
        if m is not None:
            return BAD, m.start() - i  # a byte was lost: restart at the next phasing byte
        if end - i < self._len:
            return NEED_MORE, None
        rec = self._decode(buf, i, t)
        if rec is None:
            return BAD, 1
        return self._len, rec

    def _decode(self, buf: bytearray, i: int, t: float) -> Record | None:
        cfg = self.config
        k = i + 2 * self._nwords
        button = 0
        if cfg.buttons:
            button = buf[k]
            if button not in BUTTON_VALUES:
                return None
            k += 1
        station = cfg.receivers[0]
        if cfg.group:
            station = buf[k]
            if station not in self._addresses:
                return None
        words = decode_words(buf[i:i + 2 * self._nwords])
        w = 0
        pos: tuple[float, ...] = (0.0, 0.0, 0.0)
        if self._has_pos:
            s = self._pos_scale
            pos = (words[0] * s, words[1] * s, words[2] * s)
            w = 3
        native: tuple[float, ...] = ()
        q = (1.0, 0.0, 0.0, 0.0)
        if self._orient == "quat":
            native = q = (words[w] / 32768.0, words[w + 1] / 32768.0, words[w + 2] / 32768.0, words[w + 3] / 32768.0)
            qw, qx, qy, qz = q
            if abs(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) - 1.0) > 0.02:
                return None
            if cfg.invert_quaternion:
                q = (qw, -qx, -qy, -qz)
        elif self._orient == "angles":
            native = (words[w] * 180.0 / 32768.0, words[w + 1] * 180.0 / 32768.0, words[w + 2] * 180.0 / 32768.0)
            q = quat_wxyz_from_azelroll_deg(*native)
        frame = self.frame
        return Record(station, t, frame.position_m(pos), frame.orientation_wxyz(q), pos, native, 0, button,
                      raw=bytes(buf[i:i + self._len]) if self.keep_raw else None)


# --- replies ------------------------------------------------------------------------------------


def measurement_rate_hz(reply: bytes) -> float | None:
    """Rate from the 4-byte reply to ``O`` 2 then ``O`` 6 (VRPN): crystal MHz = byte 0, count =
    byte 2 | byte 3 << 8; rate = 1000 / (4 * count * (8 / crystal) / 1000 + 0.3)."""
    if len(reply) != 4 or reply[0] == 0:
        return None
    count = reply[2] | reply[3] << 8
    return 1000.0 / (4.0 * count * (8.0 / reply[0]) / 1000.0 + 0.3)


def system_status_ok(reply: bytes, addresses) -> bool:
    """Parameter 36 (14 bytes, one per address 1..14): every configured unit accessible and running."""
    if len(reply) != 14:
        return False
    return all(1 <= a <= 14 and reply[a - 1] & 0xC0 == 0xC0 for a in addresses)


# --- startup ------------------------------------------------------------------------------------


def startup_steps(config: FlockConfig | None = None) -> list[Step]:
    """Section 3.7, VRPN's order: RTS reset pulse, ``B``, auto-configure, group mode, format and
    hemisphere per bird, check the FBB system status, rate probe, then ``@`` (stream)."""
    cfg = config or FlockConfig()
    units = cfg.units if cfg.units is not None else max(cfg.receivers)
    steps = [
        Step(rts=True, wait_s=1.0, note="RTS high: hold the bird in reset (a pty has no RTS: ignored)"),
        Step(rts=False, wait_s=2.0, note="RTS low, let the bird boot"),
        Step(POINT, 5.0, flush_after=True, note="leave stream mode; flush the point record it makes"),
        Step(bytes([CHANGE, PARAM_AUTOCONFIG, units]), 2.0, note="FBB auto-configuration (quiet before/after)"),
    ]
    if cfg.group:
        steps.append(Step(bytes([CHANGE, PARAM_GROUP_MODE, 1]), 0.3, note="group mode"))
    fmt = bytes([FORMATS[cfg.data_format][0]])
    for a in cfg.receivers:
        steps.append(Step(to_fbb(a) + fmt, 0.05, note=f"bird {a}: data format {cfg.data_format}"))
    for a in cfg.receivers:
        steps.append(Step(to_fbb(a) + bytes([HEMISPHERE]) + HEMISPHERES[cfg.hemisphere], 0.05,
                          note=f"bird {a}: hemisphere {cfg.hemisphere}"))
    if cfg.buttons:
        for a in cfg.receivers:
            steps.append(Step(to_fbb(a) + bytes([BUTTON_MODE, 1]), 0.05, note=f"bird {a}: button mode"))
    if cfg.range_in == 72.0:
        steps.append(Step(bytes([CHANGE, PARAM_POSITION_SCALING, 1, 0]), 0.05, note="72-inch position scale"))
    addresses = tuple(cfg.receivers)
    steps.append(Step(bytes([EXAMINE, PARAM_SYSTEM_STATUS]), 1.0, reply_len=14, flush_before=True,
                      check=lambda r: system_status_ok(r, addresses),
                      note="FBB system status: every bird accessible and running"))
    steps.append(Step(bytes([EXAMINE, PARAM_CRYSTAL, EXAMINE, PARAM_RATE_COUNT]), 1.0, reply_len=4,
                      check=lambda r: measurement_rate_hz(r) is not None, note="measurement-rate probe"))
    if cfg.stream:
        steps.append(Step(STREAM, 0.0, note="stream: every bird every cycle, each with its address byte"))
    return steps


def shutdown_steps() -> list[Step]:
    return [Step(POINT, 0.1, note="stop streaming"), Step(SLEEP, 0.1, note="sleep")]
