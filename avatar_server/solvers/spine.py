"""The paper's head and spine solver: the head's bend and twist relative to the
pelvis spread evenly over the 17 lumbar and thoracic segments (vl5..vt1).

Reading of the paper (docs/solvers.md, "Head and spine"): the *location* of the
head relative to the pelvis frame gives the bend (the spine leans towards the
head) and the head's orientation relative to the pelvis gives the twist (about
the spine's long axis, +Y). Every one of the 17 segments gets the same local
rotation; its bend is chosen so the chain's end, the skull base, lies on the
line from vl5 to where the head sensor puts the skull base. The cervical joints
stay at rest, as in the paper's figure; the skull base joint takes what is left
so the head has exactly the sensor's orientation.

An even bend curls the chain, so its chord can be shorter than the distance to
the target (a bow, a crouch): there the bend is straightened until the chord is
long enough and vl5 turns the chain back onto its direction
(:func:`_reach_further`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from ..skeleton import Skeleton
from ..transforms import cross, matrix_from_rotvec, norm, normalize, swing_twist
from .chains import smooth_ramp, smoothstep

LUMBAR_THORACIC = ("vl5", "vl4", "vl3", "vl2", "vl1") + tuple(f"vt{i}" for i in range(12, 0, -1))
CERVICAL = ("vc7", "vc6", "vc5", "vc4", "vc3", "vc2", "vc1")
SPINE_ITERATIONS = 4
REACH_STEPS = 5
REACH_TOLERANCE_M = 1e-7  # a chain this little short is left as it is
REACH_SOFT_M = 0.002  # the sought chord length stays about this far below the longest
REACH_SLOPE_M = (0.002, 0.006)  # c'(1), m of chord per unit of s: no lengthening below, all of it above
REACH_DS = 1e-4  # the finite difference for c'(1)
_BEND_AXES = np.array([1.0, 0.0, 1.0])  # a rotation vector's bend part; +Y is the twist


class SpineJoints:
    """Where the spine chain is in a skeleton; shared by the spine solvers' geometry
    objects (each a dataclass with a ``skeleton`` field)."""

    skeleton: Skeleton

    @cached_property
    def lt_index(self) -> np.ndarray:
        """vl5..vt1: the 17 lumbar and thoracic joints."""
        return self.skeleton.indices(*LUMBAR_THORACIC)

    @cached_property
    def cervical_index(self) -> np.ndarray:
        """vc7..vc1."""
        return self.skeleton.indices(*CERVICAL)

    @cached_property
    def skullbase(self) -> int:
        return self.skeleton.index("skullbase")


@dataclass(frozen=True)
class SpineGeometry(SpineJoints):
    """Precomputed offsets of the spine chain of one skeleton (root frame, metres)."""

    skeleton: Skeleton

    @cached_property
    def vl5_offset(self) -> np.ndarray:
        return self.skeleton.offsets_m[self.lt_index[0]]

    @cached_property
    def lever_offsets(self) -> np.ndarray:
        """(17, 3): the offset carried by the world rotation of segment k (k = 0..16):
        the offset of the next lumbar/thoracic joint, and for vt1 the whole rest neck
        (vc7 to skullbase)."""
        off = self.skeleton.offsets_m
        nxt = [off[j] for j in self.lt_index[1:]]
        neck = off[self.cervical_index].sum(axis=0) + off[self.skullbase]
        return np.array(nxt + [neck])

    @cached_property
    def lever_sum(self) -> np.ndarray:
        return self.lever_offsets.sum(axis=0)

    @cached_property
    def lever_sum_to_vt1(self) -> np.ndarray:
        """The offsets up to vt1's joint (all but the neck) summed."""
        return self.lever_offsets[:-1].sum(axis=0)

    @cached_property
    def gain(self) -> float:
        """How far the vl5->skullbase chord turns per radian of per-segment bend."""
        beta = 1e-3
        c0 = self.lever_sum
        c1 = chord(self, np.array([[beta, 0.0, 0.0]]))[0]
        ang = np.arccos(np.clip(np.dot(normalize(c0), normalize(c1)), -1, 1))
        return float(ang / beta)


def chord(geom: SpineGeometry, rotvec: np.ndarray) -> np.ndarray:
    """(B, 3) vl5 -> skullbase vector in the root frame when every lumbar/thoracic
    segment has local rotation exp(rotvec) and the neck is at rest."""
    v = np.matmul(shared_axis_coefficients(norm(rotvec)[:, None], _MULTIPLIERS), geom.lever_offsets)[:, 0]
    return shared_axis_sums(rotvec, v, geom.lever_sum)


# --- sums of rotations that share an axis -------------------------------------------------
# A chain whose joints turn about one axis (every segment the same rotation, or multiples
# of one) carries offsets o_i by exp(k_i r): sum_i exp(k_i r) o_i = O + r x (V1 + r x V2)
# with O = sum o_i, V1 = sum sin(k_i t)/t o_i, V2 = sum (1 - cos(k_i t))/t^2 o_i, t = |r|
# (Rodrigues' formula summed): exact, finite at t = 0, and no (n, 3, 3) matrices.

_HALVES = np.array([[1.0], [0.5]])
_POWERS = np.array([[1], [2]])


class SharedAxisMultipliers(NamedTuple):
    """What :func:`shared_axis_coefficients` takes for multipliers k (C, n): the angle
    multiples [k, k / 2] (C, 2, n) the sines are taken at, and the weights [k, k^2 / 2]."""

    angles: np.ndarray
    weights: np.ndarray


def sinc(a: np.ndarray) -> np.ndarray:
    """sin(a) / a for a >= 0, 1 at 0 (sin(x) is x exactly for x this small); np.sinc costs
    ten times more calls."""
    a = a + 1e-300
    return np.sin(a) / a


def shared_axis_multipliers(k: np.ndarray) -> SharedAxisMultipliers:
    """:class:`SharedAxisMultipliers` for multipliers k (C, n)."""
    return SharedAxisMultipliers(_HALVES * k[:, None], np.stack([k, 0.5 * k * k], axis=-2))


def shared_axis_coefficients(t: np.ndarray, multipliers: SharedAxisMultipliers) -> np.ndarray:
    """(..., C, 2, n): [sin(k t)/t, (1 - cos(k t))/t^2] for angles t (..., C) and
    :func:`shared_axis_multipliers`; the V1, V2 weights of the offsets."""
    # t (k / 2) rounds as (t / 2) k: halving is exact
    s = sinc(t[..., None, None] * multipliers.angles)  # at k t and k t / 2
    return s**_POWERS * multipliers.weights


# Planar arrays: a vector array (..., 3) viewed components first (3, ...). The rolled copies
# a cross product takes (a_yzx * b_zxy - a_zxy * b_yzx, element for element what
# transforms.cross computes) are then rows gathered by one ``take`` (on a few vectors a tenth
# of the cost of a[..., idx]) and every product runs on contiguous arrays of one shape.
_ROLLS = np.array([1, 2, 0, 2, 0, 1])  # the yzx rows, then the zxy rows
_ZXY_YZX = np.array([2, 0, 1, 1, 2, 0])
_V_PARTS = np.array([0, 1, 2, 5, 3, 4, 4, 5, 3])  # of [V1, V2] flattened: V1, V2 zxy, V2 yzx


_FIRST = {n: (n - 1,) + tuple(range(n - 1)) for n in range(1, 10)}  # transposes by rank
_LAST = {n: tuple(range(1, n)) + (0,) for n in range(1, 10)}


def components_first(a: np.ndarray) -> np.ndarray:
    """A view of a (..., k) as (k, ...)."""
    return a.transpose(_FIRST[a.ndim])


def components_last(a: np.ndarray) -> np.ndarray:
    """A view of a (k, ...) as (..., k)."""
    return a.transpose(_LAST[a.ndim])


def shared_axis_turns(r_rolled: np.ndarray, v_parts: np.ndarray) -> np.ndarray:
    """r x (V1 + r x V2) (3, ...), components first, for r's rows rolled, r_rolled (6, ...) =
    [r_yzx, r_zxy], and v_parts (9, ...) = [V1, V2_zxy, V2_yzx] (broadcasting)."""
    r_yzx, r_zxy = r_rolled[:3], r_rolled[3:]
    inner = (v_parts[:3] + (r_yzx * v_parts[3:6] - r_zxy * v_parts[6:])).take(_ZXY_YZX, axis=0)
    return r_yzx * inner[:3] - r_zxy * inner[3:]


def shared_axis_sums(r: np.ndarray, v: np.ndarray, offset_sums: np.ndarray) -> np.ndarray:
    """O + r x (V1 + r x V2) for rotation vectors r (..., 3), v = [V1, V2] (..., 2, 3)."""
    return offset_sums + cross(r, v[..., 0, :] + cross(r, v[..., 1, :]))


def turn_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of the shortest turns taking directions a onto b (zero
    for parallel or opposite ones)."""
    axis = cross(a, b)  # (its layout decides the order norm() adds in; keep transforms.cross here)
    s = norm(axis)[..., None] + 1e-300
    return axis * (np.arctan2(s, np.sum(a * b, axis=-1, keepdims=True)) / s)


_MULTIPLIERS = shared_axis_multipliers(np.arange(1.0, len(LUMBAR_THORACIC) + 1)[None])
_MULTIPLIERS_TO_VT1 = shared_axis_multipliers(np.arange(1.0, len(LUMBAR_THORACIC))[None])  # all but the neck
_ENDS = np.array([[1.0], [len(LUMBAR_THORACIC)]])


def solve_spine_paper(
    geom: SpineGeometry,
    root_rot: np.ndarray,
    root_pos: np.ndarray,
    head_rot: np.ndarray,
    skullbase_target: np.ndarray,
    local_rot: np.ndarray,
    reach: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill ``local_rot`` (B, J, 3, 3) for vl5..vt1, vc7..vc1 and skullbase.

    ``reach``: where the evenly bent chain falls short of the skull base's target, its bend
    is straightened until it is long enough and vl5 turns it onto the target
    (:func:`_reach_further`); False leaves it short, as the paper's even spread alone.

    Returns the world rotation (B, 3, 3) and position (B, 3) of vt1, where the
    clavicles hang.

    root_rot, head_rot: (B, 3, 3) world rotations of the pelvis (root) and head segments.
    root_pos, skullbase_target: (B, 3) world positions, metres.
    """
    n = len(LUMBAR_THORACIC)
    rel = np.swapaxes(root_rot, -1, -2) @ head_rot  # head in the root frame
    _, twist = swing_twist(rel, np.array([0.0, 1.0, 0.0]))
    target = np.einsum("bji,bj->bi", root_rot, skullbase_target - root_pos) - geom.vl5_offset

    rv = np.zeros(target.shape)
    rv[:, 1] = twist / n
    # initial bend: the rotation from the rest chord to the target, spread by the gain
    delta = turn_between(np.broadcast_to(geom.lever_sum, target.shape), target)
    rv[:, [0, 2]] += delta[:, [0, 2]] / geom.gain
    for _ in range(SPINE_ITERATIONS):
        c = chord(geom, rv)
        delta = turn_between(c, target)
        rv[:, [0, 2]] += delta[:, [0, 2]] / geom.gain

    base = None
    if reach:
        rv, base = _reach_further(geom, rv, target)
    m = matrix_from_rotvec(rv[:, None, :] * _ENDS)  # one segment's rotation, and all 17 (vt1's)
    local_rot[:, geom.lt_index] = m[:, :1]
    local_rot[:, geom.cervical_index] = np.eye(3)
    vt1_rel = m[:, 1]
    if base is not None:  # vl5 turns the whole chain by it
        local_rot[:, geom.lt_index[0]] = base @ m[:, 0]
        vt1_rel = base @ vt1_rel
    vt1_rot = root_rot @ vt1_rel
    # cervical joints are identity, so vc1's world rotation is vt1's
    local_rot[:, geom.skullbase] = np.swapaxes(vt1_rot, -1, -2) @ head_rot
    v = np.matmul(shared_axis_coefficients(norm(rv)[:, None], _MULTIPLIERS_TO_VT1), geom.lever_offsets[:-1])
    to_vt1 = shared_axis_sums(rv, v[:, 0], geom.lever_sum_to_vt1)
    if base is not None:
        to_vt1 = np.einsum("bij,bj->bi", base, to_vt1)
    vt1_pos = root_pos + np.einsum("bij,bj->bi", root_rot, geom.vl5_offset + to_vt1)
    return vt1_rot, vt1_pos


def _reach_further(geom: SpineGeometry, rv: np.ndarray, target: np.ndarray,
                   steps: int = REACH_STEPS) -> tuple[np.ndarray, np.ndarray | None]:
    """Where the evenly bent chain falls short of its target (its chord is shorter than
    the target's distance from vl5): the even bend scaled by s <= 1, towards a straighter
    and so longer chain, and the turn (B, 3, 3) at vl5 that then points the chord where the
    even bend pointed it (at the target); the twist stays spread as it was. Elsewhere (and
    if no avatar falls short) rv as given and None (no turn).

    The chord's length c(s) is largest at the straightest chain s_max (the rest spine is
    curved, so that need not be s = 0; taken from the parabola through s = 0, 1/2, 1) and
    falls from there to s = 1. The length sought is the target's distance, softly capped
    ``REACH_SOFT_M`` below c(s_max) (near the top s would run away), and s is the one root
    on [s_max, 1] (regula falsi, the Illinois variant, ``steps`` evaluations). Where
    straightening buys little length (c'(1) under ``REACH_SLOPE_M``: the chain near its
    straightest) the length sought fades back to the chord's own, so the trunk never swings
    for a millimetre. Continuous in the inputs: s = 1 and no turn where the chain is not
    short (tested across the onset).
    """
    want = norm(target)
    have_chord = chord(geom, rv)
    have = norm(have_chord)
    short = have < want - REACH_TOLERANCE_M
    if not short.any():
        return rv, None
    bend = rv * _BEND_AXES
    twist = rv - bend

    def length(s: np.ndarray) -> np.ndarray:
        return norm(chord(geom, twist + s[..., None] * bend))

    b = len(rv)
    # three lengths in one call: at s = 0, 1/2 and 1 - REACH_DS
    probe = np.repeat(np.array([0.0, 0.5, 1.0 - REACH_DS]), b)
    c0, ch, c_ds = norm(chord(geom, np.tile(twist, (3, 1)) + probe[:, None] * np.tile(bend, (3, 1)))).reshape(3, b)
    gain = (c_ds - have) / REACH_DS  # length bought per unit of s given up
    w = smoothstep(gain, *REACH_SLOPE_M)
    curve = 2.0 * (c0 + have - 2.0 * ch)  # c ~ c0 + slope s + curve s^2
    slope = have - c0 - curve
    concave = curve < 0.0  # the parabola's highest point on [0, 1], continuous in the three lengths
    s_max = np.where(concave, np.clip(-slope / np.where(concave, 2.0 * curve, -1.0), 0.0, 1.0),
                     np.where(c0 >= have, 0.0, 1.0))
    longest = length(s_max)
    s_max = np.where(longest > have, s_max, 1.0)  # (no longer chain on [0, 1] than the even bend's)
    longest = np.maximum(longest, have)
    sought = have + w * (want - have)
    # softly kept a REACH_SOFT_M below the longest chord (where s would run away)
    sought = np.maximum(have, sought - smooth_ramp(sought - (longest - REACH_SOFT_M), REACH_SOFT_M))
    lo, g_lo = s_max, longest - sought  # g(s) = c(s) - sought: g_lo >= 0 >= g_hi
    hi, g_hi = np.ones(b), have - sought
    side = np.zeros(b)  # which end the last step moved: +1 lo, -1 hi
    for _ in range(steps):
        s = lo - g_lo * (hi - lo) / np.where(g_hi < g_lo, g_hi - g_lo, -1.0)
        g = length(s) - sought
        up = g > 0.0
        g_hi = np.where(up & (side > 0), 0.5 * g_hi, g_hi)  # Illinois: halve the end that stayed twice
        g_lo = np.where(~up & (side < 0), 0.5 * g_lo, g_lo)
        lo, g_lo = np.where(up, s, lo), np.where(up, g, g_lo)
        hi, g_hi = np.where(up, hi, s), np.where(up, g_hi, g)
        side = np.where(up, 1.0, -1.0)
    scale = np.where(short, np.where(np.abs(g_lo) < np.abs(g_hi), lo, hi), 1.0)
    new = twist + scale[:, None] * bend
    # back onto the even bend's own chord direction (so s = 1 is no turn at all)
    turn = turn_between(chord(geom, new), have_chord) * short[:, None]
    return new, matrix_from_rotvec(turn)
