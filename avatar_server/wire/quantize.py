"""Quantization math of the wire protocol (``protocol/SPEC.md`` section 4).

A joint rotation travels as a point of a fixed *lattice* of unit quaternions,
"smallest three" with a symmetric grid (SPEC 4.1): the index ``k`` (0..3) of
one component that is at least 1/2 in magnitude (normally the largest; the
encoder may keep the previous index while that still holds), made non-negative
by choosing the sign of the quaternion, and the other three components, in
increasing component order, as integers ``v`` in [-V, V] with
V = 2**(rot_bits - 1) - 1, meaning ``c = v * (1/sqrt(2)) / V``.

Because the decoder's state is these integers, a keyframe and a chain of deltas
give bit-identical state in every language: quantization error never
accumulates, and a delta between any two frames is an integer difference.

Quaternions are (w, x, y, z) everywhere, component index 0 = w.
The root position is an integer vector in units of ``root_step_m``.
Bits are packed most-significant-bit first (SPEC 4.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ProtocolError

INV_SQRT2 = 1.0 / math.sqrt(2.0)

ROT_BITS = 14
"""Bits per smallest-three component on the wire (protocol version 1 default)."""

ROOT_STEP_M = 1e-4
"""Root position quantum, metres (0.1 mm)."""

MALFORMED = 1  # ErrorCode.MALFORMED; kept numeric here so this module stands alone


@dataclass(frozen=True)
class Quantization:
    """The quantization a server uses; sent in the hello (SPEC 4).

    rot_bits: bits per smallest-three component, 8..15.
    root_step_m: root position quantum in metres.
    """

    rot_bits: int = ROT_BITS
    root_step_m: float = ROOT_STEP_M

    def __post_init__(self) -> None:
        if not (isinstance(self.rot_bits, int) and 8 <= self.rot_bits <= 15):
            raise ValueError(f"rot_bits must be an int in 8..15, not {self.rot_bits!r}")
        if not (isinstance(self.root_step_m, float) and 1e-6 <= self.root_step_m <= 0.01):
            raise ValueError(f"root_step_m must be a float in [1e-6, 0.01] m, not {self.root_step_m!r}")

    @property
    def v_max(self) -> int:
        """V: the largest component integer magnitude."""
        return (1 << (self.rot_bits - 1)) - 1

    @property
    def step(self) -> float:
        """Component quantum s = (1/sqrt 2) / V."""
        return INV_SQRT2 / self.v_max

    @property
    def max_rotation_error_rad(self) -> float:
        """Worst rotation angle between a unit quaternion and its lattice point: 2*sqrt(3)*s.

        Each of the three sent components is off by at most s/2, so they move at
        most sqrt(3)*s/2; recomputing the fourth (>= 1/2) amplifies that by at most
        1/q_k <= 2 on the 3-sphere, and a rotation angle is twice the sphere angle.
        """
        return 2.0 * math.sqrt(3.0) * self.step

    @property
    def max_root_error_m(self) -> float:
        """Worst root position error: sqrt(3) * step / 2."""
        return math.sqrt(3.0) * self.root_step_m / 2.0

    def to_dict(self) -> dict:
        return {"rot_bits": self.rot_bits, "root_step_m": self.root_step_m}


# --- the lattice ---------------------------------------------------------------------------------


def lattice_point(q: tuple[float, float, float, float], q_: Quantization, prev_index: int = -1
                  ) -> tuple[int, int, int, int]:
    """The lattice point (k, v0, v1, v2) of a unit quaternion (w, x, y, z).

    ``prev_index``: keep this index when |q[prev_index]| >= 1/2 and the other
    three components are within +-1/sqrt(2) (hysteresis: no index flip, so the
    next delta stays small); otherwise the largest component's index.
    """
    return snap(q, q_.step, q_.v_max, prev_index)[0]


def snap(q, step: float, vm: int, prev_index: int = -1) -> tuple[tuple[int, int, int, int], tuple]:
    """(lattice point, its unit quaternion) of a unit quaternion ``q``; see :func:`lattice_point`."""
    a = (abs(q[0]), abs(q[1]), abs(q[2]), abs(q[3]))
    k = prev_index
    if k < 0 or a[k] < 0.5 or max(a[i] for i in range(4) if i != k) > INV_SQRT2:
        k = a.index(max(a))
    inv = (-1.0 if q[k] < 0 else 1.0) / step
    vs = []
    for i in range(4):
        if i != k:
            v = round(q[i] * inv)
            vs.append(vm if v > vm else -vm if v < -vm else v)
    p = (k, vs[0], vs[1], vs[2])
    return p, _quat(p, step)


def _quat(p, s: float) -> tuple[float, float, float, float]:
    c = [p[1] * s, p[2] * s, p[3] * s]
    c.insert(p[0], math.sqrt(max(0.0, 1.0 - (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]))))
    n = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2] + c[3] * c[3])
    return c[0] / n, c[1] / n, c[2] / n, c[3] / n


def quat_from_point(p: tuple[int, int, int, int], q_: Quantization) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a lattice point (scalar version of :func:`quat_from_lattice`)."""
    return _quat(p, q_.step)


def quat_from_lattice(points: np.ndarray, q_: Quantization) -> np.ndarray:
    """(..., 4) int lattice points (k, v0, v1, v2) -> (..., 4) unit quaternions (w, x, y, z).

    SPEC 4.1: c = v * s; q_k = sqrt(max(0, 1 - |c|^2)); the others fill the
    remaining slots in increasing order; then q is divided by its norm.
    """
    points = np.asarray(points)
    k = points[..., 0]
    small = points[..., 1:].astype(float) * q_.step
    big = np.sqrt(np.maximum(0.0, 1.0 - (small[..., 0] ** 2 + small[..., 1] ** 2 + small[..., 2] ** 2)))
    # slot i: the big one if k == i, else small[i - 1] after k, small[i] before it
    out = np.take_along_axis(np.concatenate([small, big[..., None]], axis=-1), _INSERT[k], axis=-1)
    return out / np.sqrt(np.add.reduce(out * out, axis=-1, keepdims=True))  # np.linalg.norm's own sum


_INSERT = np.array([[3, 0, 1, 2], [0, 3, 1, 2], [0, 1, 3, 2], [0, 1, 2, 3]])
"""For index k, where each quaternion slot comes from in (small0, small1, small2, big)."""


def check_points(points: np.ndarray, q_: Quantization, what: str) -> None:
    """Raise ProtocolError unless every point has k in 0..3 and |v| <= V."""
    if points.size and (points[..., 0].min() < 0 or points[..., 0].max() > 3
                        or np.abs(points[..., 1:]).max() > q_.v_max):
        raise ProtocolError(MALFORMED, f"{what}: a joint rotation is off the lattice (index or component out of range)")


# --- bit packing ----------------------------------------------------------------------------------


class BitWriter:
    """Append unsigned fields MSB first; :meth:`getvalue` pads with zero bits to a byte."""

    __slots__ = ("_acc", "_n")

    def __init__(self) -> None:
        self._acc = 0
        self._n = 0

    def write(self, value: int, width: int) -> None:
        self._acc = (self._acc << width) | (value & ((1 << width) - 1))
        self._n += width

    def write_signed(self, value: int, width: int) -> None:
        self.write(value & ((1 << width) - 1), width)

    @property
    def n_bits(self) -> int:
        return self._n

    def getvalue(self) -> bytes:
        pad = -self._n % 8
        return (self._acc << pad).to_bytes((self._n + pad) // 8, "big")


class BitReader:
    """Read unsigned or two's-complement fields MSB first; reading past the end raises ProtocolError."""

    __slots__ = ("_acc", "_left", "_what")

    def __init__(self, data: bytes, what: str) -> None:
        self._acc = int.from_bytes(data, "big")
        self._left = 8 * len(data)
        self._what = what

    def read(self, width: int) -> int:
        if width > self._left:
            raise ProtocolError(MALFORMED, f"{self._what}: the bit stream ends early")
        self._left -= width
        return (self._acc >> self._left) & ((1 << width) - 1)

    def read_signed(self, width: int) -> int:
        v = self.read(width)
        return v - (1 << width) if v >> (width - 1) else v

    @property
    def bits_left(self) -> int:
        return self._left


def pack_fields(values: np.ndarray, widths: np.ndarray) -> bytes:
    """Concatenate unsigned fields (each the low ``widths[i]`` bits of ``values[i]``, 1..64) MSB
    first and pad with zero bits to a byte; the vectorized twin of :class:`BitWriter`."""
    v = np.asarray(values, dtype=np.int64).astype(">u8")
    bits = np.unpackbits(v.view(np.uint8)).reshape(-1, 64)
    keep = np.arange(64)[None, :] >= 64 - np.asarray(widths, dtype=np.int64)[:, None]
    return np.packbits(bits[keep]).tobytes()


def mask_fields(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A bit per element of ``flags`` (first element first) as fields of at most 60 bits for :func:`pack_fields`."""
    flags = np.asarray(flags, dtype=np.int64)
    vals, widths = [], []
    for start in range(0, len(flags), 60):
        chunk = flags[start:start + 60]
        vals.append(int(chunk @ (1 << np.arange(len(chunk) - 1, -1, -1, dtype=np.int64))))
        widths.append(len(chunk))
    return np.array(vals, dtype=np.int64), np.array(widths, dtype=np.int64)


def signed_width(*values: int) -> int:
    """The fewest bits w >= 1 whose two's complement holds every value."""
    w = 1
    for v in values:
        need = (v if v >= 0 else ~v).bit_length() + 1
        if need > w:
            w = need
    return w


def key_blob_bytes(n_joints: int, q_: Quantization) -> int:
    """Length of a keyframe's joint blob: ceil(J * (2 + 3 * rot_bits) / 8)."""
    return (n_joints * (2 + 3 * q_.rot_bits) + 7) // 8


# --- the same, vectorized (the batch encoder's hot path; bit for bit the scalar versions) ------

_OTHERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
"""For a lattice index k, the other three component indices in increasing order."""

QMUL_INDEX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
QMUL_SIGN = np.array([[1, 1, 1, 1], [1, -1, -1, 1], [1, 1, -1, -1], [1, -1, 1, -1]], dtype=float)
"""conj(a) * b = sum over t of a[t] * QMUL_SIGN[o, t] * b[QMUL_INDEX[o, t]] for output component o,
the terms added in t order: the scalar formula's own order of operations, so the results are identical."""


def snap_rows(q: np.ndarray, prev_index: np.ndarray, step: float, vm: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`snap` of each row: (m, 4) quaternions (w, x, y, z) and (m,) previous indices (-1: none)
    -> ((m, 4) int64 lattice points (k, v0, v1, v2), (m, 4) their unit quaternions), bit for bit."""
    k, v, out = snap_columns(np.ascontiguousarray(np.asarray(q, dtype=float).T), np.asarray(prev_index), step, vm)
    points = np.empty((len(k), 4), dtype=np.int64)
    points[:, 0] = k
    points[:, 1:] = v.T
    return points, out.T


def snap_columns(q: np.ndarray, prev_index: np.ndarray, step: float, vm: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`snap` of each column of (4, m) quaternions (w, x, y, z) with (m,) previous indices
    (-1: none) -> (k (m,) int64 indices, v (3, m) int64 components, (4, m) unit quaternions), bit
    for bit. Components by rows, so every step is one whole-row numpy call (no per-element gathers)."""
    m = q.shape[1]
    ar = np.arange(m)
    a = np.abs(q)
    k_max = np.zeros(m, dtype=np.int64)  # the first largest, as list.index(max(...))
    best = a[0].copy()
    for i in (1, 2, 3):
        g = a[i] > best
        np.copyto(k_max, i, where=g)
        np.copyto(best, a[i], where=g)
    pk = np.maximum(prev_index, 0)
    a_pk = a.ravel().take(pk * m + ar)
    # keep the previous index when |q_pk| >= 1/2 and none of the other three is above 1/sqrt(2)
    n_above = np.count_nonzero(a > INV_SQRT2, axis=0) - (a_pk > INV_SQRT2)
    keep = (prev_index >= 0) & (a_pk >= 0.5) & (n_above == 0)
    k = np.where(keep, prev_index, k_max)
    kf = k * m + ar  # where q_k is in the flat (4, m) arrays
    o = np.empty((3, m))  # the other three components in increasing order
    np.copyto(o, q[1:])
    np.copyto(o[0], q[0], where=k >= 1)
    np.copyto(o[1], q[1], where=k >= 2)
    np.copyto(o[2], q[2], where=k >= 3)
    o *= np.where(q.ravel().take(kf) < 0, -1.0 / step, 1.0 / step)
    np.rint(o, out=o)  # round half to even, like round()
    np.maximum(o, -vm, out=o)
    np.minimum(o, vm, out=o)
    c = o * step
    c2 = c * c  # the sums below in component order, as the scalar code adds them
    out = np.empty((4, m))
    out[:3] = c  # slot j: c[j] left of k, c[j - 1] right of it, the recomputed one at k
    out[3] = c[2]
    np.copyto(out[1], c[0], where=k < 1)
    np.copyto(out[2], c[1], where=k < 2)
    out.ravel()[kf] = np.sqrt(np.maximum(0.0, 1.0 - ((c2[0] + c2[1]) + c2[2])))
    o2 = out * out
    out /= np.sqrt(((o2[0] + o2[1]) + o2[2]) + o2[3])
    return k, o.astype(np.int64), out


def pack_rows(values: np.ndarray, widths: np.ndarray) -> tuple[bytes, np.ndarray, np.ndarray]:
    """Pack each row of unsigned fields (R, F) (the low ``widths`` bits of ``values``, 0..64 bits;
    width 0 = no field) MSB first and pad it with zero bits to a byte, all rows at once.

    Returns (buffer, start, length): row i's bytes are ``buffer[start[i]:start[i] + length[i]]``,
    what :class:`BitWriter` gives for that row.
    """
    words, first_word, length = pack_row_words(values, widths)
    return words.astype(">u8").tobytes(), first_word << 3, length


def pack_row_words(values: np.ndarray, widths: np.ndarray, lead_words: int = 0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pack_rows` as 64-bit words (native uint64, each to be written big-endian), every row
    starting on a word after ``lead_words`` free (zero) words: (words, first_word, length bytes)."""
    widths = np.asarray(widths, dtype=np.int64)
    n_bits = widths.sum(axis=1)
    length = (n_bits + 7) >> 3
    words = ((length + 7) >> 3) + lead_words
    first_word = np.cumsum(words) - words + lead_words
    used = widths > 0
    w = widths[used]  # the fields row by row
    # a field's bit offset: the bits before it in all rows, less its row's predecessors', plus the row's start
    row_shift = (first_word << 6) - (np.cumsum(n_bits) - n_bits)
    o = np.cumsum(w) - w + np.repeat(row_shift, np.count_nonzero(used, axis=1))
    v = np.asarray(values, dtype=np.int64)[used].astype(np.uint64)
    v &= (np.uint64(1) << w.astype(np.uint64)) - np.uint64(1)
    word = o >> 6
    end = (o & 63) + w  # where the field ends inside its first word, bits; > 64: it runs into the next
    spill = end > 64
    head = (v >> np.maximum(end - 64, 0).astype(np.uint64)) << np.maximum(64 - end, 0).astype(np.uint64)
    out = np.zeros(int(words.sum()), dtype=np.uint64)
    if len(word):
        starts = np.flatnonzero(np.diff(word, prepend=-1))
        out[word[starts]] = np.bitwise_or.reduceat(head, starts)
        out[word[spill] + 1] |= v[spill] << (128 - end[spill]).astype(np.uint64)
    return out, first_word, length
