"""The frame encoder: every avatar of one tick quantized and packed in one call (SPEC 4 and 6).

:class:`BatchEncoder` keeps each avatar's stream state in arrays (the reconstruction a
client holds, the frame numbers, the last ``history`` frames) and encodes all avatars
of a tick at once: the delta selection and the bit packing are numpy over all avatars,
and only the section headers are written per avatar. The lattice walk (parents before
children) runs one of three ways, by the number of avatars in the call: one avatar at a
time in plain floats (:func:`_quantize_one`; for a few, numpy's per-call cost would
dominate), one tree level at a time over every (avatar, joint) of the level with the
level's world errors first computed as if every joint kept its value (:class:`_Walk`), or
for many avatars level by level on the state arrays themselves, the quaternion products
component by component (:func:`_walk_wide`: fewer bytes moved).
:class:`StreamEncoder` is the one-avatar face of it.

The output is byte for byte what the original one-joint-at-a-time encoder gives
(:mod:`avatar_server.wire.reference`, tested in tests/test_wire_encoder.py): the walk
does the same floating-point operations in the same order, only on arrays.

Quaternions are (w, x, y, z); times in seconds; positions in metres.
"""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np

from ..transforms import quat_from_matrix
from .codec import ABSOLUTE_CODE, _ages, _flags, pack_section
from .messages import AGE_UNKNOWN_MS, N_SENSORS, AvatarFrame
from .quantize import INV_SQRT2, QMUL_INDEX, QMUL_SIGN, Quantization, pack_row_words
from .sections import HEADER_WIDTH, place_headers, section_headers

DEFAULT_MAX_ERROR_M = 1e-3
"""The encoder's bound on every decoded joint's world position error (1 mm)."""

DEFAULT_HISTORY = 32
"""Frames an avatar's stream remembers, so a client that missed frames can get a delta from its last one."""

WALK_MIN_AVATARS = 8
"""From this many avatars in one call the lattice walk runs on arrays, one tree level at a time
(:class:`_Walk`, then from SPECULATE_AVATARS :func:`_walk_wide`); below it one avatar at a time
in plain floats (the packing is on arrays either way). At B = 8 10.6 M instructions per tick vs
11.9 M one at a time (wall time about equal: numpy's calls run fewer instructions per cycle); at
B = 6 9.4 vs 9.3 M."""

SECTIONS_MIN_AVATARS = 320
"""From this many avatars in one call the section headers are written on arrays
(:mod:`.sections`) into one buffer of the tick; below it one msgpack call per section (fewer
instructions up to about 350 avatars: 31.0 vs 32.9 M per tick at B = 100, 156.3 vs 151.2 M at 1000)."""

_GAP_WORDS = (HEADER_WIDTH + 7) // 8  # room for a section header before each blob in a tick's buffer

_WALKS_KEPT = 4  # _Walk objects kept, for the last batch sizes
_MASK_CHUNK = 60  # delta mask bits per packed field
_NO_FRAME = np.iinfo(np.int64).min  # an empty history slot
_VALID_BITS = 1 << np.arange(3, 3 + N_SENSORS, dtype=np.int64)  # flags bits 3-6: sensor 0-3 valid
_BAD_ROOT = "root_pos_m must be finite"
_BAD_TIME = "t_sensor_s and t_solve_s must be finite"
_BAD_POSTURE = "posture must be 0, 1 or 2 and kneel_style 0 or 1"


def _rows(v, n: int, width: int | None = None) -> list:
    """A per-avatar argument as n rows (one value, or one row of ``width``, given for all is repeated)."""
    a = np.asarray(v)
    shape = (n,) if width is None else (n, width)
    return np.broadcast_to(a, shape).tolist() if a.shape != shape else a.tolist()


def _shaped(v, shape: tuple, dtype=None) -> np.ndarray:
    """A per-avatar argument as an array of ``shape`` (one value given for all is broadcast; only
    then np.broadcast_to, which costs several microseconds a call)."""
    a = np.asarray(v, dtype=dtype)
    return a if a.shape == shape else np.broadcast_to(a, shape)


class Section:
    """One avatar's frame, encoded once for every client.

    key: the keyframe bytes; delta: the delta against frame - 1 (None for the
    first frame, or when it would not be smaller than the key).
    :meth:`bytes_for` picks what to send to a client whose last frame of this
    avatar was ``last_frame``: the delta, a delta from an older frame (built
    once and cached), or the key.
    """

    __slots__ = ("avatar_id", "frame", "key", "delta", "_encoder", "_cache")

    def __init__(self, avatar_id: int, frame: int, key: bytes, delta: bytes | None, encoder) -> None:
        self.avatar_id, self.frame, self.key, self.delta = avatar_id, frame, key, delta
        self._encoder = encoder  # anything with delta_between(base_frame, frame) -> bytes | None
        self._cache: dict[int, bytes] | None = None  # made on the first older-frame delta (most sections get none)

    def bytes_for(self, last_frame: int | None) -> bytes:
        """Section bytes for a client that holds ``last_frame`` of this avatar (None: nothing)."""
        if last_frame is None or last_frame >= self.frame:
            return self.key
        if last_frame == self.frame - 1:
            return self.delta if self.delta is not None else self.key
        cache = self._cache
        if cache is None:
            cache = self._cache = {}
        got = cache.get(last_frame)
        if got is None:
            d = self._encoder.delta_between(last_frame, self.frame)
            got = d if d is not None and len(d) < len(self.key) else self.key
            cache[last_frame] = got
        return got


def error_budget(skeleton, q_: Quantization, max_error_m: float) -> tuple[float, float, float]:
    """(theta_rad, longest root-to-joint bone path m, error bound m) of a skeleton (SPEC 4.4).

    Joints whose world orientation stays within theta of the truth keep every joint's
    world position within ``max_error_m``; raises ValueError when rot_bits cannot do it.
    """
    parents = [int(p) for p in skeleton.parents]
    path = [0.0] * len(parents)
    for j, p in enumerate(parents):
        if p >= 0:
            path[j] = path[p] + float(np.linalg.norm(skeleton.offsets_m[j]))
    longest = max(path) if path else 0.0
    budget = max_error_m - q_.max_root_error_m
    theta = budget / longest if longest > 0 else math.pi
    if theta <= q_.max_rotation_error_rad:
        raise ValueError(f"a {max_error_m * 1e3:.3g} mm bound over a {longest:.3f} m chain needs "
                         f"more than rot_bits={q_.rot_bits}")
    return theta, longest, q_.max_root_error_m + theta * longest


class AvatarStream:
    """One avatar's stream inside a :class:`BatchEncoder`: its error bound and frame numbers.

    Sections ask it for deltas from older frames; once the avatar is removed or
    reset it has none to give.
    """

    __slots__ = ("avatar_id", "theta_rad", "longest_path_m", "error_bound_m", "_cos_half", "_batch", "_row")

    def __init__(self, batch: BatchEncoder, row: int, avatar_id: int, skeleton, max_error_m: float) -> None:
        self.avatar_id = avatar_id
        self.theta_rad, self.longest_path_m, self.error_bound_m = error_budget(skeleton, batch.quantization,
                                                                               max_error_m)
        self._cos_half = math.cos(self.theta_rad / 2.0)
        self._batch, self._row = batch, row

    @property
    def last_frame(self) -> int | None:
        """The frame number last encoded (None until one is, and after a reset)."""
        b = self._batch
        if b._streams.get(self.avatar_id) is not self or not b._has_state[self._row]:
            return None
        return int(b._next_frame[self._row]) - 1

    def delta_between(self, base_frame: int, frame: int) -> bytes | None:
        """Delta section bytes from ``base_frame`` to ``frame``, or None if either is no longer remembered."""
        if self._batch._streams.get(self.avatar_id) is not self:
            return None
        return self._batch._delta_between(self._row, self.avatar_id, int(base_frame), int(frame))


class _Layout:
    """The lattice encoding of one joint tree: joints by depth (each tree level a contiguous
    block of the walk order) and the integer form of lattice points."""

    def __init__(self, parents: list[int], q_: Quantization) -> None:
        n = len(parents)
        depth = [0] * n
        for j, p in enumerate(parents):
            if p >= 0:
                depth[j] = depth[p] + 1
        self.order = np.argsort(np.array(depth, dtype=np.int64), kind="stable")  # walk position -> joint
        self.pos = np.empty(n, dtype=np.int64)  # joint -> walk position
        self.pos[self.order] = np.arange(n)
        self.pos_list = self.pos.tolist()
        self.order_list = self.order.tolist()
        has_child = [False] * n
        for p in parents:
            if p >= 0:
                has_child[p] = True
        # the tree in walk order, for the one-avatar walk
        self.walk_has_child = [has_child[j] for j in self.order.tolist()]
        self.walk_parents = [int(self.pos[parents[j]]) if parents[j] >= 0 else -1 for j in self.order.tolist()]
        # (start, stop, parents' walk positions (a slice when contiguous, None for roots), any child)
        self.blocks: list[tuple[int, int, slice | np.ndarray | None, bool]] = []
        start = 0
        for d in range(max(depth) + 1 if n else 0):
            stop = start + depth.count(d)
            if d == 0:
                par = None
            else:
                par = np.array(self.walk_parents[start:stop], dtype=np.int64)
                if np.array_equal(par, np.arange(par[0], par[0] + len(par))):
                    par = slice(int(par[0]), int(par[0]) + len(par))
            self.blocks.append((start, stop, par, any(self.walk_has_child[start:stop])))
            start = stop
        self.step, self.vm, self.bits = q_.step, q_.v_max, q_.rot_bits
        self.snap = _scalar_snap(q_.step, q_.v_max, q_.rot_bits)
        # for lattice index k, each component's weight in the point value: 0 for k's own, else 2 ** 2b,
        # 2 ** b, 1 for the other three in order
        self.field_weight = np.array([[0 if i == k else 1 << (2 - (i - (i > k))) * q_.rot_bits for i in range(4)]
                                      for k in range(4)], dtype=np.int64)
        self.key_width = kw = 2 + 3 * q_.rot_bits
        # keyframe blobs as 64-bit words: word i ORs fields key_field[i, s] (n = none) shifted right by
        # key_right[i, s], then left by key_left[i, s] (bits MSB first, as BitWriter writes them)
        self.key_bytes = (n * kw + 7) // 8
        n_words = (self.key_bytes + 7) // 8
        slots = [[f for f in range(n) if f * kw < 64 * (i + 1) and (f + 1) * kw > 64 * i] for i in range(n_words)]
        width = max((len(x) for x in slots), default=1)
        self.key_field = np.full((n_words, width), n, dtype=np.int64)
        self.key_right = np.zeros((n_words, width), dtype=np.uint64)
        self.key_left = np.zeros((n_words, width), dtype=np.uint64)
        for i, fields in enumerate(slots):
            for k, f in enumerate(fields):
                over = (f + 1) * kw - 64 * (i + 1)  # bits of the field past the word's end
                self.key_field[i, k] = f
                self.key_right[i, k], self.key_left[i, k] = max(over, 0), max(-over, 0)

    def key_blobs(self, vals: np.ndarray) -> tuple[bytes, int]:
        """Keyframe blobs (SPEC 6.2) of point values (J, B), wire order: (buffer, stride); avatar i's
        blob is ``buffer[i * stride:i * stride + key_bytes]``."""
        words = self.key_words(vals)
        return words.T.astype(">u8").tobytes(), 8 * words.shape[0]

    def key_words(self, vals: np.ndarray) -> np.ndarray:
        """Keyframe blobs of point values (J, B), wire order, as (words, B) native uint64, each
        word to be written big-endian."""
        v = np.concatenate([vals, np.zeros((1, vals.shape[1]), dtype=np.int64)]).astype(np.uint64)
        parts = (v[self.key_field] >> self.key_right[:, :, None]) << self.key_left[:, :, None]  # (words, slots, B)
        words = parts[:, 0]
        for k in range(1, parts.shape[1]):
            words = words | parts[:, k]
        return words

    def value(self, p) -> int:
        """A lattice point (k, v0, v1, v2) as one int: k << 3b | (v0 + V) << 2b | (v1 + V) << b | (v2 + V),
        the keyframe field of SPEC 6.2 (ordered as the points are, so equal values are equal points)."""
        b, vm = self.bits, self.vm
        return (p[0] << 3 * b) | ((p[1] + vm) << 2 * b) | ((p[2] + vm) << b) | (p[3] + vm)

    def values(self, pts: np.ndarray) -> np.ndarray:
        """:meth:`value` of (m, 4) points."""
        b, vm = self.bits, self.vm
        return (pts[:, 0] << 3 * b) | ((pts[:, 1] + vm) << 2 * b) | ((pts[:, 2] + vm) << b) | (pts[:, 3] + vm)


_TERMS = QMUL_INDEX.T.ravel()
_TERM_SIGN = QMUL_SIGN.T[:, :, None]


def _expand(q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(n, 4, B) -> (n, 4, 4, B) [joint, term, output, avatar]: the second factor of conj(a) * b,
    so that conj(a) * b = add.reduce(a[:, :, None] * _expand(b), axis=1) in the scalar formula's order."""
    n, _, nb = q.shape
    x = np.take(q, _TERMS, axis=1, out=None if out is None else out.reshape(n, 16, nb)).reshape(n, 4, 4, nb)
    x *= _TERM_SIGN
    return x


SCALAR_SNAPS = 16
"""Fewer joints than this to snap in a tree level of :class:`_Walk` are snapped one by one in plain
floats (at B = 8: 10.6 M instructions per tick, 11.9 M with 8, 10.8 M with 32)."""

SPECULATE_AVATARS = 64
"""Below this many avatars in one array walk (:class:`_Walk`) each level's world errors are
computed as if every joint kept its value (the keep test's dot product is their w) and fixed
where one is snapped (fewer numpy calls); from it :func:`_walk_wide` computes the dot products
alone first and the errors after the snaps, on the state arrays (fewer operations and copies)."""


def _floats(x: list[float]) -> np.ndarray:
    """A list of floats as a float64 array (struct reads each with PyFloat_AsDouble: a few times
    fewer instructions than numpy's or array's conversion of a list)."""
    return np.frombuffer(struct.pack(f"{len(x)}d", *x))


class _Walk:
    """The lattice walk of :func:`_quantize_one` for B avatars at once (fewer than
    SPECULATE_AVATARS), one tree level per step, with its arrays made once for that B (and each
    level's views of them).

    Per level: T = conj(E_p) * L for every (joint, avatar) of the level, then E = conj(T) * R as
    if every joint kept its R (its w is the keep test's dot), then the snaps: one by one in
    plain floats when few (their E put in place), else on arrays (and the level's E again).
    """

    def __init__(self, lay: _Layout, nb: int) -> None:
        self.lay, self.nb = lay, nb
        n = len(lay.order)
        self.lq = np.empty((n, 4, nb))  # walk order
        self.lx = np.empty((n, 4, 4, nb))
        self.rx = np.empty((n, 4, 4, nb))
        self.err = err = np.empty((n, 4, nb))
        self.t = t = np.empty((n, 4, nb))
        widest = max(z - a for a, z, _, _ in lay.blocks)
        prod = np.empty((widest, 4, 4, nb))
        absd = np.empty((widest, nb))
        mask = np.empty((widest, nb), dtype=bool)
        self.levels = []
        for a, z, par, _ in lay.blocks:
            w = z - a
            if par is None:
                ep, tv, take = None, self.lq[a:z], None
            else:
                take = par if isinstance(par, np.ndarray) else None
                ep = err[par] if take is None else np.empty((w, 4, nb))
                tv = t[a:z]
            e = err[a:z]
            self.levels.append((a, w, take, ep if ep is None else ep[:, :, None], ep, self.lx[a:z], self.rx[a:z],
                                tv, tv[:, :, None], e, e[:, 0], prod[:w], absd[:w], mask[:w]))

    def run(self, lq: np.ndarray, quats: np.ndarray, vals: np.ndarray, cos_half: np.ndarray) -> None:
        """lq: (B, J, 4) local quaternions (wire order); quats (J, 4, B) and vals (J, B): the kept
        quaternions and point values (:meth:`_Layout.value`; anything for an avatar without a
        reconstruction, but vals -1), replaced in place by the new ones, walk order. cos_half: (B,),
        inf for an avatar without a reconstruction (nothing passes the keep test)."""
        lay = self.lay
        shift, snap = 3 * lay.bits, lay.snap
        np.take(lq.transpose(1, 2, 0), lay.order, axis=0, out=self.lq)
        _expand(self.lq, self.lx)  # the second factor of T = conj(E_p) * L, every joint at once
        _expand(quats, self.rx)  # ... and of E = conj(T) * R for the kept R
        prev_v = vals.tolist()
        err = self.err
        at_j: list[np.ndarray] = []  # the scalar snaps' walk positions and avatars, by level
        at_b: list[np.ndarray] = []
        new_v: list[float] = []  # ... and their values and quaternions, written once at the end
        new_q: list[float] = []
        for a, w, take, ep3, ep, lx, rx, t, t3, e, d, prod, absd, mask in self.levels:
            if ep is not None:  # T = conj(E_p) * L
                if take is not None:
                    np.take(err, take, axis=0, out=ep)
                np.multiply(ep3, lx, out=prod)
                np.add.reduce(prod, axis=1, out=t)
            np.multiply(t3, rx, out=prod)  # E as if all were kept
            np.add.reduce(prod, axis=1, out=e)
            ji, bi = np.less(np.abs(d, out=absd), cos_half, out=mask).nonzero()
            m = len(ji)
            if m >= SCALAR_SNAPS:
                jw = ji + a
                vals[jw, bi], qs = _snap_dense(lay, t.transpose(1, 0, 2)[:, ji, bi], vals[jw, bi] >> shift)
                quats[jw, :, bi] = qs.T
                np.multiply(t3, _expand(quats[a:a + w]), out=prod)  # E = conj(T) * R
                np.add.reduce(prod, axis=1, out=e)
            elif m:  # snapped in plain floats, their E put in place
                jw = ji + a
                errs: list[float] = []
                for (tw, tx, ty, tz), j, b in zip(t[ji, :, bi].tolist(), jw.tolist(), bi.tolist(), strict=True):
                    v, r, ej = snap(tw, tx, ty, tz, prev_v[j][b] >> shift)
                    new_v.append(v)
                    new_q += r
                    errs += ej
                e[ji, :, bi] = _floats(errs).reshape(m, 4)
                at_j.append(jw)
                at_b.append(bi)
        if at_j:
            jw, bi = np.concatenate(at_j), np.concatenate(at_b)
            vals[jw, bi] = _floats(new_v)  # integral floats, exact
            quats[jw, :, bi] = _floats(new_q).reshape(len(jw), 4)


def _conj_mul(a, b, out, tmp: np.ndarray) -> None:
    """out = conj(a) * b for quaternions given as their 4 component arrays (w, x, y, z; any
    sequences of 4 arrays of one shape; tmp: a scratch array of that shape): the scalar
    formula's products and sums in its order, one numpy call each (so the same bits, with
    no (..., 4, 4) temporaries: fewer bytes moved for many avatars)."""
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    o0, o1, o2, o3 = out
    mul, add, sub = np.multiply, np.add, np.subtract
    mul(a0, b0, out=o0)  # w = a0 b0 + a1 b1 + a2 b2 + a3 b3
    add(o0, mul(a1, b1, out=tmp), out=o0)
    add(o0, mul(a2, b2, out=tmp), out=o0)
    add(o0, mul(a3, b3, out=tmp), out=o0)
    mul(a0, b1, out=o1)  # x = a0 b1 - a1 b0 - a2 b3 + a3 b2
    sub(o1, mul(a1, b0, out=tmp), out=o1)
    sub(o1, mul(a2, b3, out=tmp), out=o1)
    add(o1, mul(a3, b2, out=tmp), out=o1)
    mul(a0, b2, out=o2)  # y = a0 b2 + a1 b3 - a2 b0 - a3 b1
    add(o2, mul(a1, b3, out=tmp), out=o2)
    sub(o2, mul(a2, b0, out=tmp), out=o2)
    sub(o2, mul(a3, b1, out=tmp), out=o2)
    mul(a0, b3, out=o3)  # z = a0 b3 - a1 b2 + a2 b1 - a3 b0
    sub(o3, mul(a1, b2, out=tmp), out=o3)
    add(o3, mul(a2, b1, out=tmp), out=o3)
    sub(o3, mul(a3, b0, out=tmp), out=o3)


def _snap_dense(lay: _Layout, q: np.ndarray, prev_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`.quantize.snap` of each column of (4, m) quaternions with (m,) previous indices
    (-1: none) -> ((m,) point values (:meth:`_Layout.value`), (4, m) unit quaternions), bit for bit.

    All four components are rounded (the index's own is then replaced by the recomputed one):
    no gathers of the other three. Its square is zeroed before the sum of squares, which adds
    the other three in order as snap does (x + 0 is x).
    """
    step, vm, bits = lay.step, lay.vm, lay.bits
    q = np.ascontiguousarray(q)  # (and so every array below: their flat views are views)
    m = q.shape[1]
    col = np.arange(m)  # (flat indices into (4, m): component * m + col; cheaper than 2-D ones)
    a = np.abs(q)
    k = a.argmax(axis=0)  # the first largest, as list.index(max(...))
    pk = prev_k & 3  # (-1 -> 3, not kept below)
    a_pk = a.take(pk * m + col)
    # keep the previous index while |q_pk| >= 1/2 and none of the other three is above 1/sqrt(2)
    others_above = np.add.reduce(a > INV_SQRT2, axis=0) - (a_pk > INV_SQRT2)
    k = np.where((prev_k >= 0) & (a_pk >= 0.5) & (others_above == 0), pk, k)
    at_k = k * m + col
    v = q * np.where(q.take(at_k) < 0.0, -1.0 / step, 1.0 / step)
    np.rint(v, out=v)  # round half to even, like round()
    np.minimum(np.maximum(v, -vm, out=v), vm, out=v)
    r = v * step
    sq = r * r
    sq.reshape(-1)[at_k] = 0.0
    add_rows = np.add.reduce  # over axis 0: the rows added one after another, in order
    r.reshape(-1)[at_k] = np.sqrt(np.maximum(0.0, 1.0 - add_rows(sq, axis=0)))
    r /= np.sqrt(add_rows(np.multiply(r, r, out=sq), axis=0))
    # k << 3b | the other three (+ V) at 2b, b, 0
    fields = ((v.astype(np.int64) + vm) * lay.field_weight.take(k, axis=0).T).sum(axis=0)
    return fields + (k << 3 * bits), r


def _walk_wide(lay: _Layout, lq: np.ndarray, quats: np.ndarray, vals: np.ndarray, cols: np.ndarray,
               sel, cos_half: np.ndarray) -> None:
    """The lattice walk of :func:`_quantize_one` for many avatars at once, one tree level per step,
    on the encoder's state arrays themselves.

    lq: (B, J, 4) unit local quaternions, wire order; quats (J, 4, C) and vals (J, C): the
    state arrays (contiguous, walk order; -1 values for an avatar without a reconstruction),
    updated in place in the avatars' columns ``cols`` (B,) (``sel``: the same as a slice or
    index array); cos_half: (B,), inf for an avatar without a reconstruction.

    Per level: T = conj(E_p) * L, the keep test, the snaps on arrays (gathered by flat index),
    E = conj(T) * R; quaternion products component by component (:func:`_conj_mul`).
    """
    nb, n, cap, shift = len(cols), vals.shape[0], vals.shape[1], 3 * lay.bits
    lqw = lq.transpose(2, 1, 0).take(lay.order, axis=1)  # (4, J, B) walk order
    err = np.empty((4, n, nb))
    widest = max(z - a for a, z, _, _ in lay.blocks)
    tmp_all = np.empty((widest, nb))
    v_flat, q_flat = vals.reshape(-1), quats.reshape(-1)
    comp = (cap * np.arange(4))[:, None]  # a component's offset in quats' flat index
    for a, z, par, need_err in lay.blocks:
        w = z - a
        tmp = tmp_all[:w]
        r = quats[a:z, :, sel]
        if par is None:
            t = lqw[:, a:z]
        else:
            t = np.empty((4, w, nb))
            _conj_mul(err[:, par], lqw[:, a:z], t, tmp)
        d = np.add.reduce(t * r.transpose(1, 0, 2), axis=0)  # the keep test's dot, components in order
        at = np.flatnonzero(np.abs(d, out=d) < cos_half)
        if len(at):
            ji, bi = np.divmod(at, nb)
            flat = (ji + a) * cap + cols[bi]  # in vals; in quats: ((j * 4 + c) * cap + col)
            values, new = _snap_dense(lay, t.reshape(4, -1)[:, at], v_flat[flat] >> shift)
            v_flat[flat] = values
            q_flat[(ji + a) * (4 * cap) + cols[bi] + comp] = new
            if not isinstance(sel, slice):  # r was a copy
                r = quats[a:z, :, sel]
        if need_err:
            _conj_mul(t, r.transpose(1, 0, 2), err[:, a:z], tmp)


_ROUND = 1.5 * 2.0 ** 52
"""(x + _ROUND) - _ROUND is x rounded half to even, as round(x), for |x| < 2**51: the sum has no
fraction bits left (kept here as a float, so no int is made until the point value)."""


def _scalar_snap(step: float, vm: int, bits: int):
    """:func:`.quantize.snap` of one target in plain floats, with the rest of a joint's step of
    the walk: ``snap(tw, tx, ty, tz, k) -> (value, R, E)`` for a target quaternion T (w, x, y, z)
    and the kept index k (-1: none): the point value (:meth:`_Layout.value`, as an integral
    float), its unit quaternion R and the joint's world error E = conj(T) * R (4-tuples).

    The same floating-point operations as ``snap`` and the walks (so the same bits); a
    closure over the lattice constants, so that a call reads them as local variables.
    """
    pos_inv, neg_inv = 1.0 / step, -1.0 / step  # (+-1.0) / step, as snap divides
    vmf, nvm, edge, rnd = float(vm), -float(vm), INV_SQRT2, _ROUND
    s2, s1 = float(1 << 2 * bits), float(1 << bits)
    base = [float((k << 3 * bits) + vm * ((1 << 2 * bits) + (1 << bits) + 1)) for k in range(4)]  # k, each v + V

    def snap(tw: float, tx: float, ty: float, tz: float, k: int) -> tuple[float, tuple, tuple]:
        aw, ax, ay, az = abs(tw), abs(tx), abs(ty), abs(tz)
        # keep k while |T_k| >= 1/2 and no other component is above 1/sqrt(2), else the first largest
        if not (k == 0 and aw >= 0.5 and ax <= edge and ay <= edge and az <= edge
                or k == 1 and ax >= 0.5 and aw <= edge and ay <= edge and az <= edge
                or k == 2 and ay >= 0.5 and aw <= edge and ax <= edge and az <= edge
                or k == 3 and az >= 0.5 and aw <= edge and ax <= edge and ay <= edge):
            if aw >= ax and aw >= ay and aw >= az:
                k = 0
            elif ax >= ay and ax >= az:
                k = 1
            else:
                k = 2 if ay >= az else 3
        if k == 0:
            neg, o0, o1, o2 = tw < 0.0, tx, ty, tz
        elif k == 1:
            neg, o0, o1, o2 = tx < 0.0, tw, ty, tz
        elif k == 2:
            neg, o0, o1, o2 = ty < 0.0, tw, tx, tz
        else:
            neg, o0, o1, o2 = tz < 0.0, tw, tx, ty
        inv = neg_inv if neg else pos_inv
        v0, v1, v2 = o0 * inv + rnd - rnd, o1 * inv + rnd - rnd, o2 * inv + rnd - rnd
        v0 = vmf if v0 > vmf else nvm if v0 < nvm else v0
        v1 = vmf if v1 > vmf else nvm if v1 < nvm else v1
        v2 = vmf if v2 > vmf else nvm if v2 < nvm else v2
        c0, c1, c2 = v0 * step, v1 * step, v2 * step
        big = 1.0 - (c0 * c0 + c1 * c1 + c2 * c2)
        big = math.sqrt(big) if big > 0.0 else 0.0  # sqrt(max(0.0, big))
        if k == 0:
            q0, q1, q2, q3 = big, c0, c1, c2
        elif k == 1:
            q0, q1, q2, q3 = c0, big, c1, c2
        elif k == 2:
            q0, q1, q2, q3 = c0, c1, big, c2
        else:
            q0, q1, q2, q3 = c0, c1, c2, big
        norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        rw, rx, ry, rz = r = (q0 / norm, q1 / norm, q2 / norm, q3 / norm)
        return (base[k] + v0 * s2 + v1 * s1 + v2, r,
                (tw * rw + tx * rx + ty * ry + tz * rz, tw * rx - tx * rw - ty * rz + tz * ry,
                 tw * ry + tx * rz - ty * rw - tz * rx, tw * rz - tx * ry + ty * rx - tz * rw))

    return snap


def _quantize_one(lay: _Layout, lq: list, prev_v: list | None, prev_q: list | None,
                  cos_half: float) -> tuple[list, list, list]:
    """New point values (:meth:`_Layout.value`) and quaternions of one avatar, in walk order
    (parents before children; lists of J, quaternions as 4 floats), and the walk positions
    snapped (in order; only these can have a new value). lq: J unit local quaternions in wire
    order; prev_v, prev_q: the reconstruction (walk order), None for none.

    For joint j with parent p, E_p = W_p^-1 * What_p is the parent's world error; the
    target T_j = E_p^-1 * L_j makes What_j = W_j exactly; a kept value R gives
    E_j = T_j^-1 * R (quaternions (w, x, y, z)).
    """
    snap, shift = lay.snap, 3 * lay.bits
    n = len(lq)
    if prev_q is None:  # nothing to keep: every joint snapped from scratch
        prev_v, prev_q, cos_half = [-1] * n, [(0.0, 0.0, 0.0, 0.0)] * n, math.inf
    vals, quats = list(prev_v), list(prev_q)  # kept joints keep theirs
    err: list = []  # E of each joint so far (None for a kept leaf: no child reads it)
    append = err.append
    snapped: list[int] = []
    j = 0
    for (lw, lx, ly, lz), p, (rw, rx, ry, rz), has_child in zip(map(lq.__getitem__, lay.order_list), lay.walk_parents,
                                                                prev_q, lay.walk_has_child, strict=True):
        if p < 0:
            tw, tx, ty, tz = lw, lx, ly, lz
        else:  # T = conj(E_p) * L
            ew, ex, ey, ez = err[p]
            tw = ew * lw + ex * lx + ey * ly + ez * lz
            tx = ew * lx - ex * lw - ey * lz + ez * ly
            ty = ew * ly + ex * lz - ey * lw - ez * lx
            tz = ew * lz - ex * ly + ey * lx - ez * lw
        dot = tw * rw + tx * rx + ty * ry + tz * rz  # also E's w when kept
        if abs(dot) < cos_half:
            v, quats[j], e = snap(tw, tx, ty, tz, vals[j] >> shift)
            vals[j] = int(v)
            append(e)
            snapped.append(j)
        elif has_child:  # E = conj(T) * R
            append((dot, tw * rx - tx * rw - ty * rz + tz * ry,
                    tw * ry + tx * rz - ty * rw - tz * rx, tw * rz - tx * ry + ty * rx - tz * rw))
        else:
            append(None)
        j += 1
    return vals, quats, snapped


class BatchEncoder:
    """Encode many avatars' frames per tick in one call, each once for all clients (SPEC 4 and 6).

    All avatars share one joint tree (``parents``); each has its own skeleton
    (so its own error budget), stream and frame numbers: :meth:`add`,
    :meth:`reset` (the next frame is a keyframe only), :meth:`remove`.

    Each joint's target is its world rotation expressed under the *reconstructed*
    parent (so errors never pile up down a chain); a joint is resent only when the
    kept value's world orientation error would exceed theta (:func:`error_budget`),
    which bounds every joint's world position error by ``max_error_m``. Fingers and
    still joints are therefore skipped in deltas while they stay within the bound.

    State per avatar (a row): the reconstruction (point values and their quaternions,
    walk order, avatar axis last), the root integers, the next frame number, and a ring
    of the last ``history`` frames' point values and section fields.
    """

    def __init__(self, parents, quantization: Quantization | None = None,
                 max_error_m: float = DEFAULT_MAX_ERROR_M, history: int = DEFAULT_HISTORY) -> None:
        self.quantization = q_ = quantization or Quantization()
        self.parents = tuple(int(p) for p in parents)
        if any(p >= j for j, p in enumerate(self.parents)):
            raise ValueError("skeleton parents must come before their children")
        self.n_joints = n = len(self.parents)
        self.max_error_m = float(max_error_m)
        self._history_len = h = max(1, int(history))
        self._lay = _Layout(list(self.parents), q_)
        # the delta mask as fields of at most 60 bits: the bit weight of each joint in its field
        chunks = [(s, min(n, s + _MASK_CHUNK)) for s in range(0, n, _MASK_CHUNK)]
        self._mask_weight = np.zeros((n, len(chunks)), dtype=np.int64)
        for c, (s, e) in enumerate(chunks):
            self._mask_weight[s:e, c] = 1 << np.arange(e - s - 1, -1, -1, dtype=np.int64)
        self._mask_width = np.array([e - s for s, e in chunks], dtype=np.int64)
        self._pack = msgpack.Packer(use_bin_type=True).pack
        self._streams: dict[int, AvatarStream] = {}
        self._free: list[int] = []
        self._lists: dict[int, tuple[list, list]] = {}  # row -> its reconstruction as lists, newer than the arrays
        self._walks: dict[int, _Walk] = {}  # batch size -> its array walk
        cap = 0
        self._has_state = np.zeros(cap, dtype=bool)
        self._next_frame = np.zeros(cap, dtype=np.int64)
        self._cos_half = np.zeros(cap)
        self._vals = np.zeros((n, cap), dtype=np.int64)  # walk order
        self._quats = np.zeros((n, 4, cap))  # walk order
        self._root = np.zeros((cap, 3), dtype=np.int64)
        self._hist_frame = np.full((cap, h), _NO_FRAME, dtype=np.int64)
        self._hist_vals = np.zeros((cap, h, n), dtype=np.int64)  # wire order
        self._hist_root = np.zeros((cap, h, 3), dtype=np.int64)
        self._hist_head = np.zeros((cap, h, 3))  # t_sensor_s, solve_us, flags (exact in float64)
        self._hist_ages = np.zeros((cap, h, N_SENSORS), dtype=np.uint8)

    # --- streams ------------------------------------------------------------------------------

    def __contains__(self, avatar_id: int) -> bool:
        return int(avatar_id) in self._streams

    def stream(self, avatar_id: int) -> AvatarStream:
        return self._streams[int(avatar_id)]

    @property
    def streams(self) -> dict[int, AvatarStream]:
        return dict(self._streams)

    def add(self, avatar_id: int, skeleton, first_frame: int = 1) -> AvatarStream:
        """Start an avatar's stream (its first frame is a keyframe only, numbered ``first_frame``)."""
        aid = int(avatar_id)
        if aid in self._streams:
            raise ValueError(f"avatar {aid} already has a stream; remove it first")
        if tuple(int(p) for p in skeleton.parents) != self.parents:
            raise ValueError(f"avatar {aid}: its skeleton's joint tree differs from this encoder's")
        s = AvatarStream(self, -1, aid, skeleton, self.max_error_m)
        if not self._free:
            self._grow()
        s._row = row = self._free.pop()
        self._streams[aid] = s
        self._cos_half[row] = s._cos_half
        self._next_frame[row] = int(first_frame)
        self._clear(row)
        return s

    def remove(self, avatar_id: int) -> None:
        s = self._streams.pop(int(avatar_id), None)
        if s is not None:
            self._clear(s._row)
            self._free.append(s._row)

    def reset(self, avatar_id: int) -> None:
        """Forget an avatar's reconstruction: its next frame is encoded from scratch (its delta is None)."""
        self._clear(self._streams[int(avatar_id)]._row)

    def _clear(self, row: int) -> None:
        self._lists.pop(row, None)
        self._has_state[row] = False
        self._hist_frame[row] = _NO_FRAME

    def _grow(self) -> None:
        old = len(self._has_state)
        cap = max(8, 2 * old)
        for name in ("_has_state", "_next_frame", "_cos_half", "_root", "_hist_frame", "_hist_vals", "_hist_root",
                     "_hist_head", "_hist_ages"):
            a = getattr(self, name)
            grown = np.full((cap,) + a.shape[1:], _NO_FRAME if name == "_hist_frame" else 0, dtype=a.dtype)
            grown[:old] = a
            setattr(self, name, grown)
        for name in ("_vals", "_quats"):  # avatar axis last
            a = getattr(self, name)
            grown = np.zeros(a.shape[:-1] + (cap,), dtype=a.dtype)
            grown[..., :old] = a
            setattr(self, name, grown)
        self._free.extend(range(cap - 1, old - 1, -1))

    # --- encoding -----------------------------------------------------------------------------

    def encode_frames(self, avatar_ids, frames: list[AvatarFrame]) -> list[Section]:
        """:meth:`encode` from one :class:`AvatarFrame` per avatar."""
        ids = [int(a) for a in avatar_ids]
        if len(ids) == 1 and len(frames) == 1 and ids[0] in self._streams:
            f = frames[0]
            lq = self._local_quats(ids, np.asarray(f.local_quat, dtype=float)[None])[0]
            return [self._encode_one(self._streams[ids[0]], lq, f.root_pos_m, f.t_sensor_s, f.t_solve_s, f.posture,
                                     f.kneel_style, f.sensor_valid, f.sensor_age_ms)]
        return self.encode(ids, np.array([f.local_quat for f in frames], dtype=float),
                           np.array([f.root_pos_m for f in frames], dtype=float),
                           [f.t_sensor_s for f in frames], [f.t_solve_s for f in frames],
                           [f.posture for f in frames], [f.kneel_style for f in frames],
                           [tuple(f.sensor_valid) for f in frames], [tuple(f.sensor_age_ms) for f in frames])

    def encode(self, avatar_ids, local_quat, root_pos_m, t_sensor_s, t_solve_s, posture=0, kneel_style=0,
               sensor_valid=True, sensor_age_ms=0.0) -> list[Section]:
        """Quantize one frame of each avatar against its reconstruction; one :class:`Section` each.

        avatar_ids: B distinct avatars with streams; local_quat: (B, J, 4) local rotations
        (w, x, y, z) or (B, J, 3, 3) matrices; root_pos_m: (B, 3); t_sensor_s, t_solve_s:
        (B,) seconds (or one value for all); posture (0 standing, 1 knee-bending, 2
        knee-on-ground), kneel_style (0 medical, 1 firing): (B,); sensor_valid (B, 4) bool
        and sensor_age_ms (B, 4) ms, per sensor in Role order. Bad input raises ValueError
        naming the avatar, and changes no state.
        """
        ids = [int(a) for a in avatar_ids]
        nb = len(ids)
        if nb == 0:
            return []
        if len(set(ids)) != nb:
            raise ValueError("an avatar appears twice in one encode call")
        missing = [a for a in ids if a not in self._streams]
        if missing:
            raise ValueError(f"avatar {missing[0]} has no stream in this encoder")
        streams = [self._streams[a] for a in ids]
        lq = self._local_quats(ids, local_quat)
        if nb == 1:  # all in plain Python: numpy's per-call cost is larger than one avatar's work
            return [self._encode_one(streams[0], lq[0], *(r[0] for r in (
                _rows(root_pos_m, 1, 3), _rows(t_sensor_s, 1), _rows(t_solve_s, 1), _rows(posture, 1),
                _rows(kneel_style, 1), _rows(sensor_valid, 1, N_SENSORS), _rows(sensor_age_ms, 1, N_SENSORS))))]
        rows = [s._row for s in streams]
        root, t_sensor, solve_us, flags, ages = self._headers(ids, root_pos_m, t_sensor_s, t_solve_s, posture,
                                                              kneel_style, sensor_valid, sensor_age_ms)
        # rows as a slice when they are consecutive (the usual case), else an index array
        r0 = rows[0]
        sel = slice(r0, r0 + nb) if rows == list(range(r0, r0 + nb)) else np.array(rows, dtype=np.int64)
        root_i = np.rint(root / self.quantization.root_step_m).astype(np.int64)
        has = self._has_state[sel]
        d = np.flatnonzero(has)
        pos = self._lay.pos
        if nb >= WALK_MIN_AVATARS:
            self._flush_lists()
        if self._lists and len(d):  # each delta's base: (J, D) wire order
            base = np.array([self._lists[rows[i]][0] if rows[i] in self._lists else self._vals[:, rows[i]]
                             for i in d.tolist()], dtype=np.int64).reshape(len(d), -1).T[pos]
        else:
            base = self._vals[:, sel][pos][:, d]
        base_root = self._root[sel][d]
        vals = self._quantize(sel, rows, has, lq)[pos]  # (J, B) wire order
        frames = self._next_frame[sel].copy()
        # history
        self._root[sel] = root_i
        self._has_state[sel] = True
        self._next_frame[sel] += 1
        at = (np.array(rows, dtype=np.int64), frames % self._history_len)
        self._hist_frame[at] = frames
        self._hist_vals[at] = vals.T
        self._hist_root[at] = root_i
        self._hist_head[at] = np.column_stack([t_sensor, solve_us, flags])
        self._hist_ages[at] = ages
        # blobs: the keyframes, then the deltas of the avatars that have a previous frame
        if nb >= SECTIONS_MIN_AVATARS:
            return self._array_sections(ids, streams, frames, t_sensor, solve_us, flags, ages, root_i,
                                        d, root_i[d] - base_root, vals, base)
        keys = self._lay.key_blobs(vals)
        words, first, length = self._delta_blobs(base, vals[:, d])
        deltas = (words.astype(">u8").tobytes(), first << 3, length)
        return self._sections(ids, streams, frames, t_sensor, solve_us, flags, ages, root_i,
                              d, root_i[d] - base_root, keys, deltas)

    def _array_sections(self, ids, streams, frames, t_sensor, solve_us, flags, ages, root_i, d, droot, vals,
                        base) -> list[Section]:
        """The sections of one call (B >= SECTIONS_MIN_AVATARS): every keyframe and delta written
        into one buffer, each blob after room for its header (:mod:`.sections`); one slice each.

        vals: (J, B) new point values, base: (J, D) the deltas' base values (wire order); d: (D,)
        the avatars with a delta; droot: (D, 3) their root differences.
        """
        nb, nd, gap = len(ids), len(d), _GAP_WORDS
        key_words = self._lay.key_words(vals)  # (words, B)
        slot = gap + key_words.shape[0]  # words per keyframe
        delta_words, delta_first, delta_len = self._delta_blobs(base, vals[:, d], gap)
        buf = np.empty(8 * (nb * slot + len(delta_words)), dtype=np.uint8)
        words = buf.view(">u8")
        words[:nb * slot].reshape(nb, slot)[:, gap:] = key_words.T
        words[nb * slot:] = delta_words
        # the headers: B keyframes, then D deltas
        every = np.concatenate([np.arange(nb), d])
        ints = np.empty((nb + nd, 6), dtype=np.int64)
        ints[:, 0] = np.array(ids, dtype=np.int64)[every]
        ints[:, 1] = frames[every]
        ints[:, 2] = solve_us[every]
        ints[:nb, 3:] = root_i
        ints[nb:, 3:] = droot
        back = np.zeros(nb + nd, dtype=np.int64)
        back[nb:] = 1
        blob_len = np.concatenate([np.full(nb, self._lay.key_bytes, dtype=np.int64), delta_len])
        blob_start = np.concatenate([np.arange(gap, nb * slot, slot), delta_first + nb * slot]) << 3
        h, keep = section_headers(ints, back, t_sensor[every], flags[every], ages[every], blob_len)
        first = place_headers(buf, blob_start, h, keep)
        end = blob_start + blob_len
        size = end - first
        small = size[nb:] < size[:nb][d]  # a delta only when smaller than its keyframe
        data = buf.tobytes()
        first_l, end_l = first.tolist(), end.tolist()
        keys = [data[a:z] for a, z in zip(first_l[:nb], end_l[:nb], strict=True)]
        deltas: list[bytes | None] = [None] * nb
        for i, a, z in zip(d[small].tolist(), first[nb:][small].tolist(), end[nb:][small].tolist(), strict=True):
            deltas[i] = data[a:z]
        return list(map(Section, ids, frames.tolist(), keys, deltas, streams))

    def _sections(self, ids, streams, frames, t_sensor, solve_us, flags, ages, root_i, d, droot, keys, deltas):
        pack = self._pack
        ages_b = ages.tobytes()
        kbuf, stride = keys
        kn = self._lay.key_bytes
        buf, start, length = deltas
        stop = (start + length).tolist()
        start = start.tolist()
        delta_row = dict(zip(d.tolist(), zip(start, stop, droot.tolist(), strict=True), strict=True))
        out = []
        append, get = out.append, delta_row.get
        k0 = a0 = 0
        for i, aid, fr, ts, su, fl, rt, st in zip(
                range(len(ids)), ids, frames.tolist(), t_sensor.tolist(), solve_us.tolist(), flags.tolist(),
                root_i.tolist(), streams, strict=True):
            ag = ages_b[a0:a0 + N_SENSORS]
            key = pack([aid, fr, 0, ts, su, fl, ag, rt, kbuf[k0:k0 + kn]])
            k0 += stride
            a0 += N_SENSORS
            delta = None
            got = get(i)
            if got is not None:
                b0, b1, dr = got
                delta = pack([aid, fr, 1, ts, su, fl, ag, dr, buf[b0:b1]])
                if len(delta) >= len(key):
                    delta = None
            append(Section(aid, fr, key, delta, st))
        return out

    def _local_quats(self, ids: list[int], local_quat) -> np.ndarray:
        """(B, J, 4) unit local quaternions from the call's rotations (checked, normalised)."""
        nb, n = len(ids), self.n_joints
        lq = np.asarray(local_quat, dtype=float)
        if lq.shape == (nb, n, 3, 3):
            lq = quat_from_matrix(lq)
        if lq.shape != (nb, n, 4):
            raise ValueError(f"local_quat must be a finite ({nb}, {n}, 4) array, not {lq.shape}")
        if not np.isfinite(lq).all():
            bad = int(np.argmin(np.isfinite(lq).all(axis=(1, 2))))
            raise ValueError(f"avatar {ids[bad]}: local_quat must be a finite ({n}, 4) array")
        sq = lq * lq  # the norm as np.linalg.norm sums it: the components in order
        return lq / np.sqrt(sq[..., 0] + sq[..., 1] + sq[..., 2] + sq[..., 3])[..., None]

    def _headers(self, ids, root_pos_m, t_sensor_s, t_solve_s, posture, kneel_style, sensor_valid, sensor_age_ms):
        """Check one call's per-avatar fields, all at once: (root_m, t_sensor_s, solve_us, flags, ages)."""
        nb = len(ids)

        def check(ok: np.ndarray, what: str) -> None:
            if not ok.all():
                raise ValueError(f"avatar {ids[int(np.argmin(ok))]}: {what}")

        root = np.asarray(root_pos_m, dtype=float).reshape(nb, 3)
        t_sensor = _shaped(t_sensor_s, (nb,), float)
        t_solve = _shaped(t_solve_s, (nb,), float)
        check(np.isfinite(root).all(axis=1), _BAD_ROOT)
        check(np.isfinite(t_sensor) & np.isfinite(t_solve), _BAD_TIME)
        posture = _shaped(posture, (nb,))
        style = _shaped(kneel_style, (nb,))
        check((posture >= 0) & (posture <= 2) & (posture == posture.astype(np.int64)) & ((style == 0) | (style == 1)),
              _BAD_POSTURE)
        valid = _shaped(sensor_valid, (nb, N_SENSORS), bool)
        flags = posture.astype(np.int64) | (style.astype(np.int64) << 2) | (valid @ _VALID_BITS)
        age = _shaped(sensor_age_ms, (nb, N_SENSORS), float)
        # 255 for never seen, non-finite or 255 ms and older, else the rounded age, at least 0 (as _ages)
        age = np.rint(np.where(np.isfinite(age), age, float(AGE_UNKNOWN_MS)))
        ages = np.minimum(np.maximum(age, 0.0), float(AGE_UNKNOWN_MS)).astype(np.uint8)
        solve_us = np.rint((t_solve - t_sensor) * 1e6).astype(np.int64)
        return root, t_sensor, solve_us, flags, ages

    def _encode_one(self, st: AvatarStream, lq: np.ndarray, root_m, t_sensor, t_solve, posture, style, valid,
                    age_ms) -> Section:
        """One avatar's frame in plain Python (for few avatars a call: numpy's per-call cost would dominate)."""
        aid, row, lay = st.avatar_id, st._row, self._lay
        root_m = np.asarray(root_m, dtype=float).reshape(3)
        t_sensor, t_solve = float(t_sensor), float(t_solve)
        if not np.isfinite(root_m).all():
            raise ValueError(f"avatar {aid}: {_BAD_ROOT}")
        if not (math.isfinite(t_sensor) and math.isfinite(t_solve)):
            raise ValueError(f"avatar {aid}: {_BAD_TIME}")
        if posture not in (0, 1, 2) or style not in (0, 1):
            raise ValueError(f"avatar {aid}: {_BAD_POSTURE}")
        flags = _flags(int(posture), int(style), tuple(bool(v) for v in valid))
        ages = _ages(tuple(age_ms))
        solve_us = int(round((t_solve - t_sensor) * 1e6))
        root = [int(v) for v in np.rint(root_m / self.quantization.root_step_m)]
        has = bool(self._has_state[row])
        prev_w = prev_q = None
        if has:
            prev_w, prev_q = self._lists.get(row) or (self._vals[:, row].tolist(), self._quats[:, :, row].tolist())
        vals_w, quats_w, snapped = _quantize_one(lay, lq.tolist(), prev_w, prev_q,
                                                 float(self._cos_half[row]))
        self._lists[row] = (vals_w, quats_w)
        pos = lay.pos_list
        vals = [vals_w[p] for p in pos]
        frame = int(self._next_frame[row])
        prev_root = self._root[row].tolist()
        self._root[row] = root
        self._has_state[row] = True
        self._next_frame[row] = frame + 1
        slot = frame % self._history_len
        self._hist_frame[row, slot] = frame
        self._hist_vals[row, slot] = vals
        self._hist_root[row, slot] = root
        self._hist_head[row, slot] = (t_sensor, solve_us, flags)
        self._hist_ages[row, slot] = tuple(ages)
        pack = self._pack
        key = pack([aid, frame, 0, t_sensor, solve_us, flags, ages, root, self._key_blob(vals)])
        delta = None
        if has:
            order = lay.order_list
            blob = self._delta_blob(vals_w, prev_w, sorted(order[j] for j in snapped if vals_w[j] != prev_w[j]))
            delta = pack([aid, frame, 1, t_sensor, solve_us, flags, ages,
                          [root[0] - prev_root[0], root[1] - prev_root[1], root[2] - prev_root[2]], blob])
            if len(delta) >= len(key):
                delta = None
        return Section(aid, frame, key, delta, st)

    def _key_blob(self, vals: list[int]) -> bytes:
        """The keyframe blob (SPEC 6.2) of one avatar's point values (wire order), in Python ints."""
        kw, acc = self._lay.key_width, 0
        for v in vals:
            acc = (acc << kw) | v
        bits = kw * len(vals)
        return (acc << (-bits % 8)).to_bytes((bits + 7) // 8, "big")

    def _delta_blob(self, new: list[int], base: list[int], changed: list[int]) -> bytes:
        """The delta blob (SPEC 6.3) from one avatar's point values ``base`` to ``new`` (walk order),
        in Python ints: the fewest bits for each changed joint's differences, absolute when its index
        changes or they need more than 15 bits. changed: the wire positions whose values differ, in order."""
        lay = self._lay
        b, kw, pos, top = lay.bits, lay.key_width, lay.pos_list, len(new) - 1
        s0, s1, s3, m = 2 * b, b, 3 * b, (1 << b) - 1
        mask = body = n_body = 0
        for i in changed:
            v, u = new[pos[i]], base[pos[i]]
            mask |= 1 << (top - i)
            if v >> s3 == u >> s3:
                d0, d1, d2 = ((v >> s0) & m) - ((u >> s0) & m), ((v >> s1) & m) - ((u >> s1) & m), (v & m) - (u & m)
                # d ^ (d >> 63) is d, or ~d when negative: the widest one's bits, + 1 for the sign
                w = ((d0 ^ (d0 >> 63)) | (d1 ^ (d1 >> 63)) | (d2 ^ (d2 >> 63))).bit_length() + 1
                if w <= ABSOLUTE_CODE:
                    f = (1 << w) - 1
                    body = (body << (4 + 3 * w)) | ((w - 1) << 3 * w) | ((d0 & f) << 2 * w) | ((d1 & f) << w) | (d2 & f)
                    n_body += 4 + 3 * w
                    continue
            body = (body << (4 + kw)) | (ABSOLUTE_CODE << kw) | v
            n_body += 4 + kw
        bits = len(new) + n_body
        return ((((mask << n_body) | body)) << (-bits % 8)).to_bytes((bits + 7) // 8, "big")

    def _quantize(self, sel, rows: list[int], has: np.ndarray, lq: np.ndarray) -> np.ndarray:
        """Quantize (B, J, 4) local rotations against the reconstruction and keep the result as
        the new one; the new point values, (J, B) in walk order."""
        lay = self._lay
        if len(rows) < WALK_MIN_AVATARS:  # one avatar at a time, its reconstruction kept as lists
            out = np.empty((self.n_joints, len(rows)), dtype=np.int64)
            lq_rows = lq.tolist()
            for b, row in enumerate(rows):
                prev = None
                if has[b]:
                    prev = self._lists.get(row) or (self._vals[:, row].tolist(), self._quats[:, :, row].tolist())
                v, q, _ = _quantize_one(lay, lq_rows[b], *(prev or (None, None)), float(self._cos_half[row]))
                self._lists[row] = (v, q)
                out[:, b] = v
            return out
        cos_half = self._cos_half[sel]
        if not has.all():  # no reconstruction: nothing passes the keep test, and no index to keep
            cos_half = np.where(has, cos_half, np.inf)
        if len(rows) >= SPECULATE_AVATARS:
            cols = np.array(rows, dtype=np.int64)
            if not has.all():
                self._vals[:, cols[~has]] = -1
            _walk_wide(lay, lq, self._quats, self._vals, cols, sel, cos_half)
            return self._vals[:, sel]
        quats, vals = self._quats[:, :, sel], self._vals[:, sel]  # updated in place (copies for index rows)
        if not has.all():
            vals[:, ~has] = -1
        self._walk(len(rows)).run(lq, quats, vals, cos_half)
        if not isinstance(sel, slice):
            self._quats[:, :, sel] = quats
            self._vals[:, sel] = vals
        return vals

    def _walk(self, nb: int) -> _Walk:
        """The array walk for ``nb`` avatars (the last few sizes' kept, so a steady batch makes its arrays once)."""
        walk = self._walks.pop(nb, None) or _Walk(self._lay, nb)
        self._walks[nb] = walk  # the most recent last
        while len(self._walks) > _WALKS_KEPT:
            del self._walks[next(iter(self._walks))]
        return walk

    def _flush_lists(self) -> None:
        """The reconstructions kept as lists (one avatar at a time) back into the arrays."""
        for row, (v, q) in self._lists.items():
            self._vals[:, row] = v
            self._quats[:, :, row] = q
        self._lists.clear()

    def _delta_blobs(self, base: np.ndarray, new: np.ndarray, lead_words: int = 0):
        """Delta blobs (SPEC 6.3) from point values ``base`` to ``new`` (J, D), wire order, packed
        together: (words, first_word, length) as :func:`pack_row_words` gives them."""
        n, nd = self.n_joints, base.shape[1]
        nc, kw, b = len(self._mask_width), self._lay.key_width, self._lay.bits
        changed = (base != new).T  # (D, J)
        values = np.zeros((nd, nc + n), dtype=np.int64)
        widths = np.zeros((nd, nc + n), dtype=np.int64)
        values[:, :nc] = changed.astype(np.int64) @ self._mask_weight
        widths[:, :nc] = self._mask_width
        # the changed joints' fields only (about a third of them in a delta)
        base, new = base.T[changed], new.T[changed]
        mask = (1 << b) - 1
        dv = [((new >> s) & mask) - ((base >> s) & mask) for s in (2 * b, b, 0)]
        mag = (dv[0] ^ (dv[0] >> 63)) | (dv[1] ^ (dv[1] >> 63)) | (dv[2] ^ (dv[2] >> 63))
        w = np.frexp(mag.astype(float))[1].astype(np.int64) + 1  # the fewest two's-complement bits
        absolute = ((base >> 3 * b) != (new >> 3 * b)) | (w > ABSOLUTE_CODE)
        w[absolute] = 1
        m = (1 << w) - 1
        diff = ((w - 1) << 3 * w) | ((dv[0] & m) << 2 * w) | ((dv[1] & m) << w) | (dv[2] & m)
        values[:, nc:][changed] = np.where(absolute, (ABSOLUTE_CODE << kw) | new, diff)
        widths[:, nc:][changed] = np.where(absolute, 4 + kw, 4 + 3 * w)
        return pack_row_words(values, widths, lead_words)

    def _delta_between(self, row: int, aid: int, base_frame: int, frame: int) -> bytes | None:
        h = self._history_len
        sb, sf = base_frame % h, frame % h

        def remembered() -> bool:
            return self._hist_frame[row, sb] == base_frame and self._hist_frame[row, sf] == frame

        if base_frame >= frame or not remembered():
            return None
        # copies, then the frame numbers again: the solve thread may be writing the next frame over one
        # of these slots meanwhile (it writes a slot's frame number first, then its contents)
        base, new = self._hist_vals[row, sb].copy(), self._hist_vals[row, sf].copy()
        head, ages = self._hist_head[row, sf].tolist(), self._hist_ages[row, sf].tobytes()
        droot = (self._hist_root[row, sf] - self._hist_root[row, sb]).tolist()
        if not remembered():
            return None
        words, _, length = self._delta_blobs(base[:, None], new[:, None])
        t_sensor, solve_us, flags = head
        return pack_section(aid, frame, frame - base_frame, t_sensor, int(solve_us), int(flags), ages, tuple(droot),
                            words.astype(">u8").tobytes()[:length[0]])


class StreamEncoder:
    """Encode one avatar's frames, each once for all clients: a :class:`BatchEncoder` of one.

    ``theta_rad``, ``longest_path_m`` and ``error_bound_m`` are its error budget
    (:func:`error_budget`); ``reset`` makes the next frame a keyframe only.
    """

    def __init__(self, skeleton, avatar_id: int, quantization: Quantization | None = None,
                 max_error_m: float = DEFAULT_MAX_ERROR_M, history: int = DEFAULT_HISTORY,
                 first_frame: int = 1) -> None:
        self.avatar_id = int(avatar_id)
        self._batch = BatchEncoder(skeleton.parents, quantization, max_error_m, history)
        self._stream = self._batch.add(self.avatar_id, skeleton, first_frame)
        self.quantization = self._batch.quantization
        self.n_joints = self._batch.n_joints
        self.theta_rad = self._stream.theta_rad
        self.longest_path_m = self._stream.longest_path_m
        self.error_bound_m = self._stream.error_bound_m

    @property
    def last_frame(self) -> int | None:
        return self._stream.last_frame

    def reset(self) -> None:
        """Forget the reconstruction: the next frame is encoded from scratch (its delta is None)."""
        self._batch.reset(self.avatar_id)

    def encode(self, frame: AvatarFrame) -> Section:
        """Quantize ``frame`` against the reconstruction and return both variants."""
        return self._batch.encode_frames([self.avatar_id], [frame])[0]

    def delta_between(self, base_frame: int, frame: int) -> bytes | None:
        """Delta section bytes from ``base_frame`` to ``frame``, or None if either is no longer remembered."""
        return self._stream.delta_between(base_frame, frame)
