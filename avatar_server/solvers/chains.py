"""Two-bone geometry shared by the arm and leg solvers (pure, batched)."""

from __future__ import annotations

import numpy as np

from ..transforms import axis_rotation, frame_from_axes, normalize


def hinge_angle_for_reach(
    upper: np.ndarray, lower: np.ndarray, distance: np.ndarray, sign: float
) -> tuple[np.ndarray, np.ndarray]:
    """Hinge angle about the joint's local +X that makes a two-bone chain span ``distance``.

    upper: (3,) or (B, 3) rest offset of the middle joint from the root joint (root frame).
    lower: (3,) or (B, 3) rest offset of the end joint from the middle joint (middle frame).
    distance: (B,) wanted root-to-end distance, metres.
    sign: +1 when flexion is a positive rotation about +X (knee), -1 when negative (elbow).

    The law of cosines for non-collinear rest bones: with the hinge at angle a,
    |upper + Rx(sign*a) lower|^2 = D^2, i.e. A cos a + B sin a = K. For collinear
    bones this is the paper's elbow angle pi - arccos((u^2 + l^2 - D^2) / 2ul).
    Returns (angle (B,) rad, reachable (B,) bool). Out of reach the chain is
    as straight (or as folded) as it gets: no NaN.
    """
    upper = np.asarray(upper, dtype=float)
    lower = np.asarray(lower, dtype=float)
    ex, ey, ez = upper[..., 0], upper[..., 1], upper[..., 2]
    fx, fy, fz = lower[..., 0], lower[..., 1], lower[..., 2]
    a_coef = ey * fy + ez * fz
    b_coef = sign * (ez * fy - ey * fz)
    k = 0.5 * (np.asarray(distance) ** 2 - np.sum(upper * upper, axis=-1) - np.sum(lower * lower, axis=-1)) - ex * fx
    r = np.hypot(a_coef, b_coef)
    phi0 = np.arctan2(b_coef, a_coef)
    c = k / r
    reachable = (c <= 1.0) & (c >= -1.0)
    angle = phi0 + np.arccos(np.clip(c, -1.0, 1.0))
    return angle, reachable


def hinge(angle: np.ndarray, sign: float) -> np.ndarray:
    """(B, 3, 3) rotation of a hinge about local +X by sign * angle."""
    return axis_rotation("x", sign * np.asarray(angle))


def aim(
    v_from: np.ndarray, side_from: np.ndarray, v_to: np.ndarray, side_to: np.ndarray
) -> np.ndarray:
    """Rotation taking direction v_from to v_to, and side_from (perpendicular-ish)
    as close as possible to side_to. All (..., 3); returns (..., 3, 3)."""
    f0 = frame_from_axes(side_from, v_from)
    f1 = frame_from_axes(side_to, v_to)
    return f1 @ np.swapaxes(f0, -1, -2)


def bone_end(upper: np.ndarray, lower: np.ndarray, angle: np.ndarray, sign: float) -> np.ndarray:
    """(B, 3) end of the two-bone chain in the root joint's frame for a hinge angle
    (bones (3,) or (B, 3) as in :func:`hinge_angle_for_reach`)."""
    return upper + (hinge(angle, sign) @ np.asarray(lower, dtype=float)[..., None])[..., 0]


def unit(v: np.ndarray) -> np.ndarray:
    return normalize(v)


def smooth_ramp(x: np.ndarray, soft: float) -> np.ndarray:
    """max(x, 0) with its corner rounded over [0, soft]: exactly 0 for x <= 0 and x for
    x >= soft, 2 x^2 / soft - x^3 / soft^2 between (C1). ``m - smooth_ramp(m - x, soft)``
    is a soft min(x, m), exact below m - soft."""
    x = np.maximum(x, 0.0)
    return np.where(x < soft, x * x * (2.0 - x / soft) / soft, x)


def smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """0 below lo, 1 above hi, 3t^2 - 2t^3 between (t = (x - lo) / (hi - lo))."""
    t = np.minimum(np.maximum((np.asarray(x) - lo) / (hi - lo), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def reach_turn(vv: np.ndarray, vn: np.ndarray, pv: np.ndarray, pn: np.ndarray, pp: np.ndarray,
               reach_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """How far (rad) a lever v must turn about v x n, the axis that moves its end most
    directly along the unit n, to put a target p (both from the lever's pivot) at
    ``reach_m`` from its end: the lever's circle against the sphere about the target,
    A cos t + B sin t = C. Given the dot products v.v, v.n, p.v, p.n, p.p; returns that
    angle (negative where the target is already nearer) and |v x n| (the axis' length,
    0 where v points along n). A clavicle's turn for a hand beyond the arm."""
    lever = np.sqrt(np.maximum(vv - vn * vn, 0.0))  # |v x n| = |v| sin(angle to n)
    a_cos = 2.0 * pv  # the end at angle t: |p - v cos t - (a x v) sin t|^2 = reach^2
    b_sin = 2.0 * (vv * pn - vn * pv) / np.maximum(lever, 1e-12)  # 2 p.(a x v), (v x n) x v = n vv - v vn
    c = pp + vv - reach_m * reach_m
    cos = np.minimum(np.maximum(c / np.maximum(np.hypot(a_cos, b_sin), 1e-12), -1.0), 1.0)
    return np.arctan2(b_sin, a_cos) - np.arccos(cos), lever
