"""Vectorized leg geometry of the natural legs: from per-leg targets (where the ball of
each foot is, how the foot is turned, how far the leg is "knee down") to joint rotations.

Stateless and batched over a leading axis N (B avatars of one tick, or F frames of one
avatar): the state machine in :mod:`natural_legs` decides the targets, this module
only does geometry. Y up, +Z forward, column vectors, identity = H-Anim rest.

Both legs are solved in one pass. Inside, vectors are stored component first, (3, N, 2)
(x, y, z, each over poses and legs), and rotations (3, 3, N, 2), row and column first:
a component is then a plain view, dot and matrix products are one multiply and one
reduction over all poses and both legs, and a live tick of a few avatars pays numpy's
per-call overhead a few dozen times rather than a few hundred. The results are laid out
(N, 2, ...) once, at the end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..transforms import EPS
from .legs import KNEE_SIGN, LegGeometry, LegSolution

_add = np.add.reduce
_C1, _C2 = np.array([1, 2, 0]), np.array([2, 0, 1])


@dataclass(frozen=True)
class LegDims:
    """Scalar leg dimensions derived from a :class:`LegGeometry` (metres, per leg), and
    the constants of the vectorized solve. On the geometry of a skeleton batch each
    per-leg (2, ...) array is (B, 2, ...) and each scalar (B,): one row per avatar."""

    geom: LegGeometry

    @cached_property
    def thigh_len(self) -> np.ndarray:
        return np.linalg.norm(self.geom.thigh, axis=-1)

    @cached_property
    def shank_len(self) -> np.ndarray:
        return np.linalg.norm(self.geom.shank, axis=-1)

    @cached_property
    def hip_to_ball_rest(self) -> np.ndarray:
        """([B,] 2, 3) rest offset hip -> ball of the foot (root frame = heading frame at rest)."""
        g = self.geom
        return g.rest_of(4) - g.rest_of(0)

    @cached_property
    def ball_height(self) -> float | np.ndarray:
        """Rest height of the ball (metatarsophalangeal joint) above the sole; (B,) for a batch."""
        g = self.geom
        ball, toe = g.rest[..., g.joints[0, 4], 1], g.rest[..., g.joints[0, 5], 1]
        if not g.batched:
            return float(ball - min(ball, toe))
        return ball - np.minimum(ball, toe)

    @cached_property
    def reach(self) -> np.ndarray:
        """([B,] 2) just under the rest skeleton's hip-ankle distance (its knees are a little bent),
        m: the reference of the stepping rules' overstretch. The IK legs reach further, up to
        :meth:`span` of their least bend."""
        g = self.geom
        return 0.995 * np.linalg.norm(g.rest_of(2) - g.rest_of(0), axis=-1)

    def span(self, bend: np.ndarray) -> np.ndarray:
        """(..., 2) hip-ankle distance of each leg with its knee bent by ``bend`` rad (0:
        thigh and shank in line, the straight leg)."""
        c = self._c
        return np.sqrt(c.span_sq + c.span_cos * np.cos(bend))

    @cached_property
    def shank_lean_rest(self) -> np.ndarray:
        """([B,] 2) forward lean (rad) of the rest shank (ankle -> knee) from the vertical."""
        g = self.geom
        v = g.rest_of(1) - g.rest_of(2)
        return np.arctan2(v[..., 2], v[..., 1])

    @cached_property
    def _c(self) -> _Consts:
        return _Consts(self)


class _Consts:
    """Per-leg constants of :func:`solve_targets`, shaped to broadcast against (N, 2)
    scalars, (3, N, 2) vectors and (3, 3, N, 2) rotations: (2,), (3, 1, 2), (3, 3, 1, 2)
    for one skeleton; (B, 2), (3, B, 2), (3, 3, B, 2) for a batch (N = B, one row per
    avatar). Each is computed by the same operations as the per-pose expression it
    replaces, so the results do not change."""

    def __init__(self, dims: LegDims) -> None:
        g = dims.geom
        u, lo = dims.thigh_len, dims.shank_len
        self.u, self.lo = u, lo
        self.u2, self.lo2 = u**2, lo**2
        self.u2_lo2 = u**2 - lo**2
        self.span_sq, self.span_cos = u**2 + lo**2, 2.0 * u * lo
        self.d_min, self.d_max = np.abs(u - lo) + 1e-6, u + lo - 1e-6
        self.lean_rest = dims.shank_lean_rest
        bh = dims.ball_height
        self.ball_height = bh if not g.batched else bh[:, None]  # a float, or (B, 1)
        # vectors (3, 1, 2) (a batch: (3, B, 2))
        self.thigh, self.shank, self.a2b = _soa(g.thigh), _soa(g.shank), _soa(g.ankle_to_ball)
        self.thigh_dir = _soa(g.thigh / u[..., None])
        ax = g.ankle_to_ball
        self.a0, self.a1, self.a2 = ax[..., 0], ax[..., 1], ax[..., 2]
        zero = np.zeros_like(self.a0)
        basis = -np.array([[self.a0, zero, zero], [zero, self.a1, self.a2], [zero, -self.a2, self.a1]])
        self.foot_basis = basis if g.batched else basis[:, :, None, :]
        # the knee hinge (chains.hinge_angle_for_reach), per leg
        t, s = g.thigh, g.shank
        a_coef = t[..., 1] * s[..., 1] + t[..., 2] * s[..., 2]
        b_coef = KNEE_SIGN * (t[..., 2] * s[..., 1] - t[..., 1] * s[..., 2])
        self.hinge_tt, self.hinge_ss = np.sum(t * t, axis=-1), np.sum(s * s, axis=-1)
        self.hinge_xx = t[..., 0] * s[..., 0]
        self.hinge_r, self.hinge_phi0 = np.hypot(a_coef, b_coef), np.arctan2(b_coef, a_coef)
        # the rest end of the flexed leg, root frame: thigh + Rx(flex) shank
        self.end_x = t[..., 0] + s[..., 0]
        self.s1, self.s2, self.t1, self.t2 = s[..., 1], s[..., 2], t[..., 1], t[..., 2]


def _soa(v: np.ndarray) -> np.ndarray:
    """(2, 3) per-leg vectors -> (3, 1, 2); a batch's (B, 2, 3) -> (3, B, 2)."""
    if v.ndim == 3:
        return np.ascontiguousarray(v.transpose(2, 0, 1))
    return np.ascontiguousarray(v.T)[:, None, :]


def _norm(v: np.ndarray) -> np.ndarray:
    """(N, 2) lengths of (3, N, 2) vectors."""
    return np.sqrt(_add(v * v, 0))


def _unit(v: np.ndarray) -> np.ndarray:
    """(3, N, 2) unit vectors (zero stays zero), as transforms.normalize."""
    return v / np.maximum(_norm(v), EPS)


def _cross(a: np.ndarray, b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """a x b of (3, N, 2) vectors."""
    return np.subtract(a[_C1] * b[_C2], a[_C2] * b[_C1], out=out)


def _mv(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(3, N, 2) m @ v for rotations m (3, 3, N, 2) and vectors v (3, N, 2) or (3, 1, 2)."""
    return _add(m * v[None], 1)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3, N, 2) a @ b."""
    return _add(a[:, :, None] * b[None], 1)


def _mtm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3, N, 2) a^T @ b."""
    return _add(a[:, :, None] * b[:, None], 0)


def _foot(cy: np.ndarray, sy: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """(3, 3, N, 2) world rotation of a foot turned to the yaw of cos ``cy``, sin ``sy``
    about +Y and pitched heel up (toes down) by ``pitch`` rad about its own +X:
    Ry(yaw) @ Rx(pitch), entry by entry."""
    cs = np.empty((2,) + pitch.shape)
    np.sin(pitch, out=cs[0])
    np.cos(pitch, out=cs[1])
    m = np.empty((3, 3) + pitch.shape)
    m[0, 0] = cy
    m[1, 0] = 0.0
    np.negative(sy, out=m[2, 0])
    np.multiply(sy, cs, out=m[0, 1:])
    m[1, 1] = cs[1]
    np.negative(cs[0], out=m[1, 2])
    np.multiply(cy, cs, out=m[2, 1:])
    return m


def _foot_basis(c: _Consts, cy: np.ndarray, sy: np.ndarray) -> np.ndarray:
    """(3 vectors, 3, N, 2) q0, q1, q2 of a foot turned to the yaw (cos cy, sin sy): with
    the foot pitched by p about the ball, ball -> ankle = q0 + cos p q1 + sin p q2."""
    v = c.foot_basis  # (3 vectors, 3, 1, 2): -(a0, 0, 0), -(0, a1, a2), -(0, -a2, a1)
    q = np.empty((3, 3) + cy.shape)
    q[:, 0] = cy * v[:, 0] + sy * v[:, 2]  # Ry v
    q[:, 1] = v[:, 1]
    q[:, 2] = cy * v[:, 2] - sy * v[:, 0]
    return q


def _yaw_vectors(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(3, ...) horizontal unit vectors (sin, 0, cos) of a heading."""
    v = np.empty((3,) + c.shape)
    v[0] = s
    v[1] = 0.0
    v[2] = c
    return v


def _heel_pitch(c: _Consts, hip: np.ndarray, ball: np.ndarray, cy: np.ndarray, sy: np.ndarray,
                kfwd: np.ndarray, dorsi_max: float, pitch_max: float, span: np.ndarray,
                iterations: int = 2) -> np.ndarray:
    """(N, 2) heel lift (rad, pivoting about the ball) that keeps the ankle's dorsiflexion
    within ``dorsi_max``: fixed-point iterations of pitch = shank lean - rest lean - limit;
    and that lets a leg of longest hip-ankle distance ``span`` (N, 2) reach its ball.
    hip, ball (3, N, 2) world; the foot's yaw as cos ``cy``, sin ``sy`` (N, 2); kfwd (3, N, 2)
    the knee's heading."""
    q0, q1, q2 = _foot_basis(c, cy, sy)
    pitch = None
    for _ in range(iterations):
        ankle = ball + (q0 + q1 if pitch is None else q0 + np.cos(pitch) * q1 + np.sin(pitch) * q2)
        s = knee_in_plane(c, hip, ankle, kfwd) - ankle
        lean = np.arctan2(s[0] * sy + s[2] * cy, s[1])
        pitch = np.minimum(np.maximum(lean - c.lean_rest - dorsi_max, 0.0), pitch_max)
    # reach: a foot the leg cannot reach flat rises on its ball (toe-off) just enough
    r = hip - ball - q0
    alpha = _add(r * q1, 0)
    beta = _add(r * q2, 0)
    gamma = 0.5 * (_add(r * r, 0) + _add(q1 * q1, 0) - span**2)
    rho = np.maximum(np.hypot(alpha, beta), 1e-9)
    phi = np.arctan2(beta, alpha)
    need = (gamma > alpha) & (phi > 0.0)  # too far with the foot flat (cos 0 = 1)
    if need.any():
        lift = phi - np.arccos(np.minimum(np.maximum(gamma / rho, -1.0), 1.0))
        pitch = np.maximum(pitch, np.where(need, np.minimum(np.maximum(lift, 0.0), phi), 0.0))
    return np.minimum(np.maximum(pitch, 0.0), pitch_max)


def knee_in_plane(c: _Consts, hip: np.ndarray, ankle: np.ndarray, pole: np.ndarray) -> np.ndarray:
    """(3, N, 2) knee of a two-bone leg (lengths c.u, c.lo per leg) from hip to ankle, bent
    towards the ``pole`` direction (all (3, N, 2)). Out of reach: as straight / folded as it
    gets."""
    e = ankle - hip
    d0 = _norm(e)
    d = np.minimum(np.maximum(d0, c.d_min), c.d_max)
    eh = e / np.maximum(d0, 1e-9)
    a = (c.u2_lo2 + d * d) / (2 * d)
    h = np.sqrt(np.maximum(c.u2 - a * a, 0.0))
    n = pole - _add(pole * eh, 0) * eh
    n[1] += 1e-9
    return hip + a * eh + h * _unit(n)


@dataclass
class LegTargets:
    """Per-leg targets for N poses (index 1 of each array: 0 = left, 1 = right).

    ball_xz (N, 2, 2): planted or swinging ball-of-foot position on the floor plane;
    lift (N, 2): height of the ball above its floor position (m, swing arc);
    yaw (N, 2): foot heading (rad); knee_yaw (N, 2): heading the knee points to;
    kneel (N, 2): 0 = foot on the floor, 1 = knee down (blend weight in between);
    bend (N, 2): least knee bend (rad, 0 = thigh and shank in line): the leg extends to
    at most the hip-ankle distance of that bend (:meth:`LegDims.span`).
    """

    ball_xz: np.ndarray
    lift: np.ndarray
    yaw: np.ndarray
    knee_yaw: np.ndarray
    kneel: np.ndarray
    bend: np.ndarray


def body_yaw(root_rot: np.ndarray) -> np.ndarray:
    """(N,) robust horizontal heading of the body for any pelvis tilt (upright to lying):
    the heading of the horizontal part of the pelvis's forward (+Z) plus up (+Y) axes
    (+Z where that vanishes)."""
    vx = root_rot[:, 0, 2] + root_rot[:, 0, 1]
    vz = root_rot[:, 2, 2] + root_rot[:, 2, 1]
    bad = np.sqrt(vx * vx + vz * vz) < 1e-6
    if bad.any():
        vx, vz = np.where(bad, 0.0, vx), np.where(bad, 1.0, vz)
    return np.arctan2(vx, vz)


def body_frame(root_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust horizontal heading of the body (:func:`body_yaw`).
    Returns (yaw (N,), forward (N, 3), left (N, 3)), both horizontal unit vectors."""
    yaw = body_yaw(root_rot)
    fwd = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=-1)
    left = np.stack([np.cos(yaw), np.zeros_like(yaw), -np.sin(yaw)], axis=-1)
    return yaw, fwd, left


def hips_world(geom: LegGeometry, root_rot: np.ndarray, root_pos: np.ndarray) -> np.ndarray:
    """(N, 2, 3) hip joint centres from the pelvis segment frame (a batch's geometry: N = B,
    avatar n with its own skeleton)."""
    if geom.batched:
        return root_pos[:, None] + np.einsum("nij,nkj->nki", root_rot, geom.hip_in_root)
    return root_pos[:, None] + np.einsum("nij,kj->nki", root_rot, geom.hip_in_root)


def solve_targets(dims: LegDims, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float,
                  tg: LegTargets, p, hip: np.ndarray | None = None, yaw: np.ndarray | None = None) -> LegSolution:
    """Joint rotations for N poses from their targets; ``p`` is a NaturalLegParams; ``hip``
    (N, 2, 3) and ``yaw`` (N,): :func:`hips_world` and :func:`body_yaw` if the caller has them.

    Foot on the floor: the ball at its target, the foot flat with its heading, the heel
    rising about the ball once the ankle would dorsiflex more than ``p.dorsi_max_deg``;
    knee by two-bone IK, bending towards ``knee_yaw``. Knee down: the knee on the floor
    a thigh's length from the hip (towards where the pelvis carries the thigh, or
    forward), the shank lying back along the floor, toes tucked under
    (``p.kneel_toe_pitch_deg``). In between, ankle target, knee direction and foot
    angles are blended by the kneel weight and the legs solved once more by IK.
    """
    c = dims._c
    n = len(root_pos)
    rot = root_rot.transpose(1, 2, 0)[..., None]  # (3, 3, N, 1)
    if hip is None:
        hip = hips_world(dims.geom, root_rot, root_pos)
    hip_aos, hip = hip, hip.transpose(2, 0, 1)  # (3, N, 2)

    # --- foot on the floor
    ball = np.empty((3, n, 2))
    ball[0] = tg.ball_xz[..., 0]
    ball[2] = tg.ball_xz[..., 1]
    np.add(floor_y + c.ball_height, tg.lift, out=ball[1])
    kneel = tg.kneel
    span = dims.span(tg.bend)
    cy, sy = np.cos(tg.yaw), np.sin(tg.yaw)
    kdir_f = _yaw_vectors(np.cos(tg.knee_yaw), np.sin(tg.knee_yaw))
    any_kneel = bool((kneel > 0.0).any())
    if any_kneel and bool((kneel >= 1.0).all()):  # every leg knee down: the foot-down pose is blended away
        pitch_f = np.zeros((n, 2))
        q0, q1, _ = _foot_basis(c, cy, sy)
        ankle_f = ball + (q0 + q1)
    else:
        pitch_f = _heel_pitch(c, hip, ball, cy, sy, kdir_f, math.radians(p.dorsi_max_deg),
                              math.radians(p.heel_pitch_max_deg), span)
        rf = _foot(cy, sy, pitch_f)
        ankle_f = ball - _mv(rf, c.a2b)

    if any_kneel:
        # --- knee down
        if yaw is None:
            yaw = body_yaw(root_rot)
        cb, sb = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        fwd = _yaw_vectors(cb, sb)  # (3, N, 1)
        toe_pitch = math.radians(p.kneel_toe_pitch_deg)
        ct, st = math.cos(toe_pitch), math.sin(toe_pitch)
        # height of the ankle above the ball with the toes tucked: -(Ry Rx(toe) a2b)_y
        ankle_h = -(0.0 * c.a0 + ct * c.a1 + -st * c.a2) + c.ball_height
        knee_y = floor_y + p.knee_contact_m
        dirh = _mv(rot, c.thigh_dir)
        dirh[1] = 0.0
        dirh += p.kneel_knee_forward * fwd
        dirh = _unit(dirh + 1e-9 * fwd)
        drop = np.maximum(hip[1] - knee_y, 0.0)
        reach = np.sqrt(np.maximum(c.u2 - drop**2, 0.0))
        knee_g = hip + reach * dirh
        knee_g[1] = np.maximum(knee_y, hip[1] - c.u)
        rise = floor_y + ankle_h - knee_g[1]
        back = np.sqrt(np.maximum(c.lo2 - rise**2, 0.0))
        ankle_g = knee_g - back * fwd
        ankle_g[1] = floor_y + ankle_h
        w = kneel
        ankle_t = ankle_f + w * (ankle_g - ankle_f)
        kdir = _unit((1 - w) * kdir_f + w * _unit(knee_g - 0.5 * (hip + ankle_g) + 1e-9 * fwd))
        yaw_t = tg.yaw + kneel * _wrap(yaw[:, None] - tg.yaw)
        pitch_t = pitch_f + kneel * (toe_pitch - pitch_f)
        cy, sy = np.cos(yaw_t), np.sin(yaw_t)
        rf = _foot(cy, sy, pitch_t)
    else:
        ankle_t, kdir = ankle_f, kdir_f
    return two_bone_legs(c, rot, root_pos, hip_aos, ankle_t, kdir, rf, span)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _frame(x_hint: np.ndarray | None, y: np.ndarray) -> np.ndarray:
    """(3 columns, 3, N, 2) rotation whose y column is ``y`` made unit and whose x column is
    ``x_hint`` (None: +X) made perpendicular to it; z = x cross y (as
    transforms.frame_from_axes, but column first: element [c] is column c)."""
    f = np.empty((3,) + y.shape)
    np.divide(y, np.maximum(_norm(y), EPS), out=f[1])
    if x_hint is None:
        x = f[1] * -f[1, 0]
        x[0] += 1.0
    else:
        x = x_hint - _add(x_hint * f[1], 0) * f[1]
    np.divide(x, np.maximum(_norm(x), EPS), out=f[0])
    _cross(f[0], f[1], out=f[2])
    return f


def two_bone_legs(c: _Consts, rot: np.ndarray, root_pos: np.ndarray, hip_aos: np.ndarray, ankle: np.ndarray,
                  knee_dir: np.ndarray, foot_rot: np.ndarray, span: np.ndarray) -> LegSolution:
    """Legs by two-bone IK: hip to ankle target, knee bending towards knee_dir (world,
    (3, N, 2)); the foot gets foot_rot ((3, 3, N, 2), world: Ry(yaw) Rx(pitch), see
    :func:`_foot`) and the toes its yaw, flat. A leg extends to at most ``span`` (N, 2) m; a target further
    away it points at. rot (3, 3, N, 1): the pelvis rotation; hip_aos (N, 2, 3) the hips."""
    n = len(root_pos)
    hip = hip_aos.transpose(2, 0, 1)
    w = _add(rot * (ankle - hip)[:, None], 0)  # root frame
    dist = _norm(w)
    # knee flexion (chains.hinge_angle_for_reach with the per-leg constants)
    k = 0.5 * (np.minimum(dist, span) ** 2 - c.hinge_tt - c.hinge_ss) - c.hinge_xx
    flex = c.hinge_phi0 + np.arccos(np.minimum(np.maximum(k / c.hinge_r, -1.0), 1.0))
    cf, sf = np.cos(KNEE_SIGN * flex), np.sin(KNEE_SIGN * flex)
    w0 = np.empty((3, n, 2))  # rest end of the flexed leg: thigh + Rx(flex) shank
    w0[0] = c.end_x
    w0[1] = c.t1 + (cf * c.s1 - sf * c.s2)
    w0[2] = c.t2 + (sf * c.s1 + cf * c.s2)
    # the knee bends towards knee_dir: the hinge axis (+X) is knee_dir x leg direction
    side = _cross(_add(rot * knee_dir[:, None], 0), w)
    side[0] += 1e-9
    f0, f1 = _frame(None, w0), _frame(side, w)
    hip_local = _add(f1[:, :, None] * f0[:, None], 0)  # f1 @ f0^T
    out = np.zeros((6, 3, 3, n, 2))  # the six leg joints, rows and columns first
    out[:, 0, 0] = out[:, 1, 1] = out[:, 2, 2] = 1.0
    out[0] = hip_local
    out[1, 1, 1] = out[1, 2, 2] = cf
    out[1, 2, 1] = sf
    out[1, 1, 2] = -sf
    thigh_rot = _mm(rot, hip_local)
    lower_rot = _mm(thigh_rot, out[1])
    out[2] = _mtm(lower_rot, foot_rot)
    # the toes: foot^T toes = Rx(pitch)^T (the foot's yaw is the toes'), from the foot's entries
    out[4, 1, 1] = out[4, 2, 2] = foot_rot[1, 1]
    out[4, 2, 1] = foot_rot[1, 2]
    np.negative(foot_rot[1, 2], out=out[4, 1, 2])
    knee = hip + _mv(thigh_rot, c.thigh)
    ball = knee + _mv(lower_rot, c.shank) + _mv(foot_rot, c.a2b)
    return LegSolution(np.ascontiguousarray(out.transpose(3, 4, 0, 1, 2)), root_pos.copy(),
                       np.ascontiguousarray(ball.transpose(1, 2, 0)), np.ascontiguousarray(knee.transpose(1, 2, 0)),
                       np.ascontiguousarray(thigh_rot.transpose(2, 3, 0, 1)),
                       np.ascontiguousarray(lower_rot.transpose(2, 3, 0, 1)), hip_aos)
