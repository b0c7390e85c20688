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
   Reach: when the straight arm would fall short of the wrist target, the clavicle
   turns further, about clavicle x (shoulder to target), by the angle that puts the
   target at the arm's full reach (exact: a circle against a sphere), through a
   smooth max(., 0) that starts about ``REACH_SOFT_M`` before the arm locks straight,
   at most ``reach_clavicle_deg``, faded where the clavicle points along the arm
   (:func:`_reach_with_clavicle`). People reach with the shoulder girdle; in the dev
   clips the synthesized wrist targets were out of the arm's reach in a quarter to
   four fifths of the frames, about 1 cm short.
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
   Hand axis: a wrist bends little, so the forearm tends to point along the hand.
   The elbow that would make it do so lies a forearm's length back from the wrist
   along the hand's long axis (-Y of the hand segment); e turns about n towards
   that elbow's direction e_hand by ``hand_axis_weight`` x psi x (1 + cos psi) / 2,
   psi the signed angle from e to e_hand, times min(1, r / ``hand_axis_fade``), r
   the distance of that elbow from the shoulder-wrist axis in forearm lengths. The
   turn fades to nothing as e_hand comes opposite e (psi -> +-pi) and as e_hand
   becomes undefined (r -> 0), so e stays continuous; it turns at most about
   1 + 0.7 x ``hand_axis_weight`` times as fast as its inputs. With it the roll
   weight came down from 0.85 to 0.6 (the two both read the hand's turn; less
   amplification, same elbows). Dev clips, exact wrists, solved shoulders
   (benchmarks/elbow_study.py): elbows 4.45 cm before, 3.98 with both.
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
from functools import cached_property, lru_cache

import numpy as np

from ..transforms import EPS, cross, normalize
from .arms import ArmGeometry
from .chains import reach_turn, smoothstep

MIRROR = np.array([-1.0, 1.0, 1.0])
AVOID_GAIN = 2.0  # elbow-direction push per unit of penetration (one step)
REACH_SOFT_M = 0.01  # m: the clavicle starts topping up the arm's reach about this far short of it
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
    roll_weight: float = 0.6
    hand_axis_weight: float = 0.4
    hand_axis_fade: float = 0.3  # forearm lengths
    reach_clavicle_deg: float = 30.0
    # torso
    torso_half_width: float = 0.75
    torso_half_depth: float = 0.5
    torso_forward: float = 0.25
    torso_margin_m: float = 0.03
    avoid_steps: int = 4


def _mirror(geom: ArmGeometry) -> np.ndarray:
    return geom.mirror


def arm_length(geom: ArmGeometry) -> float:
    return geom.length


def rest_shoulder_in_vt1(geom: ArmGeometry) -> np.ndarray:
    return geom.rest_shoulder


# The solver runs on a live tick's few arms, where every numpy call costs more than its
# arithmetic: the helpers below take their constants precomputed (on the ArmRows, or per
# parameter set) and build small matrices by one gather from a vector of their entries.


# Above this many elements a sum over a last axis of 3 adds the three components as
# arrays: numpy's reduction over a short last axis costs several times the additions (same
# result, bit for bit: the reduction adds them in the same order).
_SUM3_LARGE = 768


def _sum3(p: np.ndarray) -> np.ndarray:
    """(...) sums over the last axis of p (..., 3)."""
    if p.size <= _SUM3_LARGE:
        return p.sum(axis=-1)
    return p[..., 0] + p[..., 1] + p[..., 2]


def _times(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(..., k) products v @ m of rows v (..., S, 3) and one matrix m (3, k), as one product
    over all rows when there are many: a stacked product runs one matrix product per leading
    index. Only for S > 1, where that is a matrix-matrix product that rounds as the big one
    does (S = 1 runs a vector-matrix product, which rounds differently)."""
    if v.size <= _SUM3_LARGE or v.ndim < 2 or v.shape[-2] < 2:
        return v @ m
    rows = v.reshape(-1, 3)
    out = np.empty((len(rows), m.shape[-1]))
    # in chunks that OpenBLAS runs on one thread (on a busy machine more threads cost more)
    step = _BLAS_ONE_THREAD // (3 * m.shape[-1])
    for i in range(0, len(rows), step):
        np.matmul(rows[i:i + step], m, out=out[i:i + step])
    return out.reshape(v.shape[:-1] + m.shape[-1:])


_BLAS_ONE_THREAD = 65536  # m n k of a matrix product, well below where OpenBLAS takes more threads


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 1) dot products over the last axis."""
    return _sum3(a * b)[..., None]


def _unit(v: np.ndarray) -> np.ndarray:
    """Unit vectors over the last axis; zero vectors stay zero."""
    return v / np.maximum(np.sqrt(_dot(v, v)), EPS)


def _clip(x: np.ndarray, lo, hi) -> np.ndarray:
    return np.minimum(np.maximum(x, lo), hi)


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrices [v]x with [v]x @ y = v x y, for v (..., 3)."""
    return (v[..., _SKEW_IDX] * _SKEW_SIGN).reshape(v.shape + (3,))


_SKEW_IDX = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])
# the hinge Rx(-flex) = _RX_ONE + cos(flex) _RX_COS + sin(flex) _RX_SIN (elbow sign -1)
_RX_ONE = np.diag([1.0, 0.0, 0.0])
_RX_COS = np.diag([0.0, 1.0, 1.0])
_RX_SIN = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# The clavicle Ry(-o prot) Rz(o elev) gathered from [cos(elev, prot, phi), sin(elev, prot,
# phi), cos(prot) cos(elev), cos(prot) sin(elev), sin(prot) cos(elev), sin(prot) sin(elev)]
# times a sign (o = +1 left, -1 right; 0 for the zero entry).
_CLAV_IDX = np.array([6, 7, 4, 3, 0, 0, 8, 9, 1])
_CLAV_SIGN = np.array([1.0, -1.0, -1.0, 1.0, 1.0, 0.0, 1.0, -1.0, 1.0])
_CLAV_SIDE = np.array([0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0])  # the entries that flip with o
# The bent arm's frame, transposed (rows x, y, z: frame_from_axes(+X, w0)), gathered from
# [y (3), s, yx y / s (3), y / s (3)] with y = w0 / |w0| and s = sqrt(yy^2 + yz^2).
_BENT_IDX = np.array([3, 5, 6, 0, 1, 2, 0, 9, 8])
_BENT_SIGN = np.array([1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 0.0, -1.0, 1.0])


def _clavicle_sign(outward: np.ndarray) -> np.ndarray:
    """(..., 9) gather signs of the clavicle matrix for sides ``outward`` (...,)."""
    o = np.asarray(outward, dtype=float)[..., None]
    return _CLAV_SIGN * np.where(_CLAV_SIDE > 0, o, 1.0)


def _clavicle_from_trig(c: np.ndarray, s: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """(..., 3, 3) sternoclavicular rotations from c = cos and s = sin (..., 3) of
    (elevation, protraction, any) and the side's gather signs (:func:`_clavicle_sign`)."""
    cs = np.concatenate([c, s], axis=-1)
    prod = cs[..., 1::3, None] * cs[..., None, 0::3]  # (cos, sin) of prot x (cos, sin) of elev
    vals = np.concatenate([cs, prod.reshape(prod.shape[:-2] + (4,))], axis=-1)
    return (vals[..., _CLAV_IDX] * sign).reshape(c.shape[:-1] + (3, 3))


@dataclass(frozen=True)
class _Rules:
    """One parameter set's constants: the hand features q (..., 3) map to
    x = q @ features + offset + min(lateral, 0) * across = (height, reach, swivel in
    degrees), then to (elevation, protraction, swivel) in radians."""

    features: np.ndarray
    offset: np.ndarray
    across: np.ndarray
    lo: np.ndarray
    span: np.ndarray
    clip_lo: np.ndarray
    clip_hi: np.ndarray
    max_rad: np.ndarray  # (2,) elevation and protraction at full smoothstep
    swivel_frame: np.ndarray  # (3, 8): n @ it gives the swivel reference's terms (:func:`_swivel_u`)


@lru_cache(maxsize=16)
def _rules(p: NaturalArmParams) -> _Rules:
    features = np.array([[0.0, 0.0, p.swivel_lateral_deg], [1.0, 0.0, p.swivel_height_deg],
                         [0.0, 1.0, p.swivel_forward_deg]])
    return _Rules(features, np.array([0.0, 0.0, p.swivel_deg]), np.array([0.0, -p.across_weight, 0.0]),
                  np.array([p.elevation_from, p.protraction_from, 0.0]),
                  np.array([p.elevation_to - p.elevation_from, p.protraction_to - p.protraction_from, 1.0]),
                  np.array([0.0, 0.0, p.swivel_min_deg]), np.array([1.0, 1.0, p.swivel_max_deg]),
                  np.radians([p.elevation_max_deg, p.protraction_max_deg]), _swivel_frame(tuple(p.singular_dir)))


def _angles(q: np.ndarray, k: _Rules) -> np.ndarray:
    """(..., 3) clavicle elevation, clavicle protraction and elbow swivel (rad) from the
    hand features q (..., 3) (module docstring, rules 1 and 3)."""
    x = _times(q, k.features) + k.offset + np.minimum(q[..., :1], 0.0) * k.across
    t = _clip((x - k.lo) / k.span, k.clip_lo, k.clip_hi)
    s = t[..., :2]
    return np.concatenate([k.max_rad * (s * s * (3.0 - 2.0 * s)), np.radians(t[..., 2:])], axis=-1)


def _in_vt1(vt1_rot: np.ndarray, vt1_pos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Points x (B, S, 3) in the vt1 frame (B, 3, 3), (B, 3)."""
    return (x - vt1_pos[:, None]) @ vt1_rot


def hand_features(geom, vt1_rot: np.ndarray, vt1_pos: np.ndarray, wrist_target: np.ndarray) -> np.ndarray:
    """(B, 3) hand position from the rest shoulder, vt1 frame, left space, in arm lengths:
    columns lateral (+out), height (+up), forward (+Z). geom: an :class:`ArmGeometry`."""
    rel = _in_vt1(vt1_rot, vt1_pos, wrist_target[:, None])[:, 0] - geom.rest_shoulder
    return rel * geom.mirror / np.asarray(geom.length)[..., None]


def clavicle_rotation(geom: ArmGeometry, q: np.ndarray, p: NaturalArmParams) -> np.ndarray:
    """(B, 3, 3) sternoclavicular local rotation from hand features q (B, 3)."""
    # left arm: +Z rotation lifts the +X clavicle; -Y rotation swings it forward
    ang = _angles(q, _rules(p))
    return _clavicle_from_trig(np.cos(ang), np.sin(ang), _clavicle_sign(geom.outward))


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


def _swivel_frame(singular_dir: tuple[float, float, float]) -> np.ndarray:
    """(3, 8) matrix T with n @ T = [lin (3), p x n (3), n.p, n.(v x p)] for the pole p and
    its reference v: :func:`transport` (p, n, v) = lin + (p x n) n.(v x p) / (1 + n.p), as
    (p x n) x v = n (p.v) - p (n.v) and (p x n).v = n.(v x p)."""
    p, v = _pole_frame(singular_dir)
    lin = np.outer(p, v) - np.outer(v, p) + (p @ v) * np.eye(3)
    return np.concatenate([lin, -_skew(p), p[:, None], np.cross(v, p)[:, None]], axis=1)


def _swivel_u(n: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """(..., 3) unit swivel reference u perpendicular to unit n (..., 3) (:func:`reference_frame`)."""
    g = _times(n, frame)
    u = g[..., :3] + g[..., 3:6] * (g[..., 7:] / np.maximum(1.0 + g[..., 6:7], 1e-9))
    return _unit(u - _dot(u, n) * n)


def reference_frame(n: np.ndarray, p: NaturalArmParams) -> tuple[np.ndarray, np.ndarray]:
    """Swivel reference (u, v) (B, 3) perpendicular to n (B, 3, unit, left space, vt1 frame).

    u is the transport, from the pole (-singular_dir) to n, of the direction that is
    "down" for an arm reaching straight forward; v = n x u. Smooth except at
    n = singular_dir."""
    u = _swivel_u(n, _rules(p).swivel_frame)
    return u, cross(n, u)


def swivel_angle(q: np.ndarray, p: NaturalArmParams) -> np.ndarray:
    return _angles(q, _rules(p))[..., 2]


def _elbow(n: np.ndarray, n_cross: np.ndarray, u: np.ndarray, cos_phi: np.ndarray, sin_phi: np.ndarray,
           roll: np.ndarray) -> np.ndarray:
    """Unit elbow direction cos(phi) u + sin(phi) n x u + roll x n made perpendicular to n;
    n_cross = [n]x (:func:`_skew`), cos_phi and sin_phi (..., 1), roll = roll_weight x back of hand."""
    e = cos_phi * u + (n_cross @ (sin_phi * u - roll)[..., None])[..., 0]
    return _unit(e - _dot(e, n) * n)


def _soft_max0(x: np.ndarray, soft: float) -> np.ndarray:
    """A smooth max(x, 0): 0.5 (x + sqrt(x^2 + soft^2)), never below x."""
    return 0.5 * (x + np.sqrt(x * x + soft * soft))


def _reach_with_clavicle(clav: np.ndarray, sc: np.ndarray, sh: np.ndarray, wrist: np.ndarray, n: np.ndarray,
                         reach_m: np.ndarray, m: np.ndarray, max_rad: float) -> np.ndarray:
    """The sternoclavicular rotations (..., 3, 3) turned further so the shoulder comes
    towards a wrist target beyond the straight arm's reach ``reach_m`` (m). sc and sh: the
    clavicle's ends, wrist the target, n the unit shoulder-to-target axis, left space; m
    the mirror into it. The turn is about a = clavicle x n, the axis that brings the
    shoulder most directly towards the target, by the angle theta* that puts the target at
    exactly the arm's reach (a circle against a sphere: A cos + B sin = C), taken through a
    smooth max(theta*, 0) and a smooth min(., ``max_rad``) so it starts before the arm locks
    straight and never kinks; it fades out where the clavicle points along the arm (a is
    undefined). Continuous in the inputs; a target in reach by more than a few cm is left
    alone."""
    v = sh - sc
    p = wrist - sc
    d = _sum3(np.stack((v, v, p, p, p), -2) * np.stack((v, n, v, n, p), -2))
    vv, vn, pv, pn, pp = d[..., 0], d[..., 1], d[..., 2], d[..., 3], d[..., 4]
    length = np.sqrt(vv)
    need, lever = reach_turn(vv, vn, pv, pn, pp, reach_m)
    soft = REACH_SOFT_M / np.maximum(length, 1e-3)  # the soft corner, as an angle
    turn = max_rad - _soft_max0(max_rad - _soft_max0(need, soft), soft)
    turn = turn * smoothstep(lever / np.maximum(length, 1e-12), 0.05, 0.2)
    k = _skew(cross(v, n) / np.maximum(lever, 1e-12)[..., None])
    st, ct = np.sin(turn)[..., None, None], np.cos(turn)[..., None, None]
    rot = np.eye(3) + st * k + (1.0 - ct) * (k @ k)  # left space
    return (rot * (m[..., :, None] * m[..., None, :])) @ clav  # M R M: the same turn on the real side


def toward_hand_axis(n: np.ndarray, e: np.ndarray, wrist: np.ndarray, shoulder: np.ndarray, hand_down: np.ndarray,
                     forearm_m, p: NaturalArmParams) -> np.ndarray:
    """Turn the unit elbow direction e (..., 3) about the unit shoulder-wrist axis n towards
    the elbow that puts the forearm along the hand's long axis ``hand_down`` (unit, the
    hand segment's -Y), faded so it stays continuous (module docstring, step 3). wrist and
    shoulder (..., 3) m, forearm_m the forearm's length (m, broadcasts); left space."""
    toward = wrist - shoulder - np.asarray(forearm_m)[..., None] * hand_down  # that elbow, from the shoulder
    side = cross(n, e)
    d = _sum3(np.stack((e, side, n, toward), -2) * toward[..., None, :])
    te, ts, tn, tt = d[..., 0], d[..., 1], d[..., 2], d[..., 3]
    psi = np.arctan2(ts, te)  # e and side are perpendicular to n: the angle about n
    r = np.sqrt(np.maximum(tt - tn * tn, 0.0)) / forearm_m  # its distance from the axis
    turn = p.hand_axis_weight * psi * (0.5 + 0.5 * np.cos(psi)) * np.minimum(1.0, r / p.hand_axis_fade)
    return np.cos(turn)[..., None] * e + np.sin(turn)[..., None] * side


def elbow_direction(n: np.ndarray, q: np.ndarray, back_of_hand: np.ndarray, p: NaturalArmParams) -> np.ndarray:
    """(B, 3) unit elbow direction perpendicular to n, before torso avoidance (left space)."""
    k = _rules(p)
    phi = _angles(q, k)[..., 2:]
    return _elbow(n, _skew(n), _swivel_u(n, k.swivel_frame), np.cos(phi), np.sin(phi), p.roll_weight * back_of_hand)


@dataclass(frozen=True)
class Torso:
    """Elliptic capsule (left space, vt1 frame): polyline ``points`` (K, 3), semi-axes (m);
    or one capsule per row: points (N, K, 3), semi-axes (N,)."""

    points: np.ndarray
    half_width: float
    half_depth: float

    @cached_property
    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The polyline's segment starts a and vectors ab (..., K-1, 3), |ab|^2 (..., K-1),
        and 1 / semi-axes (..., 1, 3) (width, width, depth)."""
        hw = np.asarray(self.half_width, dtype=float)[..., None]
        hd = np.asarray(self.half_depth, dtype=float)[..., None]
        a = self.points[..., :-1, :]
        ab = self.points[..., 1:, :] - a
        return a, ab, np.sum(ab * ab, axis=-1), np.concatenate([1.0 / hw, 1.0 / hw, 1.0 / hd], axis=-1)[..., None, :]

    @cached_property
    def _by_arms(self) -> dict:
        return {}

    def segments_arms_last(self, arms: tuple[int, ...]) -> tuple[np.ndarray, ...]:
        """:attr:`segments` of each of the arms of shape ``arms`` (the capsule's rows broadcast
        against it), arms last: a and ab (K-1, 3, R), |ab|^2 (K-1, R), 1 / semi-axes (3, R)."""
        if arms not in self._by_arms:
            a, ab, ab2, scale = self.segments
            self._by_arms[arms] = (_arms_last(a, arms, a.shape[-2:]), _arms_last(ab, arms, ab.shape[-2:]),
                                   _arms_last(ab2, arms, ab2.shape[-1:]), _arms_last(scale[..., 0, :], arms))
        return self._by_arms[arms]


def _arms_last(v: np.ndarray, arms: tuple[int, ...], core: tuple[int, ...] = (3,)) -> np.ndarray:
    """v (..., *core), broadcast to the arms' shape, as a contiguous (*core, R) array of the
    R arms."""
    v = np.broadcast_to(v, arms + core).reshape((-1,) + core)
    return np.ascontiguousarray(np.moveaxis(v, 0, -1))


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


def _torso_nearest(segments: tuple[np.ndarray, ...], x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Penetration (..., N) of points x (..., N, 3) into the capsule of ``segments``
    (:attr:`Torso.segments`, as :func:`torso_depth`) and the nearest point's offset from the
    centre line in units of the semi-axes (..., N, 3)."""
    a, ab, ab2, scale = segments
    rel = x[..., None, :] - a  # (..., N, S, 3)
    t = _clip(_sum3(rel * ab) / ab2, 0.0, 1.0)
    v = (rel - t[..., None] * ab) * scale
    d2 = _sum3(v * v)
    # the nearest segment of each point, as indices into the flattened (points, segments)
    k = d2.argmin(axis=-1).ravel() + np.arange(0, d2.size, d2.shape[-1])
    depth = 1.0 - np.sqrt(d2.reshape(-1).take(k).reshape(d2.shape[:-1]))
    return depth, v.reshape(-1, 3).take(k, axis=0).reshape(d2.shape[:-1] + (3,))


def _torso_normal(segments: tuple[np.ndarray, ...], offset: np.ndarray) -> np.ndarray:
    """The capsule's outward normal at a nearest point's offset (from :func:`_torso_nearest`)."""
    return _unit(offset * segments[3][..., 0, :])


def torso_depth(torso: Torso, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Penetration (>0 inside, in units of the semi-axes) of points x (..., N, 3) into the
    capsule (one for all, or row n's for x[..., n, :]), and the outward normal there."""
    depth, offset = _torso_nearest(torso.segments, np.asarray(x, dtype=float))
    return depth, _torso_normal(torso.segments, offset)


# From this many arms on, avoid_torso works with the components first and the arms last (long
# inner loops: numpy loops over a short last axis slowly), and its steps after the first
# visit only the arms the step before pushed (in a crowd a few percent): an arm left alone
# keeps its elbow direction, so it stays outside (the direction is still made unit again
# each step, as for every arm). The same arithmetic either way, bit for bit.
_MANY_ARMS = 64


def avoid_torso(torso: Torso, sh: np.ndarray, wrist: np.ndarray, n: np.ndarray, along: np.ndarray,
                radius: np.ndarray, e: np.ndarray, steps: int) -> np.ndarray:
    """Push the elbow direction e out of the torso capsule (all left space, vt1 frame).
    The push fades out as the arm straightens (radius -> 0), where turning the elbow
    about the axis no longer moves it: no fast upper-arm roll for nothing. Points (..., 3),
    along and radius (...,)."""
    gain = AVOID_GAIN * (radius / (radius + AVOID_RADIUS_M))
    centre = sh + along[..., None] * n
    if e.size >= 3 * _MANY_ARMS:
        arms = e.shape[:-1]
        out = _avoid_many(torso.segments_arms_last(arms), *(_arms_last(v, arms) for v in (centre, wrist, n)),
                          _arms_last(radius, arms, ()), _arms_last(gain, arms, ()), _arms_last(e, arms), steps)
        return np.ascontiguousarray(out.T).reshape(e.shape)
    gain, radius = gain[..., None], radius[..., None]
    seg = torso.segments
    # step one also asks for the circle's centre (the push's second direction, "away")
    x = np.empty((3,) + e.shape)
    x[2] = centre
    away = None
    for _ in range(steps):
        np.add(centre, radius * e, out=x[0])
        np.multiply(0.5, x[0] + wrist, out=x[1])
        depth, offset = _torso_nearest(seg, x)
        if (depth[:2] <= 0.0).all():  # no push, now or in a later step (e stays put)
            break
        normal = _torso_normal(seg, offset)
        if away is None:
            away, x = normal[2], x[:2]
        push = np.maximum(depth[:2], 0.0)[..., None] * (normal[:2] + away)
        e = e + gain * (push[0] + push[1])
        e = _unit(e - _dot(e, n) * n)
    return e


def _avoid_many(seg: tuple[np.ndarray, ...], centre: np.ndarray, wrist: np.ndarray, n: np.ndarray,
                radius: np.ndarray, gain: np.ndarray, e: np.ndarray, steps: int) -> np.ndarray:
    """:func:`avoid_torso` for R arms, arms last: points and directions (3, R), radius and
    gain (R,), the torso segments of each arm (:func:`_nearest_arms_last`); returns e (3, R)."""
    visit = np.arange(e.shape[-1])  # the arms this step visits
    away = None
    for _ in range(steps):
        elbow = centre + radius * e[:, visit]
        depth, d2, offsets = _nearest_arms_last(seg, np.stack([elbow, 0.5 * (elbow + wrist)]))
        inside = depth > 0.0
        keep = inside[0] | inside[1]
        if not keep.any():  # no push, now or in a later step (e stays put)
            break
        # from here on only the arms pushed now: their points' normals, and the next step
        visit, centre, wrist, radius, gain = visit[keep], centre[:, keep], wrist[:, keep], radius[keep], gain[keep]
        seg = tuple(s[..., keep] for s in seg)
        if away is None:
            away = _normal_arms_last(seg, *_nearest_arms_last(seg, centre[None])[1:])[0]
        else:
            away = away[:, keep]
        normal = _normal_arms_last(seg, d2[..., keep], offsets[..., keep])
        push = np.maximum(depth[:, keep], 0.0)[:, None] * (normal + away)
        e[:, visit] += gain * (push[0] + push[1])
        e = e - (e[0] * n[0] + e[1] * n[1] + e[2] * n[2]) * n
        e = e / np.maximum(np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), EPS)
    return e


def _nearest_arms_last(seg: tuple[np.ndarray, ...], x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_torso_nearest` arms last: points x (P, 3, R) and each arm's capsule, seg =
    (a, ab (S, 3, R), |ab|^2 (S, R), 1 / semi-axes (3, R)) for S segments. Returns the
    penetration (P, R), the squared distances (P, S, R) and the offsets (P, S, 3, R) from
    every segment (in units of the semi-axes)."""
    a, ab, ab2, scale = seg
    rel = x[:, None] - a
    t = _clip((rel[:, :, 0] * ab[:, 0] + rel[:, :, 1] * ab[:, 1] + rel[:, :, 2] * ab[:, 2]) / ab2, 0.0, 1.0)
    v = (rel - t[:, :, None] * ab) * scale
    d2 = v[:, :, 0] * v[:, :, 0] + v[:, :, 1] * v[:, :, 1] + v[:, :, 2] * v[:, :, 2]
    return 1.0 - np.sqrt(d2.min(axis=1)), d2, v


def _normal_arms_last(seg: tuple[np.ndarray, ...], d2: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(P, 3, R) outward normals at the nearest points (from :func:`_nearest_arms_last`'s
    squared distances and offsets)."""
    v = np.take_along_axis(offsets, d2.argmin(axis=1)[:, None, None], axis=1)[:, 0] * seg[3]
    return v / np.maximum(np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2]), EPS)[:, None]


@dataclass(frozen=True)
class ArmRows:
    """The arms of B avatars, S sides each (both: left then right; or one), with each
    side's rest geometry, so one call solves every arm: the right arms run in left space
    like the left ones. Built by :func:`arm_rows`; geometry (S, ...) for one skeleton,
    (B, S, ...) for a batch of skeletons: it broadcasts against the tick's (B, S, ...)."""

    bones: np.ndarray  # (..., S, 5, 3) rest offsets of sternoclavicular .. radiocarpal
    outward: np.ndarray  # (S,) +1 left, -1 right
    torso: Torso  # points (..., S, K, 3), semi-axes (..., S)
    joints: np.ndarray  # (S, 5): each side's sternoclavicular .. radiocarpal

    def side(self, k: int) -> ArmRows:
        """The rows of one side (0 left, 1 right) alone."""
        t, sel = self.torso, slice(k, k + 1)
        return ArmRows(self.bones[..., sel, :, :], self.outward[sel],
                       Torso(t.points[..., sel, :, :], t.half_width[..., sel], t.half_depth[..., sel]),
                       self.joints[sel])

    @cached_property
    def upper(self) -> np.ndarray:
        return self.bones[..., 3, :]

    @cached_property
    def lower(self) -> np.ndarray:
        return self.bones[..., 4, :]

    @cached_property
    def mirror(self) -> np.ndarray:
        """(S, 3) multiplier into left space."""
        m = np.ones((len(self.outward), 3))
        m[:, 0] = self.outward
        return m

    @cached_property
    def rest_shoulder(self) -> np.ndarray:
        """(..., S, 3) the shoulder's rest position in vt1's frame (real side)."""
        return self.bones[..., 0, :] + self.bones[..., 1, :] + self.bones[..., 2, :]

    @cached_property
    def length(self) -> np.ndarray:
        """(..., S, 1) upper arm + forearm, m."""
        return (np.linalg.norm(self.upper, axis=-1) + np.linalg.norm(self.lower, axis=-1))[..., None]

    @cached_property
    def hinge(self) -> tuple[np.ndarray, ...]:
        """(..., S) constants of :func:`~.chains.hinge_angle_for_reach` for the elbow:
        |upper|^2, |lower|^2, ux lx, r, phi0."""
        (ex, ey, ez), (fx, fy, fz) = np.moveaxis(self.upper, -1, 0), np.moveaxis(self.lower, -1, 0)
        a_coef = ey * fy + ez * fz
        b_coef = -(ez * fy - ey * fz)
        return (np.sum(self.upper * self.upper, axis=-1), np.sum(self.lower * self.lower, axis=-1), ex * fx,
                np.hypot(a_coef, b_coef), np.arctan2(b_coef, a_coef))

    @cached_property
    def signs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(S, 9) clavicle gather signs; (S, 3) outward x mirror; (S, 9) mirror, three times
        (the shoulder frame's columns hinge axis x outward, arm axis, elbow, into the real side)."""
        om = self.mirror * self.outward[:, None]
        return _clavicle_sign(self.outward), om, np.concatenate([om, self.mirror, self.mirror], axis=-1)


def arm_rows(skeleton, params: NaturalArmParams, b: int) -> ArmRows:
    """Both arms' rows of one :class:`~avatar_server.skeleton.Skeleton` (they broadcast
    against any number of avatars; b is not needed) or of a
    :class:`~avatar_server.solvers.batch.SkeletonBatch` of b skeletons."""
    joints = np.array([ArmGeometry(skeleton, side).joints for side in "lr"])
    torsos = [torso_shape(ArmGeometry(skeleton, side), params) for side in "lr"]
    torso = Torso(np.stack([t.points for t in torsos], axis=-3),
                  np.stack([np.asarray(t.half_width, dtype=float) for t in torsos], axis=-1),
                  np.stack([np.asarray(t.half_depth, dtype=float) for t in torsos], axis=-1))
    return ArmRows(skeleton.offsets_m[..., joints, :], np.array([1.0, -1.0]), torso, joints)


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
    rot, reached = _solve_rows(one, vt1_rot, vt1_pos, wrist_target[:, None], hand_rot[:, None], params)
    local_rot[:, geom.joints[[0, 2, 3, 4]]] = rot[:, 0]
    return reached[:, 0]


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
    rot, reached = _solve_rows(rows, vt1_rot, vt1_pos, wrist_target, hand_rot, params)
    b = len(vt1_pos)
    local_rot[:, rows.joints[:, [0, 2, 3, 4]].ravel()] = rot.reshape(b, 4 * len(rows.joints), 3, 3)
    return reached


def _solve_rows(rows: ArmRows, vt1_rot: np.ndarray, vt1_pos: np.ndarray, wrist_target: np.ndarray,
                hand_rot: np.ndarray, p: NaturalArmParams) -> tuple[np.ndarray, np.ndarray]:
    """The arm rules for B avatars' S arms: wrist_target (B, S, 3), hand_rot (B, S, 3, 3);
    returns (B, S, 4, 3, 3) sternoclavicular, shoulder, elbow and wrist local rotations,
    and (B, S) bool wrist target reached. Vectors in left space, vt1 frame, unless named _p
    (the real side)."""
    k = _rules(p)
    m = rows.mirror
    clav_sign, om, frame_sign = rows.signs
    wr = _in_vt1(vt1_rot, vt1_pos, wrist_target) * m
    q = (wr - rows.rest_shoulder * m) / rows.length
    ang = _angles(q, k)  # clavicle elevation and protraction, elbow swivel
    cos, sin = np.cos(ang), np.sin(ang)
    clav = _clavicle_from_trig(cos, sin, clav_sign)
    bones = rows.bones
    acro_sh = bones[..., 1, :] + bones[..., 2, :]

    def shoulder_and_axis(clav: np.ndarray):
        """The shoulder after the clavicle (the acromioclavicular joint stays at rest), its
        distance to the wrist target and the unit shoulder-to-target axis."""
        sh = (bones[..., 0, :] + (clav @ acro_sh[..., None])[..., 0]) * m
        w = wr - sh
        dist = np.sqrt(_sum3(w * w))
        n = np.where(dist[..., None] > 1e-9, w / np.maximum(dist, 1e-12)[..., None], np.array([0.0, -1.0, 0.0]))
        return sh, dist, n

    sh, dist, n = shoulder_and_axis(clav)
    uu, ll, exfx, r, phi0 = rows.hinge
    if p.reach_clavicle_deg:
        clav = _reach_with_clavicle(clav, bones[..., 0, :] * m, sh, wr, n, np.sqrt(uu + ll + 2.0 * (exfx + r)), m,
                                    np.radians(p.reach_clavicle_deg))
        sh, dist, n = shoulder_and_axis(clav)
    # elbow flexion: chains.hinge_angle_for_reach with the rows' constants
    c = (0.5 * (dist**2 - uu - ll) - exfx) / r
    reached = np.abs(c) <= 1.0
    flex = phi0 + np.arccos(_clip(c, -1.0, 1.0))
    cf, sf = np.cos(flex)[..., None, None], np.sin(flex)[..., None, None]
    elbow = _RX_ONE + cf * _RX_COS + sf * _RX_SIN
    upper = rows.upper
    w0 = upper + (elbow @ rows.lower[..., None])[..., 0]  # the bent arm's wrist, shoulder frame
    d0 = np.sqrt(_sum3(w0 * w0))
    along = _sum3(w0 * upper) / d0
    radius = np.sqrt(np.maximum(uu - along**2, 0.0))
    # elbow direction: swivel about n from the reference, forearm roll, torso
    n_cross = _skew(n)
    roll = (hand_rot[..., :, 0] @ vt1_rot) * (om * p.roll_weight)  # roll weight x back of hand
    e = _elbow(n, n_cross, _swivel_u(n, k.swivel_frame), cos[..., 2:], sin[..., 2:], roll)
    if p.hand_axis_weight:
        hand_down = (hand_rot[..., :, 1] @ vt1_rot) * -m
        e = toward_hand_axis(n, e, wr, sh, hand_down, np.sqrt(ll), p)
    if p.avoid_steps:
        wrist = np.where(reached[..., None], wr, sh + n * d0[..., None])
        e = avoid_torso(rows.torso, sh, wrist, n, along, radius, e, p.avoid_steps)
    # The shoulder takes the bent arm's frame (frame_from_axes(+X, w0)) onto the frame of
    # hinge axis n x e, arm axis n and elbow e, in the real side's vt1 frame (mirrored
    # columns: the right's hinge axis flips); the clavicle then carries vt1 into the
    # shoulder's parent frame.
    hinge_axis = (n_cross @ e[..., None])[..., 0]
    target = (np.concatenate([hinge_axis, n, e], axis=-1) * frame_sign).reshape(e.shape + (3,))
    y = w0 / d0[..., None]
    yy = y * y
    s = np.sqrt(yy[..., 1:2] + yy[..., 2:3])
    ys = y / s
    bent_t = (np.concatenate([y, s, ys * y[..., :1], ys], axis=-1)[..., _BENT_IDX] * _BENT_SIGN).reshape(e.shape + (3,))
    arm = np.swapaxes(target, -1, -2) @ bent_t  # shoulder in the vt1 frame (real side)
    out = np.empty(e.shape[:-1] + (4, 3, 3))
    out[..., 0, :, :] = clav
    np.matmul(np.swapaxes(clav, -1, -2), arm, out=out[..., 1, :, :])
    out[..., 2, :, :] = elbow
    forearm_world = vt1_rot[:, None] @ arm @ elbow
    np.matmul(np.swapaxes(forearm_world, -1, -2), hand_rot, out=out[..., 3, :, :])
    return out, reached
