"""The frame encoder: every avatar of one tick quantized and packed in one call (SPEC 4 and 6).

:class:`BatchEncoder` keeps each avatar's stream state in arrays (the reconstruction a
client holds, the frame numbers, the last ``history`` frames) and encodes all avatars
of a tick at once: the lattice walk runs parents before children one tree level at a
time over every (avatar, joint) of that level, the delta selection and the bit packing
are numpy over all avatars, and only the section headers are written per avatar.
:class:`StreamEncoder` is the one-avatar face of it.

The output is byte for byte what the original one-joint-at-a-time encoder gives
(:mod:`avatar_server.wire.reference`, tested in tests/test_wire_encoder.py): the walk
does the same floating-point operations in the same order, only on arrays.

Quaternions are (w, x, y, z); times in seconds; positions in metres.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from ..transforms import quat_from_matrix
from .codec import ABSOLUTE_CODE, _ages, _flags, pack_section
from .messages import AGE_UNKNOWN_MS, N_SENSORS, AvatarFrame
from .quantize import INV_SQRT2, QMUL_INDEX, QMUL_SIGN, Quantization, pack_row_words, snap, snap_columns
from .sections import HEADER_WIDTH, place_headers, section_headers

DEFAULT_MAX_ERROR_M = 1e-3
"""The encoder's bound on every decoded joint's world position error (1 mm)."""

DEFAULT_HISTORY = 32
"""Frames an avatar's stream remembers, so a client that missed frames can get a delta from its last one."""

WALK_MIN_AVATARS = 14
"""From this many avatars in one call the lattice walk runs on arrays, one tree level at a time;
below it one avatar at a time in plain floats (the packing is on arrays either way)."""

SECTIONS_MIN_AVATARS = 320
"""From this many avatars in one call the section headers are written on arrays
(:mod:`.sections`) into one buffer of the tick; below it one msgpack call per section (fewer
instructions up to about 350 avatars: 31.0 vs 32.9 M per tick at B = 100, 156.3 vs 151.2 M at 1000)."""

_GAP_WORDS = (HEADER_WIDTH + 7) // 8  # room for a section header before each blob in a tick's buffer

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
        has_child = [False] * n
        for p in parents:
            if p >= 0:
                has_child[p] = True
        # the tree in walk order, for the one-avatar walk
        self.walk_parents = [int(self.pos[parents[j]]) if parents[j] >= 0 else -1 for j in self.order.tolist()]
        self.walk_has_child = [has_child[j] for j in self.order.tolist()]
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

    def values_of(self, k: np.ndarray, v: np.ndarray) -> np.ndarray:
        """:meth:`value` of points given as (m,) indices k and (3, m) components v."""
        b, vm = self.bits, self.vm
        return (k << 3 * b) | ((v[0] + vm) << 2 * b) | ((v[1] + vm) << b) | (v[2] + vm)

    def values(self, pts: np.ndarray) -> np.ndarray:
        """:meth:`value` of (m, 4) points."""
        b, vm = self.bits, self.vm
        return (pts[:, 0] << 3 * b) | ((pts[:, 1] + vm) << 2 * b) | ((pts[:, 2] + vm) << b) | (pts[:, 3] + vm)


_TERMS = QMUL_INDEX.T.ravel()
_TERM_SIGN = QMUL_SIGN.T[:, :, None]


def _expand(q: np.ndarray) -> np.ndarray:
    """(n, 4, B) -> (n, 4, 4, B) [joint, term, output, avatar]: the second factor of conj(a) * b,
    so that conj(a) * b = add.reduce(a[:, :, None] * _expand(b), axis=1) in the scalar formula's order."""
    x = np.take(q, _TERMS, axis=1).reshape(q.shape[0], 4, 4, q.shape[2])
    x *= _TERM_SIGN
    return x


SCALAR_SNAPS = 8
"""Fewer joints than this to snap in a tree level are snapped one by one in plain floats."""


def _walk(lay: _Layout, lq: np.ndarray, quats: np.ndarray, vals: np.ndarray, cos_half: np.ndarray) -> None:
    """The lattice walk of :func:`_quantize_one` for many avatars at once, one tree level per step.

    lq: (J, 4, B) local quaternions; quats (J, 4, B) and vals (J, B): the kept quaternions and
    point values (:meth:`_Layout.value`; 0 and -1 for an avatar without a reconstruction),
    replaced in place by the new ones (a level's kept values are read before it is written);
    all in walk order. cos_half: (B,).
    """
    prev_q, prev_v = quats, vals
    step, vm, shift = lay.step, lay.vm, 3 * lay.bits
    err = np.empty(lq.shape)
    for a, z, par, need_err in lay.blocks:
        if par is None:
            t = lq[a:z]
        else:  # T = conj(E_p) * L, the second factor expanded one level at a time (a few numpy calls)
            t = np.add.reduce(err[par][:, :, None] * _expand(lq[a:z]), axis=1)
        d = np.add.reduce(t * prev_q[a:z], axis=1)
        ji, bi = np.nonzero(np.abs(d, out=d) < cos_half)
        m = len(ji)
        if m:
            jw = ji + a
            pk = prev_v[jw, bi] >> shift
            if m < SCALAR_SNAPS:
                got = [snap(q, step, vm, k) for q, k in zip(t[ji, :, bi].tolist(), pk.tolist(), strict=True)]
                vals[jw, bi] = [lay.value(p) for p, _ in got]
                quats[jw, :, bi] = [q for _, q in got]
            else:
                k, v, qs = snap_columns(t.transpose(1, 0, 2)[:, ji, bi], pk, step, vm)
                vals[jw, bi] = lay.values_of(k, v)
                quats[jw, :, bi] = qs.T
        if need_err:  # E = conj(T) * R
            np.add.reduce(t[:, :, None] * _expand(quats[a:z]), axis=1, out=err[a:z])


def _quantize_one(lay: _Layout, lq: list, prev_v: list | None, prev_q: list | None,
                  cos_half: float) -> tuple[list, list]:
    """New point values (:meth:`_Layout.value`) and quaternions of one avatar, in walk order
    (parents before children; lists of J, quaternions as 4 floats).

    For joint j with parent p, E_p = W_p^-1 * What_p is the parent's world error; the
    target T_j = E_p^-1 * L_j makes What_j = W_j exactly; a kept value R gives
    E_j = T_j^-1 * R (quaternions (w, x, y, z)).
    """
    step, vm, shift, s2, s1 = lay.step, lay.vm, 3 * lay.bits, 2 * lay.bits, lay.bits
    pos_inv, neg_inv = 1.0 / step, -1.0 / step  # (+-1.0) / step, as snap divides
    parents, has_child = lay.walk_parents, lay.walk_has_child
    n = len(parents)
    vals: list = [0] * n
    quats: list = [None] * n
    err: list = [None] * n
    for j in range(n):
        lw, lx, ly, lz = lq[j]
        p = parents[j]
        if p < 0:
            tw, tx, ty, tz = lw, lx, ly, lz
        else:  # T = conj(E_p) * L
            ew, ex, ey, ez = err[p]
            tw = ew * lw + ex * lx + ey * ly + ez * lz
            tx = ew * lx - ex * lw - ey * lz + ez * ly
            ty = ew * ly + ex * lz - ey * lw - ez * lx
            tz = ew * lz - ex * ly + ey * lx - ez * lw
        k = -1
        if prev_q is not None:
            rw, rx, ry, rz = r = prev_q[j]
            dot = tw * rw + tx * rx + ty * ry + tz * rz  # also E's w below
            if abs(dot) >= cos_half:
                vals[j], quats[j] = prev_v[j], r
                if has_child[j]:
                    err[j] = (dot, tw * rx - tx * rw - ty * rz + tz * ry,
                              tw * ry + tx * rz - ty * rw - tz * rx, tw * rz - tx * ry + ty * rx - tz * rw)
                continue
            k = prev_v[j] >> shift
        # snap: quantize.snap inline (the same operations, without the generic loops)
        a = (abs(tw), abs(tx), abs(ty), abs(tz))
        if (k < 0 or a[k] < 0.5 or (k != 0 and a[0] > INV_SQRT2) or (k != 1 and a[1] > INV_SQRT2)
                or (k != 2 and a[2] > INV_SQRT2) or (k != 3 and a[3] > INV_SQRT2)):
            k = a.index(max(a))
        if k == 0:
            neg, o0, o1, o2 = tw < 0, tx, ty, tz
        elif k == 1:
            neg, o0, o1, o2 = tx < 0, tw, ty, tz
        elif k == 2:
            neg, o0, o1, o2 = ty < 0, tw, tx, tz
        else:
            neg, o0, o1, o2 = tz < 0, tw, tx, ty
        inv = neg_inv if neg else pos_inv
        v0, v1, v2 = round(o0 * inv), round(o1 * inv), round(o2 * inv)
        v0 = vm if v0 > vm else -vm if v0 < -vm else v0
        v1 = vm if v1 > vm else -vm if v1 < -vm else v1
        v2 = vm if v2 > vm else -vm if v2 < -vm else v2
        c0, c1, c2 = v0 * step, v1 * step, v2 * step
        big = math.sqrt(max(0.0, 1.0 - (c0 * c0 + c1 * c1 + c2 * c2)))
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
        vals[j], quats[j] = (k << shift) | ((v0 + vm) << s2) | ((v1 + vm) << s1) | (v2 + vm), r
        if has_child[j]:  # E = conj(T) * R
            err[j] = (tw * rw + tx * rx + ty * ry + tz * rz, tw * rx - tx * rw - ty * rz + tz * ry,
                      tw * ry + tx * rz - ty * rw - tz * rx, tw * rz - tx * ry + ty * rx - tz * rw)
    return vals, quats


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
        t_sensor = np.broadcast_to(np.asarray(t_sensor_s, dtype=float), (nb,))
        t_solve = np.broadcast_to(np.asarray(t_solve_s, dtype=float), (nb,))
        check(np.isfinite(root).all(axis=1), _BAD_ROOT)
        check(np.isfinite(t_sensor) & np.isfinite(t_solve), _BAD_TIME)
        posture = np.broadcast_to(np.asarray(posture), (nb,))
        style = np.broadcast_to(np.asarray(kneel_style), (nb,))
        check((posture >= 0) & (posture <= 2) & (posture == posture.astype(np.int64)) & ((style == 0) | (style == 1)),
              _BAD_POSTURE)
        valid = np.broadcast_to(np.asarray(sensor_valid, dtype=bool), (nb, N_SENSORS))
        flags = posture.astype(np.int64) | (style.astype(np.int64) << 2) | (valid @ _VALID_BITS)
        age = np.broadcast_to(np.asarray(sensor_age_ms, dtype=float), (nb, N_SENSORS))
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
        vals_w, quats_w = _quantize_one(lay, lq[lay.order].tolist(), prev_w, prev_q, float(self._cos_half[row]))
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
            blob = self._delta_blob([prev_w[p] for p in pos], vals)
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

    def _delta_blob(self, base: list[int], new: list[int]) -> bytes:
        """The delta blob (SPEC 6.3) from one avatar's point values ``base`` to ``new`` (wire order), in
        Python ints: the fewest bits for each changed joint's differences, absolute when its index
        changes or they need more than 15 bits."""
        b, kw = self._lay.bits, self._lay.key_width
        s0, s1, s3, m = 2 * b, b, 3 * b, (1 << b) - 1
        mask = body = n_body = 0
        for v, u in zip(new, base, strict=True):
            mask <<= 1
            if v == u:
                continue
            mask |= 1
            if v >> s3 == u >> s3:
                d0, d1, d2 = ((v >> s0) & m) - ((u >> s0) & m), ((v >> s1) & m) - ((u >> s1) & m), (v & m) - (u & m)
                w = max((d0 if d0 >= 0 else ~d0).bit_length(), (d1 if d1 >= 0 else ~d1).bit_length(),
                        (d2 if d2 >= 0 else ~d2).bit_length()) + 1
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
            lq_walk = lq[:, lay.order]
            for b, row in enumerate(rows):
                prev = None
                if has[b]:
                    prev = self._lists.get(row) or (self._vals[:, row].tolist(), self._quats[:, :, row].tolist())
                v, q = _quantize_one(lay, lq_walk[b].tolist(), *(prev or (None, None)), float(self._cos_half[row]))
                self._lists[row] = (v, q)
                out[:, b] = v
            return out
        quats, vals = self._quats[:, :, sel], self._vals[:, sel]  # updated in place (copies for index rows)
        if not has.all():  # no reconstruction: nothing passes the keep test, and no index to keep
            quats[:, :, ~has] = 0.0
            vals[:, ~has] = -1
        _walk(lay, lq.transpose(1, 2, 0)[lay.order], quats, vals, self._cos_half[sel])
        if not isinstance(sel, slice):
            self._quats[:, :, sel] = quats
            self._vals[:, sel] = vals
        return vals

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
