"""The original encoder of protocol version 1, one avatar and one joint at a time, kept as it was.

It is the reference the batch encoder (:mod:`avatar_server.wire.encoder`) must match
byte for byte (tests/test_wire_encoder.py) and the baseline of benchmarks/encode.py.
The daemon does not use it. Do not optimise it: its worth is that it did not change.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from itertools import chain

import numpy as np

from ..transforms import quat_from_matrix
from .codec import _ages, _delta_blob_fast, _flags, pack_key_blob, pack_section
from .encoder import DEFAULT_HISTORY, DEFAULT_MAX_ERROR_M, Section
from .messages import AvatarFrame
from .quantize import Quantization, snap


class _Tick:
    """What a StreamEncoder remembers of one encoded frame."""

    __slots__ = ("frame", "points", "root", "t_sensor_s", "solve_us", "flags", "ages")

    def __init__(self, frame, points, root, t_sensor_s, solve_us, flags, ages):
        self.frame, self.points, self.root = frame, points, root
        self.t_sensor_s, self.solve_us, self.flags, self.ages = t_sensor_s, solve_us, flags, ages


class ReferenceEncoder:
    """Encode one avatar's frames, each once for all clients (SPEC 4 and 6).

    The reconstruction a decoder holds is integer lattice state, so the
    keyframe and the delta of a tick leave identical state. Each joint's
    target is its world rotation expressed under the *reconstructed* parent
    (so errors never pile up down a chain); a joint is resent only when the
    kept value's world orientation error would exceed ``theta_rad``:

        theta_rad = (max_error_m - root error) / (longest root-to-joint bone path)

    which bounds every joint's world position error by ``max_error_m``
    (``error_bound_m``). Fingers and still joints are therefore skipped in
    deltas while they stay within the bound.
    """

    def __init__(self, skeleton, avatar_id: int, quantization: Quantization | None = None,
                 max_error_m: float = DEFAULT_MAX_ERROR_M, history: int = DEFAULT_HISTORY,
                 first_frame: int = 1) -> None:
        self.avatar_id = int(avatar_id)
        self.quantization = q_ = quantization or Quantization()
        parents = [int(p) for p in skeleton.parents]
        self.n_joints = len(parents)
        if any(p >= j for j, p in enumerate(parents)):
            raise ValueError("skeleton parents must come before their children")
        self._parents = parents
        path = [0.0] * self.n_joints
        has_child = [False] * self.n_joints
        for j, p in enumerate(parents):
            if p >= 0:
                path[j] = path[p] + float(np.linalg.norm(skeleton.offsets_m[j]))
                has_child[p] = True
        self._has_child = has_child
        self.longest_path_m = max(path) if path else 0.0
        budget = max_error_m - q_.max_root_error_m
        theta = budget / self.longest_path_m if self.longest_path_m > 0 else math.pi
        if theta <= q_.max_rotation_error_rad:
            raise ValueError(f"a {max_error_m * 1e3:.3g} mm bound over a {self.longest_path_m:.3f} m chain needs "
                             f"more than rot_bits={q_.rot_bits}")
        self.theta_rad = theta
        self._cos_half = math.cos(theta / 2.0)
        self.error_bound_m = q_.max_root_error_m + theta * self.longest_path_m
        self._history: OrderedDict[int, _Tick] = OrderedDict()
        self._history_len = max(1, int(history))
        self._next_frame = int(first_frame)
        self._points: list[tuple[int, int, int, int]] | None = None
        self._quats: list[tuple[float, float, float, float]] | None = None

    @property
    def last_frame(self) -> int | None:
        return self._next_frame - 1 if self._points is not None else None

    def reset(self) -> None:
        """Forget the reconstruction: the next frame is encoded from scratch (its delta is None)."""
        self._points = self._quats = None
        self._history.clear()

    def encode(self, frame: AvatarFrame) -> Section:
        """Quantize ``frame`` against the reconstruction and return both variants."""
        q_ = self.quantization
        lq = np.asarray(frame.local_quat, dtype=float)
        if lq.shape == (self.n_joints, 3, 3):
            lq = quat_from_matrix(lq)
        if lq.shape != (self.n_joints, 4) or not np.all(np.isfinite(lq)):
            raise ValueError(f"local_quat must be a finite ({self.n_joints}, 4) array")
        lq = lq / np.linalg.norm(lq, axis=1, keepdims=True)
        root_m = np.asarray(frame.root_pos_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(root_m)):
            raise ValueError("root_pos_m must be finite")
        points, quats = self._quantize(lq.tolist())
        lattice = np.fromiter(chain.from_iterable(points), dtype=np.int64, count=4 * self.n_joints).reshape(-1, 4)
        root = tuple(int(v) for v in np.rint(root_m / q_.root_step_m))
        solve_us = int(round((float(frame.t_solve_s) - float(frame.t_sensor_s)) * 1e6))
        posture, style = int(frame.posture), int(frame.kneel_style)
        if posture not in (0, 1, 2) or style not in (0, 1):
            raise ValueError(f"posture {posture} / kneel_style {style} out of range")
        tick = _Tick(self._next_frame, lattice, root, float(frame.t_sensor_s), solve_us,
                     _flags(posture, style, tuple(frame.sensor_valid)), _ages(tuple(frame.sensor_age_ms)))
        prev = self._history.get(tick.frame - 1)
        self._next_frame += 1
        self._points, self._quats = points, quats
        self._history[tick.frame] = tick
        while len(self._history) > self._history_len:
            self._history.popitem(last=False)
        key = self._key_bytes(tick)
        delta = self._delta_bytes(prev, tick) if prev is not None else None
        if delta is not None and len(delta) >= len(key):
            delta = None
        return Section(self.avatar_id, tick.frame, key, delta, self)

    def delta_between(self, base_frame: int, frame: int) -> bytes | None:
        """Delta section bytes from ``base_frame`` to ``frame``, or None if either is no longer remembered."""
        base, tick = self._history.get(base_frame), self._history.get(frame)
        if base is None or tick is None or base_frame >= frame:
            return None
        return self._delta_bytes(base, tick)

    # -- internals

    def _key_bytes(self, t: _Tick) -> bytes:
        return pack_section(self.avatar_id, t.frame, 0, t.t_sensor_s, t.solve_us, t.flags, t.ages, t.root,
                            pack_key_blob(t.points, self.quantization))

    def _delta_bytes(self, base: _Tick, t: _Tick) -> bytes:
        blob = _delta_blob_fast(base.points, t.points, self.quantization)
        droot = (t.root[0] - base.root[0], t.root[1] - base.root[1], t.root[2] - base.root[2])
        return pack_section(self.avatar_id, t.frame, t.frame - base.frame, t.t_sensor_s, t.solve_us, t.flags,
                            t.ages, droot, blob)

    def _quantize(self, lq: list) -> tuple[list, list]:
        """New lattice points and their quaternions; walks parents before children.

        For joint j with parent p, E_p = W_p^-1 * What_p is the parent's world
        error; the target T_j = E_p^-1 * L_j makes What_j = W_j exactly, and the
        kept value R gives E_j = T_j^-1 * R (quaternions, (w, x, y, z)).
        """
        step, vm = self.quantization.step, self.quantization.v_max
        prev_p, prev_q = self._points, self._quats
        cos_half = self._cos_half
        parents, has_child = self._parents, self._has_child
        n = self.n_joints
        points: list = [None] * n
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
            if prev_q is not None:
                rw, rx, ry, rz = prev_q[j]
                if abs(tw * rw + tx * rx + ty * ry + tz * rz) >= cos_half:
                    points[j] = prev_p[j]
                    quats[j] = prev_q[j]
                else:
                    points[j], quats[j] = snap((tw, tx, ty, tz), step, vm, prev_p[j][0])
                    rw, rx, ry, rz = quats[j]
            else:
                points[j], quats[j] = snap((tw, tx, ty, tz), step, vm)
                rw, rx, ry, rz = quats[j]
            if has_child[j]:  # E = conj(T) * R
                err[j] = (tw * rw + tx * rx + ty * ry + tz * rz,
                          tw * rx - tx * rw - ty * rz + tz * ry,
                          tw * ry + tx * rz - ty * rw - tz * rx,
                          tw * rz - tx * ry + ty * rx - tz * rw)
        return points, quats
