"""Write solved avatar motion as a BVH file (Biovision Hierarchy), e.g. for Blender.

Our skeleton already has BVH semantics: each joint's rest offset is in its
parent's frame, the rest pose has identity local rotations, and
``world_rot[j] = world_rot[parent] @ local[j]``. So the HIERARCHY is our
H-Anim joint names with OFFSET = ``skeleton.offsets_m`` and the MOTION rows are
the local rotations as Euler angles in degrees.

Layout of the file:

- The root (``humanoid_root``) has 6 channels, ``Xposition Yposition Zposition``
  then the three rotations in ``order``; every other joint has the 3 rotations.
  The root's OFFSET is written as 0 0 0 and its channels carry the absolute
  root position, so readers that add the root OFFSET to the channels and readers
  that do not (Blender) agree.
- Channel order ``"ZXY"`` means ``Zrotation Xrotation Yrotation`` and the local
  rotation ``Rz @ Rx @ Ry`` (the first channel outermost), as
  :func:`avatar_server.transforms.matrix_from_euler` defines it.
- Joints appear depth first, children in skeleton index order; each MOTION row
  lists the channels in that textual order (not in skeleton index order).
- Leaf joints get an ``End Site``: ``skeleton.head_top_m`` for ``skullbase``,
  else the last bone continued by 0.6 of its length (finger and toe tips).
- Lengths are metres, or centimetres with ``units="cm"``; angles are degrees in
  (-180, 180] with 6 decimals, positions with 6 decimals of the unit, offsets
  with 9, so re-reading reproduces joint positions to well under 0.01 mm.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .errors import UsageError
from .skeleton import Skeleton
from .transforms import euler_from_matrix, matrix_from_quat

__all__ = ["bvh_text", "write_bvh"]

END_SITE_FRACTION = 0.6
"""An End Site continues its joint's bone by this fraction of the bone's length."""

_MIN_END_SITE_M = 0.01
_MOTION_DECIMALS = 6
_UNIT_SCALE = {"m": 1.0, "cm": 100.0}
_HEAD_JOINT = "skullbase"


def _format_rows(data: np.ndarray, decimals: int) -> str:
    """Rows of ``data`` (R, C) as text, like ``np.savetxt(fmt=f"%.{decimals}f")`` but
    built digit by digit with array arithmetic (about 3x faster); a value that
    rounds to zero prints without a minus sign."""
    data = np.asarray(data, dtype=float)
    if data.size == 0 or np.abs(data).max() * 10.0**decimals > 1e15:
        out = io.StringIO()
        np.savetxt(out, data, fmt=f"%.{decimals}f", delimiter=" ", newline="\n")
        return out.getvalue()
    n_cols = data.shape[1]
    a = np.rint(data * 10.0**decimals).astype(np.int64).ravel()
    neg = a < 0
    np.abs(a, out=a)
    int_part, frac = np.divmod(a, 10**decimals)
    top = int(int_part.max())
    n_int = len(str(top))
    if top < 2**31 and decimals <= 9:
        int_part, frac = int_part.astype(np.int32), frac.astype(np.int32)
    # One row per character position: sign, integer digits, point, fraction digits, separator.
    width = n_int + decimals + 3
    chars = np.empty((width, a.size), dtype=np.uint8)
    for v, lo, hi in ((frac, n_int + 2, n_int + 2 + decimals), (int_part, 1, n_int + 1)):
        for row in range(hi - 1, lo - 1, -1):
            q = v // 10
            chars[row] = v - q * 10 + ord("0")
            v = q
    chars[n_int + 1] = ord(".")
    chars[-1] = ord(" ")
    chars[-1].reshape(-1, n_cols)[:, -1] = ord("\n")
    start = np.full(a.size, n_int, dtype=np.int8)  # position of the first digit printed
    for k in range(1, n_int):
        start -= int_part >= 10**k
    idx = np.flatnonzero(neg)
    chars[start[idx] - 1, idx] = ord("-")
    start -= neg
    chars = np.ascontiguousarray(chars.T)
    keep = np.arange(width, dtype=np.int8) >= start[:, None]
    return chars[keep].tobytes().decode("ascii")


def _depth_first(skeleton: Skeleton) -> list[tuple[int, int]]:
    """(joint, depth) in depth-first order, children in index order."""
    children: list[list[int]] = [[] for _ in range(skeleton.n_joints)]
    roots = []
    for jnt, par in enumerate(skeleton.parents):
        (roots if par < 0 else children[par]).append(jnt)
    if len(roots) != 1:
        raise UsageError(f"a BVH needs exactly one root joint, this skeleton has {len(roots)}")
    out: list[tuple[int, int]] = []
    stack = [(roots[0], 0)]
    while stack:
        jnt, depth = stack.pop()
        out.append((jnt, depth))
        stack.extend((c, depth + 1) for c in reversed(children[jnt]))
    return out


def _end_site_m(skeleton: Skeleton, joint: int) -> np.ndarray:
    """End Site offset (3,) of a leaf joint in its own frame, metres, never zero."""
    if skeleton.names[joint] == _HEAD_JOINT and np.linalg.norm(skeleton.head_top_m) > 1e-9:
        return np.asarray(skeleton.head_top_m, dtype=float)
    jnt = joint
    while jnt >= 0:
        bone = np.asarray(skeleton.offsets_m[jnt], dtype=float)
        n = float(np.linalg.norm(bone))
        if n > 1e-9 and skeleton.parents[jnt] >= 0:
            return bone * max(END_SITE_FRACTION, _MIN_END_SITE_M / n)
        jnt = int(skeleton.parents[jnt])
    return np.array([0.0, _MIN_END_SITE_M, 0.0])


def _fmt3(v: np.ndarray) -> str:
    return " ".join(f"{x + 0.0:.9f}" for x in v)


def _hierarchy(skeleton: Skeleton, order: str, scale: float) -> tuple[str, np.ndarray]:
    """HIERARCHY text and the joint indices in channel order."""
    rot_channels = " ".join(f"{c}rotation" for c in order)
    lines = ["HIERARCHY"]
    dfs = _depth_first(skeleton)
    has_child = np.zeros(skeleton.n_joints, dtype=bool)
    has_child[skeleton.parents[skeleton.parents >= 0]] = True
    open_depths: list[int] = []
    for jnt, depth in dfs:
        while open_depths and open_depths[-1] >= depth:
            d = open_depths.pop()
            lines.append("\t" * d + "}")
        ind = "\t" * depth
        name = skeleton.names[jnt]
        if depth == 0:
            lines += [f"ROOT {name}", "{", "\tOFFSET 0 0 0"]
            lines.append(f"\tCHANNELS 6 Xposition Yposition Zposition {rot_channels}")
        else:
            lines += [f"{ind}JOINT {name}", ind + "{"]
            lines.append(f"{ind}\tOFFSET {_fmt3(skeleton.offsets_m[jnt] * scale)}")
            lines.append(f"{ind}\tCHANNELS 3 {rot_channels}")
        if not has_child[jnt]:
            lines += [f"{ind}\tEnd Site", f"{ind}\t{{"]
            lines.append(f"{ind}\t\tOFFSET {_fmt3(_end_site_m(skeleton, jnt) * scale)}")
            lines.append(f"{ind}\t}}")
        open_depths.append(depth)
    while open_depths:
        lines.append("\t" * open_depths.pop() + "}")
    return "\n".join(lines) + "\n", np.array([j for j, _ in dfs], dtype=np.int64)


def bvh_text(
    skeleton: Skeleton,
    local_rot: np.ndarray,
    root_pos_m: np.ndarray,
    frame_time_s: float,
    *,
    order: str = "ZXY",
    units: str = "m",
) -> str:
    """The text of a BVH file for a motion of F frames.

    local_rot: (F, J, 4) quaternions (w, x, y, z) or (F, J, 3, 3) rotation matrices,
    each joint's rotation in its parent's frame (the root's in the avatar frame).
    root_pos_m: (F, 3) root position in the avatar frame, metres.
    frame_time_s: seconds per frame, written to ``Frame Time:`` exactly (repr).
    order: rotation channel order, a permutation of "XYZ" (see the module docstring).
    units: "m" or "cm"; "cm" multiplies every length (offsets, positions) by 100.
    Raises UsageError (a ValueError) on bad shapes, NaN or infinite values,
    no frames, or a non-positive frame time.
    """
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise UsageError(f"BVH rotation order must be a permutation of 'XYZ', not {order!r}")
    if units not in _UNIT_SCALE:
        raise UsageError(f"BVH units must be one of {sorted(_UNIT_SCALE)}, not {units!r}")
    scale = _UNIT_SCALE[units]
    frame_time_s = float(frame_time_s)
    if not np.isfinite(frame_time_s) or frame_time_s <= 0:
        raise UsageError(f"frame_time_s must be a positive number of seconds, not {frame_time_s!r}")

    rot = np.asarray(local_rot, dtype=float)
    pos = np.asarray(root_pos_m, dtype=float)
    n_j = skeleton.n_joints
    if rot.ndim == 3 and rot.shape[1:] == (n_j, 4):
        if not np.all(np.isfinite(rot)):
            raise UsageError("local_rot contains NaN or infinite values")
        rot = matrix_from_quat(rot)
    elif not (rot.ndim == 4 and rot.shape[1:] == (n_j, 3, 3)):
        raise UsageError(f"local_rot must have shape (F, {n_j}, 4) or (F, {n_j}, 3, 3), not {rot.shape}")
    n_f = rot.shape[0]
    if n_f == 0:
        raise UsageError("a BVH motion needs at least one frame")
    if pos.shape != (n_f, 3):
        raise UsageError(f"root_pos_m must have shape ({n_f}, 3), not {pos.shape}")
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(pos))):
        raise UsageError("local_rot or root_pos_m contains NaN or infinite values")

    header, channel_joints = _hierarchy(skeleton, order, scale)
    euler = np.degrees(euler_from_matrix(rot[:, channel_joints], order))  # (F, J, 3)
    euler[euler <= -180.0] += 360.0
    data = np.concatenate([pos * scale, euler.reshape(n_f, -1)], axis=1)
    motion = f"MOTION\nFrames: {n_f}\nFrame Time: {frame_time_s!r}\n"
    return header + motion + _format_rows(data, _MOTION_DECIMALS)


def write_bvh(
    path: str | Path,
    skeleton: Skeleton,
    local_rot: np.ndarray,
    root_pos_m: np.ndarray,
    frame_time_s: float,
    **kw,
) -> None:
    """Write :func:`bvh_text` to ``path`` (ASCII, LF line ends); ``kw`` are its keyword options."""
    text = bvh_text(skeleton, local_rot, root_pos_m, frame_time_s, **kw)
    Path(path).write_text(text, encoding="ascii", newline="\n")
