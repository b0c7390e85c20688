"""The natural arm solver: clavicles that follow the hand, an elbow swivel that
follows where the hand is and how it is turned, never inside the torso.

Everything is computed for a left arm: the right arm's inputs are mirrored
(x -> -x) into "left space" in the torso (vt1) frame and the results mirrored
back, so both arms obey the same rules with the same parameters. Hand positions
are measured from the rest shoulder in arm lengths (L = upper arm + forearm) in
the vt1 frame: ``height`` (+up), ``forward`` (+Z) and ``lateral`` (+outwards).

1. **Clavicle** (sternoclavicular joint; the acromioclavicular joint stays at
   rest): elevation = ``elevation_max_deg`` x smoothstep of the hand's height
   between ``elevation_from`` and ``elevation_to``; protraction =
   ``protraction_max_deg`` x smoothstep of the hand's forward reach plus
   ``across_weight`` x how far it reaches across the body, between
   ``protraction_from`` and ``protraction_to``. Both smooth and bounded.
2. **Elbow flexion** from the law of cosines (``chains.hinge_angle_for_reach``);
   out of reach the arm is as straight as the bones allow and points at the target.
3. **Swivel**: the elbow's direction e (perpendicular to the shoulder-wrist axis n)
   is an angle phi in a reference frame (u, v) about n. The frame is the parallel
   transport, along the great circle from a pole to n, of a fixed frame at the pole;
   it is smooth for every n except the one *singular direction* n = -pole, which
   we put at ``singular_dir`` = up-and-back (60 degrees behind vertical): the wrist
   behind and above the shoulder, beyond the shoulder's extension range from below
   and about 30 degrees past full flexion from above. A continuous tangent frame on
   the whole sphere cannot exist (hairy ball theorem); a blend of "down" and
   "back/out" has two singular directions, both reachable (arm down-back-out and
   up-forward-across), so we use the transport, whose single singular direction is
   outside the shoulder's range. Of the singular directions tried (into the chest,
   straight medial, straight back, up-back, ...) up-back also gives the most
   natural frame: the best constant phi in it is within 0.2 cm of the
   feature rule below (benchmarks/elbow_study.py).
   phi = ``swivel_deg`` + ``swivel_height_deg`` x height + ``swivel_forward_deg`` x
   forward + ``swivel_lateral_deg`` x lateral, clipped to [``swivel_min_deg``,
   ``swivel_max_deg``]; phi = 0 is the elbow straight down for an arm reaching
   forward (``reference_frame``), positive = out. The frame itself raises the elbow
   with the hand (the fitted height term is ~0).
   Forearm roll: the back-of-hand normal h says how the user turned the forearm;
   the elbow direction that needs no pronation at the wrist is e_roll = h x n
   (|e_roll| <= 1). e = normalize(e_pos + ``roll_weight`` x e_roll) with
   ``roll_weight`` < 1, so the sum never vanishes: continuous (a hand turned
   against the elbow can turn it up to 1 / (1 - roll_weight) times faster).
4. **Torso**: an elliptic capsule around the vt4 ... vl5 chain moved
   ``torso_forward`` x shoulder half-width forward, semi-axes ``torso_half_width``
   x shoulder half-width (sideways, up/down) and ``torso_half_depth`` x it (front to
   back), widened by ``torso_margin_m`` for the arm's flesh. When the elbow or the
   forearm's middle would be inside, e is pushed along the capsule's outward normals
   (at that point and at the elbow circle's centre) in proportion to the depth, in
   ``avoid_steps`` steps, fading as the arm straightens: smooth in the input.
5. The shoulder's local rotation takes the bent arm's wrist onto n and its hinge
   axis onto n x e; the wrist joint takes the rotation that gives the hand the
   sensor's orientation exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..transforms import axis_rotation, cross, frame_from_axes, norm, normalize
from .arms import ELBOW_SIGN, ArmGeometry, shoulder_position
from .chains import bone_end, hinge, hinge_angle_for_reach

MIRROR = np.array([-1.0, 1.0, 1.0])
AVOID_GAIN = 2.0  # elbow-direction push per unit of penetration (one step)
AVOID_RADIUS_M = 0.03  # elbow-circle radius at which the push is half strength


@dataclass(frozen=True)
class NaturalArmParams:
    """Named parameters of the natural arm rules (module docstring; docs/solvers.md).
    Lengths in arm lengths unless named _m; numbers from benchmarks/elbow_study.py."""

    # clavicle
    elevation_max_deg: float = 30.0
    elevation_from: float = -0.1
    elevation_to: float = 1.0
    protraction_max_deg: float = 20.0
    protraction_from: float = 0.1
    protraction_to: float = 0.9
    across_weight: float = 0.5
    # swivel
    singular_dir: tuple[float, float, float] = (0.0, 0.5, -0.87)  # left space, vt1 frame: up-back
    swivel_deg: float = 26.0
    swivel_height_deg: float = 0.0
    swivel_forward_deg: float = 35.0
    swivel_lateral_deg: float = 12.5
    swivel_min_deg: float = -60.0
    swivel_max_deg: float = 120.0
    roll_weight: float = 0.85
    # torso
    torso_half_width: float = 0.75
    torso_half_depth: float = 0.5
    torso_forward: float = 0.25
    torso_margin_m: float = 0.03
    avoid_steps: int = 4


def smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((np.asarray(x) - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _mirror(geom: ArmGeometry) -> np.ndarray:
    return geom.mirror


def arm_length(geom: ArmGeometry) -> float:
    return geom.length


def rest_shoulder_in_vt1(geom: ArmGeometry) -> np.ndarray:
    return geom.rest_shoulder


@dataclass(frozen=True)
class ArmRows:
    """Both arms of B avatars as 2B rows (left arms, then right arms) with each row's own
    rest geometry, so one call solves every arm: the right arms run in left space like
    the left ones. Built by :func:`arm_rows`; fields (2B, 3) unless noted."""

    upper: np.ndarray
    lower: np.ndarray
    outward: np.ndarray  # (2B,) +1 left, -1 right
    mirror: np.ndarray
    clavicle_offsets: tuple[np.ndarray, np.ndarray, np.ndarray]
    rest_shoulder: np.ndarray
    length: np.ndarray  # (2B,) upper arm + forearm, m
    torso: Torso  # points (2B, K, 3), semi-axes (2B,)
    joints: np.ndarray  # (2, 5): each side's sternoclavicular .. radiocarpal

    def side(self, k: int) -> ArmRows:
        """The rows of one side (0 left, 1 right) alone."""
        b = len(self.outward) // 2
        sel = slice(k * b, (k + 1) * b)
        t = self.torso
        return ArmRows(self.upper[sel], self.lower[sel], self.outward[sel], self.mirror[sel],
                       tuple(o[sel] for o in self.clavicle_offsets), self.rest_shoulder[sel], self.length[sel],
                       Torso(t.points[sel], t.half_width[sel], t.half_depth[sel]), self.joints[k:k + 1])


def arm_rows(skeleton, params: NaturalArmParams, b: int) -> ArmRows:
    """The rows for B avatars of one :class:`~avatar_server.skeleton.Skeleton` or of a
    :class:`~avatar_server.solvers.batch.SkeletonBatch` of B skeletons."""
    off = skeleton.offsets_m
    joints = np.array([ArmGeometry(skeleton, side).joints for side in "lr"])

    def rows(a: np.ndarray) -> np.ndarray:  # (2, ..., k) per side -> (2B, k)
        a = np.broadcast_to(a[:, None] if a.ndim == 2 else a, (2, b) + a.shape[-1:])
        return a.reshape((2 * b,) + a.shape[2:])

    sc, ac, sh, el, wr = (off[..., joints[:, i], :] for i in range(5))  # (2, 3) or (B, 2, 3)
    if off.ndim == 3:
        sc, ac, sh, el, wr = (np.swapaxes(x, 0, 1) for x in (sc, ac, sh, el, wr))
    outward = np.repeat([1.0, -1.0], b)
    upper, lower = rows(el), rows(wr)
    clav = (rows(sc), rows(ac), rows(sh))
    torsos = [torso_shape(ArmGeometry(skeleton, side), params) for side in "lr"]
    pts = np.stack([t.points for t in torsos])  # (2, K, 3) or (2, B, K, 3)
    pts = np.broadcast_to(pts[:, None] if pts.ndim == 3 else pts, (2, b) + pts.shape[-2:]).reshape(2 * b, -1, 3)
    half = [np.broadcast_to([t.half_width, t.half_depth], (b, 2)) if np.ndim(t.half_width) == 0
            else np.stack([t.half_width, t.half_depth], axis=-1) for t in torsos]
    half = np.concatenate(half)
    return ArmRows(upper, lower, outward, np.stack([outward, np.ones(2 * b), np.ones(2 * b)], axis=-1), clav,
                   clav[0] + clav[1] + clav[2],
                   np.linalg.norm(upper, axis=-1) + np.linalg.norm(lower, axis=-1),
                   Torso(pts, half[:, 0], half[:, 1]), joints)


def hand_features(geom, vt1_rot: np.ndarray, vt1_pos: np.ndarray, wrist_target: np.ndarray) -> np.ndarray:
    """(B, 3) hand position from the rest shoulder, vt1 frame, left space, in arm lengths:
    columns lateral (+out), height (+up), forward (+Z). geom: an :class:`ArmGeometry` or
    :class:`ArmRows`."""
    rel = np.einsum("bji,bj->bi", vt1_rot, wrist_target - vt1_pos) - geom.rest_shoulder
    return rel * geom.mirror / np.asarray(geom.length)[..., None]


def clavicle_rotation(geom: ArmGeometry, q: np.ndarray, p: NaturalArmParams) -> np.ndarray:
    """(B, 3, 3) sternoclavicular local rotation from hand features q (B, 3)."""
    lat, height, fwd = q[:, 0], q[:, 1], q[:, 2]
    elev = np.radians(p.elevation_max_deg) * smoothstep(height, p.elevation_from, p.elevation_to)
    reach = fwd + p.across_weight * np.maximum(-lat, 0.0)
    prot = np.radians(p.protraction_max_deg) * smoothstep(reach, p.protraction_from, p.protraction_to)
    # left arm: +Z rotation lifts the +X clavicle; -Y rotation swings it forward
    return axis_rotation("y", -geom.outward * prot) @ axis_rotation("z", geom.outward * elev)


@lru_cache(maxsize=16)
def _pole_frame(singular_dir: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The pole (-singular_dir) and the reference direction there: the transport of
    "down" from "forward" (well defined: the pole is not straight back)."""
    pole = -normalize(np.asarray(singular_dir, dtype=float))
    u_pole = transport(np.array([0.0, 0.0, 1.0]), pole[None], np.array([0.0, -1.0, 0.0]))[0]
    return pole, normalize(u_pole - (u_pole @ pole) * pole)


def transport(p: np.ndarray, n: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v (3,) by the smallest rotation taking unit p (3,) onto unit n (B, 3)."""
    c = n @ p
    k = cross(p, n)
    return v * c[:, None] + cross(k, v) + k * ((k @ v) / np.maximum(1.0 + c, 1e-9))[:, None]


def reference_frame(n: np.ndarray, p: NaturalArmParams) -> tuple[np.ndarray, np.ndarray]:
    """Swivel reference (u, v) (B, 3) perpendicular to n (B, 3, unit, left space, vt1 frame).

    u is the transport, from the pole (-singular_dir) to n, of the direction that is
    "down" for an arm reaching straight forward; v = n x u. Smooth except at
    n = singular_dir."""
    pole, u_pole = _pole_frame(tuple(p.singular_dir))
    u = normalize(transport(pole, n, u_pole))
    u = normalize(u - np.sum(u * n, axis=-1, keepdims=True) * n)
    return u, cross(n, u)


def swivel_angle(q: np.ndarray, p: NaturalArmParams) -> np.ndarray:
    lat, height, fwd = q[:, 0], q[:, 1], q[:, 2]
    phi = p.swivel_deg + p.swivel_height_deg * height + p.swivel_forward_deg * fwd + p.swivel_lateral_deg * lat
    return np.radians(np.clip(phi, p.swivel_min_deg, p.swivel_max_deg))


def elbow_direction(n: np.ndarray, q: np.ndarray, back_of_hand: np.ndarray, p: NaturalArmParams) -> np.ndarray:
    """(B, 3) unit elbow direction perpendicular to n, before torso avoidance (left space)."""
    u, v = reference_frame(n, p)
    phi = swivel_angle(q, p)
    e = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    if p.roll_weight:
        e = e + p.roll_weight * cross(back_of_hand, n)
    e = e - np.sum(e * n, axis=-1, keepdims=True) * n
    return normalize(e)


@dataclass(frozen=True)
class Torso:
    """Elliptic capsule (left space, vt1 frame): polyline ``points`` (K, 3), semi-axes (m);
    or one capsule per row: points (N, K, 3), semi-axes (N,)."""

    points: np.ndarray
    half_width: float
    half_depth: float


def torso_shape(geom: ArmGeometry, p: NaturalArmParams) -> Torso:
    """The torso capsule from the skeleton's rest spine (vt1 .. vl5 and the hips)."""
    skel = geom.skeleton
    rest = skel.rest_positions_m
    vt1 = rest[..., skel.index("vt1"), :]
    half = np.abs(rest[..., geom.joints[2], 0] - vt1[..., 0])  # half the shoulder width
    # the chest's centre line: the spine moved forward (the ribcage is in front of the
    # vertebral bodies), from mid-chest (below the neck) down to the lumbar spine
    names = ("vt4", "vt8", "vt12", "vl5")
    forward = np.zeros(np.shape(half) + (3,))
    forward[..., 2] = p.torso_forward * half
    pts = rest[..., skel.indices(*names), :] - vt1[..., None, :] + forward[..., None, :]
    if np.ndim(half) == 0:
        half = float(half)
    return Torso(pts, p.torso_half_width * half + p.torso_margin_m, p.torso_half_depth * half + p.torso_margin_m)


def torso_depth(torso: Torso, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Penetration (>0 inside, in units of the semi-axes) of points x (..., N, 3) into the
    capsule (one for all, or row n's for x[..., n, :]), and the outward normal there."""
    hw = np.asarray(torso.half_width, dtype=float)[..., None]
    hd = np.asarray(torso.half_depth, dtype=float)[..., None]
    scale = np.concatenate([1.0 / hw, 1.0 / hw, 1.0 / hd], axis=-1)[..., None, :]  # (1 | N, 1, 3)
    a = torso.points[..., :-1, :]
    ab = torso.points[..., 1:, :] - a
    rel = x[..., None, :] - a  # (..., N, S, 3)
    t = np.clip(np.sum(rel * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
    v = (rel - t[..., None] * ab) * scale
    d2 = np.sum(v * v, axis=-1)
    k = np.argmin(d2, axis=-1)[..., None]
    best = np.take_along_axis(v, k[..., None], axis=-2)[..., 0, :]
    depth = 1.0 - np.sqrt(np.take_along_axis(d2, k, axis=-1)[..., 0])
    return depth, normalize(best * scale[..., 0, :])


def avoid_torso(torso: Torso, sh: np.ndarray, wrist: np.ndarray, n: np.ndarray, along: np.ndarray,
                radius: np.ndarray, e: np.ndarray, steps: int) -> np.ndarray:
    """Push the elbow direction e out of the torso capsule (all left space, vt1 frame).
    The push fades out as the arm straightens (radius -> 0), where turning the elbow
    about the axis no longer moves it: no fast upper-arm roll for nothing."""
    fade = (radius / (radius + AVOID_RADIUS_M))[:, None]
    centre = sh + along[:, None] * n
    _, away = torso_depth(torso, centre)  # away from the torso, seen from the circle's centre
    for _ in range(steps):
        elbow = centre + radius[:, None] * e
        depth, normal = torso_depth(torso, np.stack([elbow, 0.5 * (elbow + wrist)]))  # (2, N)
        push = np.maximum(depth, 0.0)[..., None] * (normal + away)
        e = e + (AVOID_GAIN * fade) * (push[0] + push[1])
        e = normalize(e - np.sum(e * n, axis=-1, keepdims=True) * n)
    return e


def solve_arm_natural(
    geom: ArmGeometry,
    vt1_rot: np.ndarray,
    vt1_pos: np.ndarray,
    wrist_target: np.ndarray,
    hand_rot: np.ndarray,
    local_rot: np.ndarray,
    params: NaturalArmParams = NaturalArmParams(),
) -> np.ndarray:
    """Fill the clavicle (sternoclavicular), shoulder, elbow and wrist local rotations of
    one arm in ``local_rot`` (B, J, 3, 3). vt1_rot/vt1_pos: world frame of vt1 (where the
    clavicle hangs); wrist_target (B, 3) m and hand_rot (B, 3, 3): the hand segment's
    world frame from its sensor. Returns (B,) bool: wrist target reached."""
    one = arm_rows(geom.skeleton, params, len(vt1_pos)).side(0 if geom.outward > 0 else 1)
    rot, reached = _solve_rows(one, vt1_rot, vt1_pos, wrist_target, hand_rot, params)
    local_rot[:, geom.joints[[0, 2, 3, 4]]] = rot
    return reached


def solve_arms_natural(
    rows: ArmRows,
    vt1_rot: np.ndarray,
    vt1_pos: np.ndarray,
    wrist_target: np.ndarray,
    hand_rot: np.ndarray,
    local_rot: np.ndarray,
    params: NaturalArmParams = NaturalArmParams(),
) -> np.ndarray:
    """Both arms of B avatars in one call: wrist_target (B, 2, 3) m and hand_rot
    (B, 2, 3, 3), left then right, otherwise as :func:`solve_arm_natural`. Returns (B, 2)
    bool: each wrist target reached."""
    b = len(vt1_pos)
    two = np.concatenate
    rot, reached = _solve_rows(rows, two([vt1_rot, vt1_rot]), two([vt1_pos, vt1_pos]),
                               two([wrist_target[:, 0], wrist_target[:, 1]]),
                               two([hand_rot[:, 0], hand_rot[:, 1]]), params)
    rot = rot.reshape(2, b, 4, 3, 3)
    for k in range(2):
        local_rot[:, rows.joints[k, [0, 2, 3, 4]]] = rot[k]
    return reached.reshape(2, b).T


def _solve_rows(rows: ArmRows, vt1_rot: np.ndarray, vt1_pos: np.ndarray, wrist_target: np.ndarray,
                hand_rot: np.ndarray, p: NaturalArmParams) -> tuple[np.ndarray, np.ndarray]:
    """The arm rules for N rows: (N, 4, 3, 3) sternoclavicular, shoulder, elbow and wrist
    local rotations, and (N,) bool wrist target reached."""
    m = rows.mirror
    q = hand_features(rows, vt1_rot, vt1_pos, wrist_target)
    clav = clavicle_rotation(rows, q, p)
    sh_pos, parent_rot = shoulder_position(rows, vt1_rot, vt1_pos, clav)
    # the arm in left space, vt1 frame
    sh = np.einsum("bji,bj->bi", vt1_rot, sh_pos - vt1_pos) * m
    wr = np.einsum("bji,bj->bi", vt1_rot, wrist_target - vt1_pos) * m
    w = wr - sh
    dist = norm(w)
    n = np.where(dist[:, None] > 1e-9, w / np.maximum(dist, 1e-12)[:, None], np.array([0.0, -1.0, 0.0]))
    flex, reached = hinge_angle_for_reach(rows.upper, rows.lower, dist, ELBOW_SIGN)
    w0 = bone_end(rows.upper, rows.lower, flex, ELBOW_SIGN)
    d0 = norm(w0)
    along = np.sum(w0 * rows.upper, axis=-1) / d0
    radius = np.sqrt(np.maximum(np.sum(rows.upper * rows.upper, axis=-1) - along**2, 0.0))
    outward = rows.outward[:, None]
    back = np.einsum("bji,bj->bi", vt1_rot, hand_rot[:, :, 0]) * outward * m
    e = elbow_direction(n, q, back, p)
    if p.avoid_steps:
        e = avoid_torso(rows.torso, sh, np.where(reached[:, None], wr, sh + n * d0[:, None]),
                        n, along, radius, e, p.avoid_steps)
    # back to the real side; then into the shoulder's parent (acromioclavicular) frame
    n_p = np.einsum("bji,bj->bi", clav, n * m)
    b_p = np.einsum("bji,bj->bi", clav, cross(n, e) * outward * m)
    x_axis = np.array([1.0, 0.0, 0.0])
    bent = frame_from_axes(np.broadcast_to(x_axis, w0.shape), w0)  # the bent arm's hinge and axis
    out = np.empty((len(w), 4, 3, 3))
    out[:, 0] = clav
    out[:, 1] = frame_from_axes(b_p, n_p) @ np.swapaxes(bent, -1, -2)
    out[:, 2] = hinge(flex, ELBOW_SIGN)
    forearm_world = parent_rot @ out[:, 1] @ out[:, 2]
    out[:, 3] = np.swapaxes(forearm_world, -1, -2) @ hand_rot
    return out, reached
