"""Import sensor samples from a plain CSV file (columns: docs/recording-format.md).

One row per sample of one sensor. Required columns: ``t_s`` (seconds), ``role``
(head, pelvis, left_hand, right_hand; any case), ``px, py, pz`` (world position, in
``position_unit``) and the quaternion (world_from_sensor) as ``qw, qx, qy, qz`` or as
``q0, q1, q2, q3`` in ``quat_order``. Optional: ``valid`` (0/1), ``grip`` (0..1),
``sensor_id``. A header row is required; ``#`` comment lines and blank lines are
skipped; other columns are ignored. Quaternions are normalized; positions scaled to metres.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from ..calibration import Mount
from ..errors import CsvImportError, UsageError
from ..sensors import Role, SensorSample
from ..skeleton import BodyDimensions
from .format import RecordingHeader, SensorInfo

POSITION_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
QUAT_ORDERS = ("wxyz", "xyzw")
REQUIRED = ("t_s", "role", "px", "py", "pz")
NAMED_QUAT = ("qw", "qx", "qy", "qz")
GENERIC_QUAT = ("q0", "q1", "q2", "q3")
_TRUE = {"1": True, "true": True, "0": False, "false": False}


def read_sensor_csv(
    source: str | os.PathLike | TextIO,
    *,
    position_unit: str = "m",
    quat_order: str = "wxyz",
    delimiter: str = ",",
) -> list[SensorSample]:
    """Samples in file order. ``source``: a path, a file object, or CSV text (a str with a newline).

    position_unit: "m", "cm" or "mm". quat_order: the meaning of columns q0..q3,
    "wxyz" (default) or "xyzw"; columns named qw, qx, qy, qz need no order.
    Any bad value raises :class:`CsvImportError` naming the file, line and column.
    """
    if position_unit not in POSITION_UNITS:
        raise UsageError(f"position_unit {position_unit!r}: expected one of {sorted(POSITION_UNITS)}")
    if quat_order not in QUAT_ORDERS:
        raise UsageError(f"quat_order {quat_order!r}: expected one of {QUAT_ORDERS}")
    name, text = _load(source)
    rows = _rows(text, delimiter)
    try:
        header_line, names = next(rows)
    except StopIteration:
        raise CsvImportError(f"{name}: no header row (expected columns {', '.join(REQUIRED)}, ...)") from None
    col = _columns(name, header_line, names, quat_order)
    scale = POSITION_UNITS[position_unit]
    samples: list[SensorSample] = []
    last_t: dict[int, float] = {}
    role_of_id: dict[int, Role] = {}
    id_of_role: dict[Role, int] = {}
    for line, fields in rows:
        if len(fields) != len(names):
            raise CsvImportError(f"{name}, line {line}: {len(fields)} fields, the header has {len(names)}")
        t = _number(fields[col["t_s"]], _at(name, line, "t_s"))
        try:
            role = Role.parse(fields[col["role"]])
        except ValueError as e:
            raise CsvImportError(f"{_at(name, line, 'role')}: {e}") from None
        p = np.array([_number(fields[col[c]], _at(name, line, c)) for c in ("px", "py", "pz")]) * scale
        q = np.array([_number(fields[col[c]], _at(name, line, c)) for c in col["quat"]])
        norm = float(np.linalg.norm(q))
        if norm < 1e-12:
            raise CsvImportError(f"{_at(name, line, col['quat'][0])}: the quaternion is zero")
        valid = True
        if "valid" in col and fields[col["valid"]].strip():
            valid = _TRUE.get(fields[col["valid"]].strip().lower())
            if valid is None:
                raise CsvImportError(f"{_at(name, line, 'valid')}: {fields[col['valid']]!r} is not 0 or 1")
        grip = None
        if "grip" in col and fields[col["grip"]].strip():
            grip = _number(fields[col["grip"]], _at(name, line, "grip"))
            if not 0.0 <= grip <= 1.0:
                raise CsvImportError(f"{_at(name, line, 'grip')}: {grip!r} is outside 0..1")
        sid = int(role)
        if "sensor_id" in col and fields[col["sensor_id"]].strip():
            text_id = fields[col["sensor_id"]].strip()
            if not text_id.isdigit():
                raise CsvImportError(f"{_at(name, line, 'sensor_id')}: {text_id!r} is not an integer >= 0")
            sid = int(text_id)
        known_role, known_id = role_of_id.setdefault(sid, role), id_of_role.setdefault(role, sid)
        if known_role != role or known_id != sid:
            earlier = (f"sensor {sid} is {known_role.label}" if known_role != role
                       else f"{role.label} is sensor {known_id}")
            raise CsvImportError(f"{_at(name, line, 'sensor_id')}: sensor {sid} as {role.label}, but on "
                                 f"earlier rows {earlier} (one sensor per role)")
        if t < last_t.get(sid, -math.inf):
            raise CsvImportError(f"{_at(name, line, 't_s')}: time goes backwards for sensor {sid} "
                                 f"({role.label}): {t!r} s after {last_t[sid]!r} s")
        last_t[sid] = t
        samples.append(SensorSample(role, p, q / norm, t, valid, grip, sid))
    return samples


def recording_from_csv(
    path: str | os.PathLike,
    body: BodyDimensions | None = None,
    mounts: dict[Role, Mount] | None = None,
    source: dict | None = None,
    *,
    position_unit: str = "m",
    quat_order: str = "wxyz",
    delimiter: str = ",",
) -> tuple[RecordingHeader, list[SensorSample]]:
    """A recording header and its samples (sorted by time, stable) from a sensor CSV."""
    samples = read_sensor_csv(Path(path), position_unit=position_unit, quat_order=quat_order,
                              delimiter=delimiter)
    if not samples:
        raise CsvImportError(f"{path}: no samples")
    samples.sort(key=lambda s: s.t_s)
    sensors = sorted({(s.sensor_id, s.role) for s in samples})
    src = {"kind": "csv", "path": str(path), "position_unit": position_unit, "quat_order": quat_order}
    header = RecordingHeader(
        sensors=[SensorInfo(sid, role, "") for sid, role in sensors],
        body=body or BodyDimensions(),
        mounts=mounts,
        source={**src, **(source or {})},
    )
    return header, samples


def _load(source: str | os.PathLike | TextIO) -> tuple[str, str]:
    if hasattr(source, "read"):
        return str(getattr(source, "name", "<stream>")), source.read()
    if isinstance(source, str) and "\n" in source:
        return "<text>", source
    path = Path(source)
    try:
        return str(path), path.read_text(encoding="utf-8-sig")  # -sig: spreadsheets write a BOM
    except (OSError, UnicodeDecodeError) as e:
        raise CsvImportError(f"{path}: cannot read: {e}") from None


def _rows(text: str, delimiter: str) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of every row that is not blank or a # comment."""
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if '"' in line:
            yield line_no, next(csv.reader([line], delimiter=delimiter))
        else:
            yield line_no, line.split(delimiter)


def _columns(name: str, line: int, names: list[str], quat_order: str) -> dict:
    names = [n.strip().lower() for n in names]
    dup = sorted({n for n in names if names.count(n) > 1 and n})
    if dup:
        raise CsvImportError(f"{name}, line {line}: column(s) {dup} appear more than once")
    col: dict = {n: i for i, n in enumerate(names) if n}
    has_named = all(c in col for c in NAMED_QUAT)
    has_generic = all(c in col for c in GENERIC_QUAT)
    if has_named and has_generic:
        raise CsvImportError(f"{name}, line {line}: both qw..qz and q0..q3 columns; keep one set")
    if has_named and quat_order != "wxyz":
        raise CsvImportError(f"{name}, line {line}: quat_order={quat_order!r} applies to columns q0..q3, "
                             "but this file names its columns qw, qx, qy, qz")
    missing = [c for c in REQUIRED if c not in col]
    if not (has_named or has_generic):
        missing += [c for c in NAMED_QUAT if c not in col]
    if missing:
        raise CsvImportError(f"{name}, line {line}: missing column(s) {', '.join(missing)} "
                             f"(required: {', '.join(REQUIRED + NAMED_QUAT)}; or q0..q3 for the quaternion)")
    if has_named:
        col["quat"] = NAMED_QUAT
    else:  # q0..q3 hold the components in quat_order; read them as (w, x, y, z)
        by_letter = dict(zip(quat_order, GENERIC_QUAT, strict=True))
        col["quat"] = tuple(by_letter[c] for c in "wxyz")
    return col


def _at(name: str, line: int, column: str) -> str:
    return f"{name}, line {line}, column {column!r}"


def _number(text: str, where: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CsvImportError(f"{where}: {text.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise CsvImportError(f"{where}: {text.strip()!r} is not finite")
    return v
