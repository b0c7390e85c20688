"""Vectorized leg geometry of the natural legs: from per-leg targets (where the ball of
each foot is, how the foot is turned, how far the leg is "knee down") to joint rotations.

Stateless and batched over a leading axis N (B avatars of one tick, or F frames of one
avatar): the state machine in :mod:`natural_legs` decides the targets, this module
only does geometry. Y up, +Z forward, column vectors, identity = H-Anim rest.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..transforms import axis_rotation, normalize
from .chains import aim, bone_end, hinge, hinge_angle_for_reach
from .legs import KNEE_SIGN, X_AXIS, LegGeometry, LegSolution

Y_AXIS = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class LegDims:
    """Scalar leg dimensions derived from a :class:`LegGeometry` (metres, per leg)."""

    geom: LegGeometry

    @cached_property
    def thigh_len(self) -> np.ndarray:
        return np.linalg.norm(self.geom.thigh, axis=-1)

    @cached_property
    def shank_len(self) -> np.ndarray:
        return np.linalg.norm(self.geom.shank, axis=-1)

    @cached_property
    def hip_to_ball_rest(self) -> np.ndarray:
        """(2, 3) rest offset hip -> ball of the foot (root frame = heading frame at rest)."""
        g = self.geom
        return g.rest[g.joints[:, 4]] - g.rest[g.joints[:, 0]]

    @cached_property
    def ball_height(self) -> float:
        """Rest height of the ball (metatarsophalangeal joint) above the sole."""
        g = self.geom
        return float(g.rest[g.joints[0, 4], 1] - min(g.rest[g.joints[0, 4], 1], g.rest[g.joints[0, 5], 1]))

    @cached_property
    def reach(self) -> np.ndarray:
        """(2,) just under the rest skeleton's hip-ankle distance (its knees are a little bent),
        m: the reference of the stepping rules' overstretch. The IK legs reach further, up to
        :meth:`span` of their least bend."""
        g = self.geom
        return 0.995 * np.linalg.norm(g.rest[g.joints[:, 2]] - g.rest[g.joints[:, 0]], axis=-1)

    def span(self, bend: np.ndarray) -> np.ndarray:
        """(..., 2) hip-ankle distance of each leg with its knee bent by ``bend`` rad (0:
        thigh and shank in line, the straight leg)."""
        u, lo = self.thigh_len, self.shank_len
        return np.sqrt(u**2 + lo**2 + 2.0 * u * lo * np.cos(bend))

    @cached_property
    def shank_lean_rest(self) -> np.ndarray:
        """(2,) forward lean (rad) of the rest shank (ankle -> knee) from the vertical."""
        g = self.geom
        v = g.rest[g.joints[:, 1]] - g.rest[g.joints[:, 2]]
        return np.arctan2(v[:, 2], v[:, 1])


def foot_rotation(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """(..., 3, 3) world rotation of a foot turned to ``yaw`` about +Y and pitched heel up
    (toes down) by ``pitch`` rad about its own +X."""
    return axis_rotation("y", yaw) @ axis_rotation("x", pitch)


def _heel_pitch(dims: LegDims, hip: np.ndarray, ball: np.ndarray, yaw: np.ndarray, knee_yaw: np.ndarray,
                dorsi_max: float, pitch_max: float, span: np.ndarray, iterations: int = 2) -> np.ndarray:
    """(N, 2) heel lift (rad, pivoting about the ball) that keeps the ankle's dorsiflexion
    within ``dorsi_max``: fixed-point iterations of pitch = shank lean - rest lean - limit;
    and that lets a leg of longest hip-ankle distance ``span`` (N, 2) reach its ball."""
    g = dims.geom
    u, lo = dims.thigh_len, dims.shank_len
    fwd = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=-1)
    kfwd = np.stack([np.sin(knee_yaw), np.zeros_like(knee_yaw), np.cos(knee_yaw)], axis=-1)
    pitch = np.zeros(yaw.shape)
    for _ in range(iterations):
        rf = foot_rotation(yaw, pitch)
        ankle = ball - np.einsum("nkij,kj->nki", rf, g.ankle_to_ball)
        knee = knee_in_plane(hip, ankle, kfwd, u, lo)
        s = knee - ankle
        lean = np.arctan2(np.sum(s * fwd, axis=-1), s[..., 1])
        pitch = np.clip(lean - dims.shank_lean_rest - dorsi_max, 0.0, pitch_max)
    # reach: a foot the leg cannot reach flat rises on its ball (toe-off) just enough
    ax = g.ankle_to_ball  # (2, 3) foot frame
    zeros = np.zeros(yaw.shape)
    ry = foot_rotation(yaw, zeros)
    q0 = -np.einsum("nkij,kj->nki", ry, ax * [1.0, 0.0, 0.0])
    q1 = -np.einsum("nkij,kj->nki", ry, ax * [0.0, 1.0, 1.0])
    q2 = -np.einsum("nkij,kj->nki", ry, np.stack([0.0 * ax[:, 0], -ax[:, 2], ax[:, 1]], -1))
    r = hip - ball - q0
    alpha = np.sum(r * q1, axis=-1)
    beta = np.sum(r * q2, axis=-1)
    gamma = 0.5 * (np.sum(r * r, axis=-1) + np.sum(q1 * q1, axis=-1) - span**2)
    rho = np.maximum(np.hypot(alpha, beta), 1e-9)
    phi = np.arctan2(beta, alpha)
    need = gamma > alpha  # too far with the foot flat (cos 0 = 1)
    p_reach = np.where(need & (phi > 0.0), np.clip(phi - np.arccos(np.clip(gamma / rho, -1.0, 1.0)), 0.0, phi), 0.0)
    return np.clip(np.maximum(pitch, p_reach), 0.0, pitch_max)


def knee_in_plane(hip: np.ndarray, ankle: np.ndarray, pole: np.ndarray, u: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """(N, 2, 3) knee of a two-bone leg (lengths u, lo per leg) from hip to ankle, bent
    towards the ``pole`` direction (N, 2, 3). Out of reach: as straight / folded as it gets."""
    e = ankle - hip
    d = np.linalg.norm(e, axis=-1)
    d = np.clip(d, np.abs(u - lo) + 1e-6, u + lo - 1e-6)
    eh = e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-9)
    a = (u**2 - lo**2 + d**2) / (2 * d)
    h = np.sqrt(np.maximum(u**2 - a**2, 0.0))
    n = normalize(pole - np.sum(pole * eh, axis=-1, keepdims=True) * eh + 1e-9 * Y_AXIS)
    return hip + a[..., None] * eh + h[..., None] * n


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


def body_frame(root_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust horizontal heading of the body for any pelvis tilt (upright to lying):
    the horizontal part of the pelvis's forward (+Z) plus up (+Y) axes.
    Returns (yaw (N,), forward (N, 3), left (N, 3)), both horizontal unit vectors."""
    v = root_rot[..., :, 2] + root_rot[..., :, 1]
    v = v * np.array([1.0, 0.0, 1.0])
    bad = np.linalg.norm(v, axis=-1) < 1e-6
    v = np.where(bad[..., None], np.array([0.0, 0.0, 1.0]), v)
    yaw = np.arctan2(v[..., 0], v[..., 2])
    fwd = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=-1)
    left = np.stack([np.cos(yaw), np.zeros_like(yaw), -np.sin(yaw)], axis=-1)
    return yaw, fwd, left


def hips_world(geom: LegGeometry, root_rot: np.ndarray, root_pos: np.ndarray) -> np.ndarray:
    """(N, 2, 3) hip joint centres from the pelvis segment frame."""
    return root_pos[:, None] + np.einsum("nij,kj->nki", root_rot, geom.hip_in_root)


def solve_targets(dims: LegDims, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float,
                  tg: LegTargets, p) -> LegSolution:
    """Joint rotations for N poses from their targets; ``p`` is a NaturalLegParams.

    Foot on the floor: the ball at its target, the foot flat with its heading, the heel
    rising about the ball once the ankle would dorsiflex more than ``p.dorsi_max_deg``;
    knee by two-bone IK, bending towards ``knee_yaw``. Knee down: the knee on the floor
    a thigh's length from the hip (towards where the pelvis carries the thigh, or
    forward), the shank lying back along the floor, toes tucked under
    (``p.kneel_toe_pitch_deg``). In between, ankle target, knee direction and foot
    angles are blended by the kneel weight and the legs solved once more by IK.
    """
    g = dims.geom
    n = len(root_pos)
    u, lo = dims.thigh_len, dims.shank_len
    hip = hips_world(g, root_rot, root_pos)
    body_yaw, fwd, left = body_frame(root_rot)

    # --- foot on the floor
    ball = np.empty((n, 2, 3))
    ball[..., 0] = tg.ball_xz[..., 0]
    ball[..., 2] = tg.ball_xz[..., 1]
    ball[..., 1] = floor_y + dims.ball_height + tg.lift
    kneel = tg.kneel
    span = dims.span(tg.bend)
    need_heel = kneel < 1.0
    pitch_f = np.zeros((n, 2))
    if np.any(need_heel):
        pitch_f = _heel_pitch(dims, hip, ball, tg.yaw, tg.knee_yaw, np.radians(p.dorsi_max_deg),
                              np.radians(p.heel_pitch_max_deg), span)
    rf = foot_rotation(tg.yaw, pitch_f)
    ankle_f = ball - np.einsum("nkij,kj->nki", rf, g.ankle_to_ball)
    kdir_f = np.stack([np.sin(tg.knee_yaw), np.zeros((n, 2)), np.cos(tg.knee_yaw)], axis=-1)

    if np.any(kneel > 0.0):
        # --- knee down
        toe_pitch = np.radians(p.kneel_toe_pitch_deg)
        rk = foot_rotation(np.broadcast_to(body_yaw[:, None], (n, 2)), np.full((n, 2), toe_pitch))
        ankle_h = -np.einsum("nkj,kj->nk", rk[..., 1, :], g.ankle_to_ball) + dims.ball_height
        knee_y = floor_y + p.knee_contact_m
        thigh_dir = np.einsum("nij,kj->nki", root_rot, g.thigh / u[:, None])
        dirh = thigh_dir * np.array([1.0, 0.0, 1.0]) + p.kneel_knee_forward * fwd[:, None]
        dirh = normalize(dirh + 1e-9 * fwd[:, None])
        drop = np.maximum(hip[..., 1] - knee_y, 0.0)
        reach = np.sqrt(np.maximum(u**2 - drop**2, 0.0))
        knee_g = hip + reach[..., None] * dirh
        knee_g[..., 1] = np.maximum(knee_y, hip[..., 1] - u)
        rise = floor_y + ankle_h - knee_g[..., 1]
        back = np.sqrt(np.maximum(lo**2 - rise**2, 0.0))
        ankle_g = knee_g - back[..., None] * fwd[:, None]
        ankle_g[..., 1] = floor_y + ankle_h
        w = kneel[..., None]
        ankle_t = ankle_f + w * (ankle_g - ankle_f)
        kdir = normalize((1 - w) * kdir_f + w * normalize(knee_g - 0.5 * (hip + ankle_g) + 1e-9 * fwd[:, None]))
        yaw_t = tg.yaw + kneel * _wrap(body_yaw[:, None] - tg.yaw)
        pitch_t = pitch_f + kneel * (toe_pitch - pitch_f)
        rf = foot_rotation(yaw_t, pitch_t)
    else:
        ankle_t, kdir, yaw_t = ankle_f, kdir_f, tg.yaw
    toe_rot = axis_rotation("y", yaw_t)
    return two_bone_legs(g, root_rot, root_pos, hip, ankle_t, kdir, rf, toe_rot, span)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def two_bone_legs(g: LegGeometry, root_rot: np.ndarray, root_pos: np.ndarray, hip: np.ndarray, ankle: np.ndarray,
                  knee_dir: np.ndarray, foot_rot: np.ndarray, toe_rot: np.ndarray, span: np.ndarray) -> LegSolution:
    """Legs by two-bone IK: hip to ankle target, knee bending towards knee_dir (world,
    (N, 2, 3)); the foot gets foot_rot and the toes toe_rot (world, (N, 2, 3, 3)). A leg
    extends to at most ``span`` (N, 2) m; a target further away it points at."""
    n = len(root_pos)
    local = np.broadcast_to(np.eye(3), (n, 2, 6, 3, 3)).copy()
    rt = np.swapaxes(root_rot, -1, -2)
    thigh_rot = np.empty((n, 2, 3, 3))
    lower_rot = np.empty((n, 2, 3, 3))
    knee = np.empty((n, 2, 3))
    for k in range(2):
        w = np.einsum("nij,nj->ni", rt, ankle[:, k] - hip[:, k])
        dist = np.linalg.norm(w, axis=-1)
        flex, _ = hinge_angle_for_reach(g.thigh[k], g.shank[k], np.minimum(dist, span[:, k]), KNEE_SIGN)
        w0 = bone_end(g.thigh[k], g.shank[k], flex, KNEE_SIGN)
        # the knee bends towards knee_dir: the hinge axis (+X) is knee_dir x leg direction
        side = np.cross(np.einsum("nij,nj->ni", rt, knee_dir[:, k]), w)
        side = side + 1e-9 * X_AXIS
        hip_local = aim(w0, np.broadcast_to(X_AXIS, w0.shape), w, side)
        knee_local = hinge(flex, KNEE_SIGN)
        thigh_rot[:, k] = root_rot @ hip_local
        lower_rot[:, k] = thigh_rot[:, k] @ knee_local
        local[:, k, 0] = hip_local
        local[:, k, 1] = knee_local
        local[:, k, 2] = np.swapaxes(lower_rot[:, k], -1, -2) @ foot_rot[:, k]
        local[:, k, 4] = np.swapaxes(foot_rot[:, k], -1, -2) @ toe_rot[:, k]
        knee[:, k] = hip[:, k] + np.einsum("nij,j->ni", thigh_rot[:, k], g.thigh[k])
    ankle_pos = knee + np.einsum("nkij,kj->nki", lower_rot, g.shank)
    ball = ankle_pos + np.einsum("nkij,kj->nki", foot_rot, g.ankle_to_ball)
    return LegSolution(local, root_pos.copy(), ball, knee, thigh_rot, lower_rot, hip)
