"""The AVREC recording format, version 1 (byte layout: docs/recording-format.md).

A file is ``b"AVREC"``, one version byte, then frames. A frame is a sync byte 0xC1,
a kind byte, a u32 little-endian payload length L, L bytes of msgpack and a u32
little-endian CRC-32 (zlib) of the kind, length and payload bytes. The first frame is
the header (kind 0, a map); each later frame is one sample (kind 1, an array
``[t_s, sensor_id, flags, [px, py, pz], [qw, qx, qy, qz], grip, raw]``).

Units and conventions: metres, seconds, quaternions (w, x, y, z), ``world_from_sensor``,
Y up, +Z forward. All floats are float64 so a replay is exact.

:func:`encode_recording`, :func:`encode_preamble`, :func:`encode_sample` and
:func:`decode_recording` are pure (bytes in, values out). :class:`RecordingWriter`
and :func:`read_recording` are the thin file layer.
"""

from __future__ import annotations

import gc
import math
import os
import struct
import warnings
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import BinaryIO

import msgpack
import numpy as np

from ..calibration import Mount
from ..errors import RecordingError, UsageError
from ..sensors import Role, SensorFrames, SensorSample
from ..skeleton import BodyDimensions
from .frames import SampleArrays, frames_from_samples

MAGIC = b"AVREC"
FORMAT_VERSION = 1
READABLE_VERSIONS = (1,)
SYNC = 0xC1  # the one byte msgpack never uses as a type byte
KIND_HEADER = 0
KIND_SAMPLE = 1
PREAMBLE_SIZE = len(MAGIC) + 1
FRAME_OVERHEAD = 10  # sync, kind, u32 length, u32 CRC
MAX_FRAME_PAYLOAD = 1 << 24  # 16 MiB; a longer length field marks a damaged frame
UNITS = {"position": "m", "orientation": "wxyz", "time": "s"}
FLAG_VALID = 0x01
MAX_WARNINGS = 50

_KIND_LEN = struct.Struct("<BI")
_U32 = struct.Struct("<I")
_NUMBER = (float, int)
_DECODE_ERRORS = (ValueError, TypeError, msgpack.exceptions.UnpackException)


class RecordingWarning(UserWarning):
    """A recording was read with damage or a truncated end; see ``Recording.warnings``."""


@dataclass
class SensorInfo:
    """One sensor in a recording: its record id, the body segment it is worn on, a label."""

    id: int
    role: Role
    name: str = ""


@dataclass
class RecordingHeader:
    """Everything a recording says before its first sample (the header frame's map).

    floor_y_m: height of the floor in the sensors' world frame, metres.
    mounts: ``sensor_from_segment`` per role, or None when not known.
    calibration: samples taken in the calibration (H-Anim rest) pose, or None.
    source: where the data came from, e.g. ``{"kind": "csv", "path": ..., "credit": ...}``.
    extra: free map for the application. unknown: header keys this build does not
    know, kept as read and written back after the known ones.
    """

    sensors: list[SensorInfo]
    body: BodyDimensions = field(default_factory=BodyDimensions)
    mounts: dict[Role, Mount] | None = None
    calibration: list[SensorSample] | None = None
    floor_y_m: float = 0.0
    source: dict = field(default_factory=dict)
    created_utc: str = ""  # ISO 8601 UTC; the caller stamps it (this module reads no clock)
    extra: dict = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    unknown: dict = field(default_factory=dict)

    def roles_by_id(self) -> dict[int, Role]:
        return {s.id: Role(s.role) for s in self.sensors}

    def to_dict(self) -> dict:
        """The header map as written (key order is part of the canonical encoding)."""
        ids = [int(s.id) for s in self.sensors]
        roles = [Role(s.role) for s in self.sensors]
        if len(set(ids)) != len(ids) or len(set(roles)) != len(roles) or min(ids, default=0) < 0:
            raise UsageError(f"recording sensors need distinct ids >= 0 and distinct roles: {self.sensors}")
        d: dict = {
            "format_version": int(self.format_version),
            "created_utc": str(self.created_utc),
            "sensors": [{"id": i, "role": r.label, "name": str(s.name)}
                        for i, r, s in zip(ids, roles, self.sensors, strict=True)],
            "units": dict(UNITS),
            "body": self.body.to_dict(),
        }
        if self.mounts is not None:
            d["mounts"] = {Role(r).label: self.mounts[r].to_dict() for r in sorted(self.mounts)}
        if self.calibration is not None:
            by_id = self.roles_by_id()
            d["calibration"] = [_sample_fields(s, by_id, None) for s in self.calibration]
        d["floor_y_m"] = _finite(self.floor_y_m, "floor_y_m")
        d["source"] = dict(self.source)
        d["extra"] = dict(self.extra)
        for k, v in self.unknown.items():
            d.setdefault(k, v)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RecordingHeader:
        """Inverse of :meth:`to_dict`; a bad map raises :class:`RecordingError` saying why."""
        try:
            return _header_from_map(d)
        except RecordingError:
            raise
        except (ValueError, TypeError, KeyError) as e:
            raise RecordingError(f"bad recording header: {e}") from None


@dataclass
class Recording:
    """A decoded recording: the header, the samples in file order, and what went wrong.

    arrays: the samples column-wise (:class:`SampleArrays`); ``samples`` gives them as a
    list of :class:`SensorSample` (built on first use). raw: per sample, the device
    bytes stored with it or None. warnings: damage and truncation found;
    dropped_bytes: bytes skipped because of them.
    """

    header: RecordingHeader
    arrays: SampleArrays
    raw: list[bytes | None]
    warnings: list[str] = field(default_factory=list)
    dropped_bytes: int = 0

    @cached_property
    def samples(self) -> list[SensorSample]:
        return self.arrays.to_samples()

    def frames(self) -> SensorFrames:
        """All four sensors on one clock; see :func:`frames_from_samples`."""
        return frames_from_samples(self.arrays)


# --- encoding ---------------------------------------------------------------------------


def encode_frame(kind: int, payload: bytes) -> bytes:
    """One frame: sync, kind, u32 LE length, payload, u32 LE CRC-32 of kind+length+payload."""
    if len(payload) > MAX_FRAME_PAYLOAD:
        raise UsageError(f"a recording frame holds at most {MAX_FRAME_PAYLOAD} bytes, got {len(payload)}")
    body = _KIND_LEN.pack(kind, len(payload)) + payload
    return bytes([SYNC]) + body + _U32.pack(zlib.crc32(body))


def encode_preamble(header: RecordingHeader) -> bytes:
    """Magic, version byte and the header frame: the first bytes of every recording."""
    if header.format_version != FORMAT_VERSION:
        raise UsageError(f"this build writes recording format version {FORMAT_VERSION} only")
    payload = msgpack.packb(header.to_dict(), use_bin_type=True)
    return MAGIC + bytes([FORMAT_VERSION]) + encode_frame(KIND_HEADER, payload)


def encode_sample(sample: SensorSample, roles_by_id: dict[int, Role], raw: bytes | None = None) -> bytes:
    """The frame of one sample; a non-finite or zero pose, or a sensor not in the header, raises."""
    fields_ = _sample_fields(sample, roles_by_id, raw)
    return encode_frame(KIND_SAMPLE, msgpack.packb(fields_, use_bin_type=True))


def encode_recording(
    header: RecordingHeader, samples: Sequence[SensorSample], raw: Sequence[bytes | None] | None = None
) -> bytes:
    """A whole recording file's bytes."""
    by_id = header.roles_by_id()
    raws = raw if raw is not None else [None] * len(samples)
    if len(raws) != len(samples):
        raise UsageError(f"{len(samples)} samples but {len(raws)} raw entries")
    parts = [encode_preamble(header)]
    parts += [encode_sample(s, by_id, r) for s, r in zip(samples, raws, strict=True)]
    return b"".join(parts)


def _finite(v: float, what: str) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise UsageError(f"{what} = {v!r} is not finite; refusing to write a corrupt value")
    return v


def _sample_fields(sample: SensorSample, roles_by_id: dict[int, Role], raw: bytes | None) -> list:
    sid = int(sample.sensor_id)
    role = roles_by_id.get(sid)
    if role is None:
        raise UsageError(f"sample sensor_id {sid} is not among the header's sensors {sorted(roles_by_id)}")
    if role != sample.role:
        raise UsageError(f"sample of sensor {sid} has role {Role(sample.role).label}, "
                         f"the header says {role.label}")
    p = np.asarray(sample.position_m, dtype=np.float64).tolist()
    q = np.asarray(sample.orientation_wxyz, dtype=np.float64).tolist()
    if np.shape(p) != (3,) or np.shape(q) != (4,):
        raise UsageError("sample position must have shape (3,) and orientation (4,), "
                         f"got {np.shape(p)} and {np.shape(q)}")
    t = float(sample.t_s)
    if not (all(map(math.isfinite, p)) and all(map(math.isfinite, q)) and math.isfinite(t)):
        raise UsageError(f"sample of sensor {sid} at t={t!r} s has a non-finite time or pose; "
                         "refusing to write a corrupt pose")
    if not any(q):
        raise UsageError(f"sample of sensor {sid} at t={t!r} s has a zero quaternion")
    grip = sample.grip
    if grip is not None:
        grip = float(grip)
        if not 0.0 <= grip <= 1.0:
            raise UsageError(f"sample of sensor {sid} has grip {grip!r}, expected 0..1")
    if raw is not None:
        raw = bytes(raw)
    flags = FLAG_VALID if sample.valid else 0
    return [t, sid, flags, p, q, grip, raw]


# --- decoding ---------------------------------------------------------------------------


def _header_from_map(d: dict) -> RecordingHeader:
    if not isinstance(d, dict):
        raise ValueError("the header is not a map")
    missing = [k for k in ("format_version", "created_utc", "sensors", "units", "body") if k not in d]
    if missing:
        raise ValueError(f"missing key(s) {missing}")
    version = d["format_version"]
    if version not in READABLE_VERSIONS:
        raise RecordingError(_version_message(version))
    if not isinstance(d["created_utc"], str):
        raise ValueError("created_utc is not a string")
    if d["units"] != UNITS:
        raise ValueError(f"units {d['units']!r} are not supported; version 1 uses {UNITS}")
    sensors = []
    for s in _typed(d["sensors"], list, "sensors"):
        s = _typed(s, dict, "a sensor")
        if type(s.get("id")) is not int or s["id"] < 0:
            raise ValueError(f"sensor {s!r} has no integer id >= 0")
        sensors.append(SensorInfo(s["id"], Role.parse(_typed(s.get("role"), str, "sensor role")),
                                  _typed(s.get("name", ""), str, "sensor name")))
    if len({s.id for s in sensors}) != len(sensors) or len({s.role for s in sensors}) != len(sensors):
        raise ValueError("sensor ids and roles must be distinct")
    by_id = {s.id: s.role for s in sensors}
    mounts = None
    if "mounts" in d:
        mounts = {Role.parse(k): _mount(v) for k, v in _typed(d["mounts"], dict, "mounts").items()}
    calibration = None
    if "calibration" in d:
        calibration = [_decode_sample(s, by_id)[0] for s in _typed(d["calibration"], list, "calibration")]
    floor = d.get("floor_y_m", 0.0)
    if type(floor) not in _NUMBER or not math.isfinite(floor):
        raise ValueError(f"floor_y_m {floor!r} is not a finite number")
    known = {"format_version", "created_utc", "sensors", "units", "body", "mounts", "calibration",
             "floor_y_m", "source", "extra"}
    return RecordingHeader(
        sensors=sensors,
        body=BodyDimensions.from_dict(_typed(d["body"], dict, "body")),
        mounts=mounts,
        calibration=calibration,
        floor_y_m=floor,
        source=_typed(d.get("source", {}), dict, "source"),
        created_utc=d["created_utc"],
        extra=_typed(d.get("extra", {}), dict, "extra"),
        format_version=version,
        unknown={k: v for k, v in d.items() if k not in known},
    )


def _typed(v, kind: type, what: str):
    if not isinstance(v, kind):
        raise ValueError(f"{what} is a {type(v).__name__}, expected a {kind.__name__}")
    return v


def _mount(m: dict) -> Mount:
    # Built directly (no re-normalizing) so that decode then encode gives the same bytes.
    p, q = m["segment_in_sensor_m"], m["sensor_from_segment_wxyz"]
    if not (_floats(p, 3) and _floats(q, 4)) or not any(q):
        raise ValueError(f"mount {m!r} needs 3 finite numbers and a non-zero finite quaternion")
    return Mount(np.array(p, dtype=np.float64), np.array(q, dtype=np.float64))


def _floats(v, n: int) -> bool:
    return (type(v) is list and len(v) == n
            and all(type(x) in _NUMBER and math.isfinite(x) for x in v))


def _decode_sample(rec, roles_by_id: dict[int, Role]) -> tuple[SensorSample, bytes | None]:
    """A sample array (record payload or calibration entry) back to a sample; ValueError if bad."""
    if type(rec) is not list or len(rec) < 7:
        raise ValueError("a sample is an array of at least 7 fields")
    t, sid, flags, p, q, grip, raw = rec[:7]  # later fields: ignored by this version
    role = roles_by_id.get(sid) if type(sid) is int else None
    if role is None:
        raise ValueError(f"sensor_id {sid!r} is not in the header")
    if type(t) not in _NUMBER or not math.isfinite(t) or type(flags) is not int:
        raise ValueError("bad time or flags")
    if not (_floats(p, 3) and _floats(q, 4)):
        raise ValueError("position needs 3 and orientation 4 finite numbers")
    if grip is not None and (type(grip) not in _NUMBER or not math.isfinite(grip)):
        raise ValueError(f"grip {grip!r} is not a finite number")
    if raw is not None and type(raw) is not bytes:
        raise ValueError("raw is neither bin nor nil")
    sample = SensorSample(role, np.array(p, np.float64), np.array(q, np.float64), float(t),
                          bool(flags & FLAG_VALID), None if grip is None else float(grip), sid)
    return sample, raw


def _version_message(version, name: str | None = None) -> str:
    where = f"{name}: " if name else ""
    reads = ", ".join(str(v) for v in READABLE_VERSIONS)
    return f"{where}recording format version {version} is not supported (this build reads {reads})"


def _frame_at(data: bytes, view: memoryview, pos: int) -> tuple[int, int, int] | None:
    """(kind, payload start, payload end) of a whole, CRC-valid frame at pos, else None."""
    if pos + FRAME_OVERHEAD > len(data) or data[pos] != SYNC:
        return None
    kind, length = _KIND_LEN.unpack_from(data, pos + 1)
    stop = pos + 6 + length
    if length > MAX_FRAME_PAYLOAD or stop + 4 > len(data):
        return None
    if zlib.crc32(view[pos + 1:stop]) != _U32.unpack_from(data, stop)[0]:
        return None
    return kind, pos + 6, stop


def _next_frame(data: bytes, view: memoryview, pos: int) -> int | None:
    """Offset of the next whole, CRC-valid frame after pos (the resync scan), or None."""
    q = data.find(b"\xc1", pos + 1)
    while q != -1:
        if _frame_at(data, view, q) is not None:
            return q
        q = data.find(b"\xc1", q + 1)
    return None


def _read_header(data: bytes, view: memoryview, name: str) -> tuple[RecordingHeader, int]:
    if data[:len(MAGIC)] != MAGIC[:len(data)] or len(data) == 0:
        raise RecordingError(f"{name}: not an avatar-server recording "
                             f"(expected {MAGIC!r} at the start, found {bytes(data[:5])!r})")
    if len(data) < PREAMBLE_SIZE:
        raise RecordingError(f"{name}: truncated: the file ends inside the header ({len(data)} bytes)")
    version = data[len(MAGIC)]
    if version not in READABLE_VERSIONS:
        raise RecordingError(_version_message(version, name))
    pos = PREAMBLE_SIZE
    frame = _frame_at(data, view, pos)
    if frame is None:
        if len(data) < pos + FRAME_OVERHEAD or data[pos] != SYNC:
            why = "truncated or damaged: no header frame after the version byte"
        else:
            length = _KIND_LEN.unpack_from(data, pos + 1)[1]
            need = pos + FRAME_OVERHEAD + length
            why = (f"damaged: header length field says {length} bytes" if length > MAX_FRAME_PAYLOAD
                   else f"truncated: the header frame needs {need} bytes, the file has {len(data)}"
                   if need > len(data) else "damaged: header CRC mismatch")
        raise RecordingError(f"{name}: recording header is {why}")
    kind, a, b = frame
    try:
        if kind != KIND_HEADER:
            raise ValueError(f"the first frame is of kind {kind}, not a header")
        header = _header_from_map(msgpack.unpackb(view[a:b], raw=False))
    except RecordingError as e:
        raise RecordingError(f"{name}: {e}") from None
    except _DECODE_ERRORS + (KeyError,) as e:
        raise RecordingError(f"{name}: recording header is damaged: {e}") from None
    if header.format_version != version:
        raise RecordingError(f"{name}: recording header is damaged: it says version "
                             f"{header.format_version}, the version byte says {version}")
    return header, b + 4


def decode_recording(data: bytes, name: str = "recording") -> Recording:
    """Decode a recording's bytes. Damage is skipped (resync) and reported, never raised.

    A bad magic, unknown version or damaged header raises :class:`RecordingError`.
    After the header, a frame that is not whole and CRC-valid is skipped by scanning
    for the next one; bytes with no valid frame after them are a truncated end. Both
    are listed in ``Recording.warnings`` and counted in ``dropped_bytes``.
    """
    data = bytes(data)
    view = memoryview(data)
    header, pos = _read_header(data, view, name)
    roles_by_id = header.roles_by_id()
    problems: list[tuple[int, str, int]] = []  # (offset, message, bytes dropped)
    with _gc_paused():  # tens of thousands of small lists: the cyclic GC only slows this down
        records: list[tuple[int, list]] = []  # (offset, decoded payload) of sample frames
        for offset, kind, payload in _scan_frames(data, view, pos, problems):
            if kind == KIND_SAMPLE:
                try:
                    records.append((offset, msgpack.unpackb(payload, raw=False)))
                    continue
                except _DECODE_ERRORS as e:
                    why = f"malformed sample record at offset {offset} skipped: {e}"
            else:
                why = f"record of unknown kind {kind} at offset {offset} skipped"
            problems.append((offset, why, FRAME_OVERHEAD + len(payload)))
        fast = _decode_records_fast([r for _, r in records], roles_by_id)
        if fast is not None:
            arrays, raws = fast
        else:  # something is off: check record by record, skipping the bad ones
            samples, raws = [], []
            for offset, rec in records:
                try:
                    sample, raw = _decode_sample(rec, roles_by_id)
                except _DECODE_ERRORS as e:
                    size = FRAME_OVERHEAD + _KIND_LEN.unpack_from(data, offset + 1)[1]
                    why = f"malformed sample record at offset {offset} skipped: {e}"
                    problems.append((offset, why, size))
                    continue
                samples.append(sample)
                raws.append(raw)
            arrays = SampleArrays.from_samples(samples)
    problems.sort()
    messages = [f"{name}: {m}" for _, m, _ in problems[:MAX_WARNINGS]]
    if len(problems) > MAX_WARNINGS:
        messages.append(f"{name}: ... and {len(problems) - MAX_WARNINGS} more problems")
    return Recording(header, arrays, raws, messages, sum(n for _, _, n in problems))


@contextmanager
def _gc_paused() -> Iterator[None]:
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _scan_frames(data: bytes, view: memoryview, pos: int, problems: list[tuple[int, str, int]]
                 ) -> Iterator[tuple[int, int, memoryview]]:
    """(offset, kind, payload) of each whole, CRC-valid frame from pos on (the framing layer).

    Bytes that do not start a valid frame are skipped up to the next one (the resync
    scan) and reported in problems as (offset, message, byte count), as are bytes after
    the last valid frame (a truncated end).
    """
    end = len(data)
    unpack_kind_len, unpack_u32, crc32 = _KIND_LEN.unpack_from, _U32.unpack_from, zlib.crc32
    while pos < end:
        if data[pos] == SYNC and pos + FRAME_OVERHEAD <= end:  # the common case, inlined
            kind, length = unpack_kind_len(data, pos + 1)
            stop = pos + 6 + length
            if length <= MAX_FRAME_PAYLOAD and stop + 4 <= end and \
                    crc32(view[pos + 1:stop]) == unpack_u32(data, stop)[0]:
                yield pos, kind, view[pos + 6:stop]
                pos = stop + 4
                continue
        nxt = _next_frame(data, view, pos)
        if nxt is None:
            problems.append((pos, f"truncated: the last {end - pos} bytes (from offset {pos}) "
                             "are not a whole record", end - pos))
            return
        problems.append((pos, f"damaged: {nxt - pos} bytes skipped at offsets {pos}..{nxt - 1}",
                         nxt - pos))
        pos = nxt


def _decode_records_fast(
    recs: list, roles_by_id: dict[int, Role]
) -> tuple[SampleArrays, list[bytes | None]] | None:
    """All sample arrays at once with numpy; None unless every record is well formed.

    Accepts exactly what :func:`_decode_sample` accepts; it is only faster.
    """
    n = len(recs)
    if not all(type(r) is list and len(r) >= 7 for r in recs):
        return None
    t, sid, flags, p, q, grip, raw = zip(*(r[:7] for r in recs), strict=True) if n else ([],) * 7
    try:
        arrays = [np.array(v) for v in (t, sid, flags, p, q)]
    except ValueError:  # ragged position or orientation lists
        return None
    kinds = ("fi", "i", "i", "fi", "fi")
    kinds_ok = all(a.dtype.kind in k for a, k in zip(arrays, kinds, strict=True))
    ta, sa, fa, pa, qa = arrays
    if not kinds_ok or pa.shape != (n, 3) or qa.shape != (n, 4) or not set(sa.tolist()) <= set(roles_by_id):
        return None
    if not all(g is None or type(g) in _NUMBER for g in grip) or not all(r is None or type(r) is bytes
                                                                          for r in raw):
        return None
    ga = np.array(grip, dtype=np.float64)  # None -> NaN
    if not (np.isfinite(ta).all() and np.isfinite(pa).all() and np.isfinite(qa).all()
            and np.count_nonzero(~np.isfinite(ga)) == grip.count(None) and not np.isinf(ga).any()):
        return None
    lut = np.zeros(max(roles_by_id, default=0) + 1, np.int8)
    for i, r in roles_by_id.items():
        lut[i] = r
    arrays_ = SampleArrays(ta.astype(np.float64), sa.astype(np.int64), lut[sa], pa.astype(np.float64),
                           qa.astype(np.float64), (fa & FLAG_VALID).astype(bool), ga)
    return arrays_, list(raw)


# --- files --------------------------------------------------------------------------------


def read_recording(path: str | os.PathLike) -> Recording:
    """Read a recording file; damage or a truncated end gives a :class:`RecordingWarning`."""
    rec = decode_recording(Path(path).read_bytes(), name=str(path))
    if rec.warnings:
        warnings.warn(f"{len(rec.warnings)} problem(s), {rec.dropped_bytes} bytes dropped: "
                      + "; ".join(rec.warnings[:3]), RecordingWarning, stacklevel=2)
    return rec


def write_recording(
    path: str | os.PathLike, header: RecordingHeader, samples: Sequence[SensorSample],
    raw: Sequence[bytes | None] | None = None,
) -> None:
    """Write a whole recording at once."""
    Path(path).write_bytes(encode_recording(header, samples, raw))


class RecordingWriter:
    """Writes a recording incrementally: header first, then one flushed write per sample.

    Each record goes to the OS as one ``write`` + ``flush``, so a killed process leaves
    whole records plus at most one partial one (which readers drop with a warning).
    Call :meth:`sync` to also survive an OS crash or power loss (fsync).
    """

    def __init__(self, file: BinaryIO, header: RecordingHeader, *, close_file: bool = False) -> None:
        preamble = encode_preamble(header)
        self.header = header
        self.samples_written = 0
        self._roles = header.roles_by_id()
        self._file: BinaryIO | None = file
        self._close_file = close_file
        file.write(preamble)
        file.flush()

    @classmethod
    def open(cls, path: str | os.PathLike, header: RecordingHeader) -> RecordingWriter:
        """Create (or replace) the file at path and write the header."""
        encode_preamble(header)  # a bad header raises before the file is touched
        f = open(path, "wb")  # closed by close()
        try:
            return cls(f, header, close_file=True)
        except BaseException:
            f.close()
            raise

    def write(self, sample: SensorSample, raw: bytes | None = None) -> None:
        """Append one sample (its sensor_id must be in the header); NaN/inf raise ValueError."""
        if self._file is None:
            raise UsageError("write() on a closed RecordingWriter")
        self._file.write(encode_sample(sample, self._roles, raw))
        self._file.flush()
        self.samples_written += 1

    def sync(self) -> None:
        """Flush and fsync, so the records written so far survive a power loss."""
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            if self._close_file:
                self._file.close()
            self._file = None

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
