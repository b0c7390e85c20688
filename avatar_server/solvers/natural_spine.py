"""The natural head and spine: a distribution that follows the real spine, solved
so the skull base lands where the head sensor puts it.

- Bend: the 5 lumbar segments share one per-segment bend and the 12 thoracic ones
  another; the pair is solved (Gauss-Newton, a few steps) so the skull base reaches
  its target, with a prior that a thoracic segment bends ``thoracic_bend_ratio``
  as much as a lumbar one (the lumbar spine does most of the flexion).
- Twist: ``trunk_twist_share`` of the head's twist relative to the pelvis goes to
  the trunk, most of it to the thoracic segments (``lumbar_twist_share`` to the
  lumbar ones); the neck takes the rest. The thoracic segments also turn by
  ``hand_twist_rad_per_m`` per metre that the left hand is ahead of the right along
  the pelvis's forward axis, the left shoulder forward: the shoulders swing with the
  arms in a gait and follow a one-handed reach (on the dev clips the shoulder line's
  turn against the pelvis correlates with that distance at -0.94 to -0.98 in the walks
  and runs: benchmarks/thorax_study.py).
- Neck: the head's orientation relative to vt1 is spread over the seven cervical
  joints (``neck_share`` of it) and the skull base takes the remainder, so the
  head has exactly the sensor's orientation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..skeleton import Skeleton
from ..transforms import (
    _QM_A,
    _QM_B,
    _QM_SIGN,
    _SMALL,
    matrix_from_quat,
    matrix_from_rotvec,
    norm,
    quat_from_matrix,
    rotvec_from_matrix,
)
from .spine import (
    _ROLLS,
    _V_PARTS,
    _ZXY_YZX,
    CERVICAL,
    SharedAxisMultipliers,
    SpineJoints,
    components_first,
    components_last,
    shared_axis_coefficients,
    shared_axis_multipliers,
    shared_axis_turns,
    sinc,
    turn_between,
)

N_LUMBAR = 5
N_THORACIC = 12


@dataclass(frozen=True)
class NaturalSpineParams:
    trunk_twist_share: float = 0.2
    lumbar_twist_share: float = 0.25
    thoracic_bend_ratio: float = 0.5
    neck_share: float = 0.65
    prior_weight_m: float = 0.05  # how strongly (m of skull-base error per rad) the bend prior holds
    damping_per_m: float = 1.0  # Levenberg-Marquardt damping per m of residual (m per rad^2)
    iterations: int = 3
    hand_twist_rad_per_m: float = 0.3  # thoracic twist per m the left hand is ahead of the right (rad per m)


@dataclass(frozen=True)
class SpineModel(SpineJoints):
    skeleton: Skeleton
    params: NaturalSpineParams = field(default_factory=NaturalSpineParams)

    @cached_property
    def offsets(self) -> np.ndarray:
        """(24, 3): offsets of vl4..vt1, vc7..vc1, skullbase (each carried by the joint before it)."""
        off = self.skeleton.offsets_m
        idx = list(self.lt_index[1:]) + list(self.cervical_index) + [self.skullbase]
        return off[..., idx, :]

    @cached_property
    def vl5_offset(self) -> np.ndarray:
        return self.skeleton.offsets_m[..., self.lt_index[0], :]

    @cached_property
    def bend_gain(self) -> float:
        """How far the vl5->skull-base chord turns per radian of per-segment lumbar bend
        (thoracic at ``thoracic_bend_ratio`` of it), at rest. A float; (B,) for a
        :class:`~avatar_server.solvers.batch.SkeletonBatch`."""
        beta = 1e-3
        ratio = self.params.thoracic_bend_ratio
        eye = np.eye(3)[None]
        c0, _ = _skull_base(self, _chain_rotations(self, np.zeros((1, 3)), np.zeros((1, 3))), eye)
        c1, _ = _skull_base(self, _chain_rotations(self, np.array([[beta, 0, 0]]), np.array([[ratio * beta, 0, 0]])),
                            eye)
        if self.offsets.ndim == 2:
            cos = np.dot(c0[0], c1[0]) / np.linalg.norm(c0[0]) / np.linalg.norm(c1[0])
            return float(np.arccos(np.clip(cos, -1, 1)) / beta)
        cos = np.sum(c0 * c1, axis=-1) / norm(c0) / norm(c1)
        return np.arccos(np.clip(cos, -1, 1)) / beta

    @cached_property
    def cervical_weights(self) -> np.ndarray:
        """Share of the neck rotation each cervical joint takes: more towards the top, where
        the upper cervical joints carry most of a nod and a turn."""
        w = np.linspace(0.6, 1.4, len(CERVICAL))
        return w / w.sum() * self.params.neck_share

    @cached_property
    def cervical_share(self) -> float:
        """How much of the neck rotation the cervical joints take together (vc1's frame has turned)."""
        return self.cervical_weights.sum()

    @cached_property
    def joint_slices(self) -> tuple[slice | np.ndarray, ...]:
        """The lumbar, thoracic and cervical joints' indices, as slices where they are runs
        (setting a run of joints costs a fraction of setting listed ones)."""
        def run(idx: np.ndarray) -> slice | np.ndarray:
            return slice(idx[0], idx[-1] + 1) if np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))) else idx
        return run(self.lt_index[:N_LUMBAR]), run(self.lt_index[N_LUMBAR:]), run(self.cervical_index)

    @cached_property
    def damping_eye(self) -> np.ndarray:
        """(4, 4): the Levenberg-Marquardt damping per metre of residual, on the diagonal."""
        return self.params.damping_per_m * np.eye(4)

    @cached_property
    def cervical_cumulative(self) -> np.ndarray:
        """How much of the neck rotation each cervical joint's frame has turned (vc7 .. vc1)."""
        return np.cumsum(self.cervical_weights)

    @cached_property
    def chain_multipliers(self) -> SharedAxisMultipliers:
        """For the lumbar, thoracic and neck chains, the multiples k (3, 12) of the chain's
        per-segment rotation vector that turn each offset (zero-padded)."""
        k = np.zeros((3, N_THORACIC))
        k[0, :N_LUMBAR] = np.arange(1, N_LUMBAR + 1)
        k[1] = np.arange(1, N_THORACIC + 1)
        k[2, :len(CERVICAL)] = self.cervical_cumulative
        return shared_axis_multipliers(k)

    @cached_property
    def phasor_steps(self) -> np.ndarray:
        """(10,): i times half the per-joint multiplier steps the phasor path turns by (see _PHASOR_CHAIN)."""
        return 1j * (0.5 * np.concatenate([[1.0, 1.0], self.cervical_weights, [0.0]]))

    @cached_property
    def phasor_half_steps(self) -> np.ndarray:
        """(9,): half the per-joint multiplier steps (the lumbar, the thoracic, the cervical
        joints'), :attr:`phasor_steps` without its padding, real."""
        return 0.5 * np.concatenate([[1.0, 1.0], self.cervical_weights])

    @cached_property
    def chain_offset_sums(self) -> np.ndarray:
        """(3, 3) or (B, 3, 3): each chain's offsets summed (its sum at zero rotation)."""
        return self.chain_offsets.sum(axis=-2)

    @cached_property
    def _planar_offset_sums(self) -> dict[int, np.ndarray]:
        return {}

    def planar_offset_sums(self, lead_ndim: int) -> np.ndarray:
        """:attr:`chain_offset_sums` planar, (3, 3, ...) (xyz, chain), broadcasting against
        ``lead_ndim`` leading axes (the avatars' axis last)."""
        if lead_ndim not in self._planar_offset_sums:
            o = _planar(self.chain_offset_sums)
            self._planar_offset_sums[lead_ndim] = o.reshape((3, 3) + (1,) * (lead_ndim - o.ndim + 2) + o.shape[2:])
        return self._planar_offset_sums[lead_ndim]

    @cached_property
    def vc7_offset(self) -> np.ndarray:
        """vc7's offset from vt1 (the last one the thoracic chain carries)."""
        return self.offsets[..., N_LUMBAR + N_THORACIC - 1, :]

    @cached_property
    def bend_map(self) -> np.ndarray:
        """(4, 6): the unknowns (lumbar bend x, z; thoracic's own bend x, z) to the per-segment
        lumbar and thoracic rotation vectors' bend parts (thoracic = ratio x lumbar + its own)."""
        ratio = self.params.thoracic_bend_ratio
        m = np.zeros((4, 6))
        m[0, 0], m[1, 2] = 1.0, 1.0
        m[0, 3], m[1, 5], m[2, 3], m[3, 5] = ratio, ratio, 1.0, 1.0
        return m

    @cached_property
    def chain_offsets(self) -> np.ndarray:
        """(3, 12, 3) or (B, 3, 12, 3): the offsets each chain carries, as :attr:`chain_multipliers`."""
        off = self.offsets
        nl, nt, nc = N_LUMBAR, N_THORACIC, len(CERVICAL)
        out = np.zeros(off.shape[:-2] + (3, N_THORACIC, 3))
        out[..., 0, :nl, :] = off[..., :nl, :]
        out[..., 1, :, :] = off[..., nl:nl + nt, :]
        out[..., 2, :nc, :] = off[..., nl + nt:, :]
        return out


_K_CHAIN = np.concatenate([np.arange(1, N_LUMBAR + 1), np.arange(1, N_THORACIC + 1)]).astype(float)[:, None]


def _chain_rotations(model: SpineModel, lumbar: np.ndarray, thoracic: np.ndarray) -> np.ndarray:
    """(..., 17, 3, 3) root-relative world rotations of vl5..vt1 for per-segment rotation
    vectors lumbar (..., 3) and thoracic (..., 3)."""
    rv = np.concatenate([lumbar[..., None, :], thoracic[..., None, :]], axis=-2)
    rv = rv[..., [0] * N_LUMBAR + [1] * N_THORACIC, :] * _K_CHAIN
    m = matrix_from_rotvec(rv)  # (..., 17, 3, 3): lumbar k * l, then thoracic k * t
    m[..., N_LUMBAR:, :, :] = m[..., N_LUMBAR - 1:N_LUMBAR, :, :] @ m[..., N_LUMBAR:, :, :]
    return m


def _skull_base(model: SpineModel, chain: np.ndarray, head_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skull base position (..., 3) relative to vl5 in the root frame, and the neck rotation
    vector (..., 3) in vt1's frame, for trunk rotations ``chain`` and the head's rotation
    ``head_rel`` (..., 3, 3) relative to the root (leading axes broadcast)."""
    vt1 = chain[..., -1, :, :]
    neck_rv = rotvec_from_matrix(np.swapaxes(vt1, -1, -2) @ head_rel)  # (..., 3)
    cum = model.cervical_cumulative
    neck = vt1[..., None, :, :] @ matrix_from_rotvec(neck_rv[..., None, :] * cum[:, None])  # (..., 7, 3, 3)
    carriers = np.concatenate([chain, neck], axis=-3)  # (..., 24, 3, 3): carry vl4..skullbase offsets
    pos = np.einsum("...kij,...kj->...i", carriers, model.offsets)
    return pos, neck_rv


# From this many rotation vectors on, a Rodrigues sum takes the phasor path: fewer sines,
# more calls (the crossover is at a few avatars per tick).
_PHASOR_MIN = 100


_PLANAR = {n: (n - 1, n - 2) + tuple(range(n - 2)) for n in range(2, 10)}


def _planar(a: np.ndarray) -> np.ndarray:
    """A view of a (..., m, n) as (n, m, ...)."""
    return a.transpose(_PLANAR[a.ndim])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b (3, ...) for vectors a, b (3, ...) (broadcasting), component by component: what
    transforms.cross computes, without the rolled copies (for many points)."""
    out = np.empty((3,) + np.broadcast_shapes(a.shape[1:], b.shape[1:]))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        np.multiply(a[j], b[k], out=out[i])
        out[i] -= a[k] * b[j]
    return out


def _rodrigues_sums(model: SpineModel, r: np.ndarray) -> np.ndarray:
    """:func:`_chain_sums` for rotation vectors r (..., 3, 3) (chain, xyz); returns the sums
    planar, (3, 3, ...) (xyz, chain)."""
    return _chain_sums(model, np.ascontiguousarray(_planar(r)))


def _chain_sums(model: SpineModel, rp: np.ndarray, phasors: bool | None = None) -> np.ndarray:
    """sum_i exp(k_ci r_c) offsets_ci for the lumbar, thoracic and neck chains at once:
    rotation vectors rp (3, 3, ...) (xyz, chain; contiguous); multipliers k and offsets from
    the model (:attr:`SpineModel.chain_multipliers`, :attr:`SpineModel.chain_offsets`;
    zero-padded offsets add nothing). Returns them planar, (3, 3, ...) (xyz, chain).
    ``phasors`` picks the path (by default by the number of rotation vectors, see _PHASOR_MIN).
    Every rotation of a chain shares its axis (spine.py: sums of rotations that share an axis)."""
    lead = rp.shape[2:]
    tp = _norm3(rp, False) + 1e-300  # (3, ...): each chain's angle, as transforms.norm of (..., 3, 3)
    t = components_last(tp)
    if not (rp.size >= 3 * _PHASOR_MIN if phasors is None else phasors):
        # (the matrix product as main's: its operands laid out alike)
        coef = shared_axis_coefficients(np.ascontiguousarray(t), model.chain_multipliers)
        v = np.matmul(coef, model.chain_offsets)  # (..., C, 2, 3)
        v_parts = _planar(v.reshape(lead + (3, 6)))
    else:
        # Many points: e^(i k t / 2) by a running product of each chain's per-joint phasors
        # (a few distinct sines per point instead of 2 n), then one matrix product per chain.
        off = model.chain_offsets
        if off.ndim == 3 and math.prod(lead) >= _UNROLLED_MIN:
            # joint first: the products read it as column-major matrices, each chain's own
            # joints only (its zero-padded ones add exact zeros): bit for bit the same
            coef = np.empty((N_THORACIC, 3, 2) + lead)
            _phasor_coefficients(model, tp, coef, pad=False)
            a = coef.reshape(N_THORACIC, 3, -1).transpose(1, 2, 0)
            v = np.empty((3, a.shape[1], 3))
            for c, n in enumerate(_CHAIN_JOINTS):
                np.matmul(a[c, :, :n], off[c, :n], out=v[c])  # (2 ..., 3)
            v = np.moveaxis(v.reshape((3, 2) + lead + (3,)), -1, 0)  # xyz, chain, [V1, V2], ...
            return model.planar_offset_sums(len(lead)) + _cross(rp, v[:, :, 0] + _cross(rp, v[:, :, 1]))
        coef = np.empty((3,) + lead + (2, N_THORACIC))  # chain first, for one product per chain
        cz = coef.transpose(tuple(range(1, len(lead) + 1)) + (0, len(lead) + 1, len(lead) + 2))  # chain third last
        if math.prod(lead) < _UNROLLED_MIN:
            steps = np.exp(t.take(_PHASOR_CHAIN, axis=-1) * model.phasor_steps)  # t i step: as i (t step) rounds
            z = np.cumprod(steps.take(_PHASOR_GATHER, axis=-1).reshape(lead + (3, N_THORACIC)), axis=-1)
            s2 = z.imag * (2.0 / t)[..., None]  # 2 sin(k t / 2) / t
            cz[..., 0, :] = s2 * z.real  # sin(k t) / t
            cz[..., 1, :] = 0.5 * s2 * s2  # (1 - cos(k t)) / t^2
        else:
            n = coef.ndim
            _phasor_coefficients(model, tp, coef.transpose((n - 1, 0, n - 2) + tuple(range(1, n - 2))))
        if off.ndim == 3:
            v = np.matmul(coef.reshape(3, -1, N_THORACIC), off).reshape((3,) + lead + (6,))  # chain first
            v_parts = v.transpose((len(lead) + 1, 0) + tuple(range(1, len(lead) + 1)))
        else:
            v_parts = _planar(np.matmul(cz, off).reshape(lead + (3, 6)))
    r_rolled = rp.take(_ROLLS, axis=0)
    return model.planar_offset_sums(len(lead)) + shared_axis_turns(r_rolled, v_parts.take(_V_PARTS, axis=0))


def _norm3(v: np.ndarray, in_order: bool) -> np.ndarray:
    """Lengths (...) of vectors v (3, ...) as transforms.norm rounds them, whatever v's memory
    layout: its einsum adds the squares in order for strided vectors (in_order), as
    (x^2 + z^2) + y^2 for contiguous ones."""
    sq = v * v
    return np.sqrt((sq[0] + sq[1]) + sq[2] if in_order else (sq[0] + sq[2]) + sq[1])


# From this many points on, the phasor path runs its products joint by joint, the points'
# axis last (np.cumprod over the joints' axis, and its complex exponentials, cost more)
_UNROLLED_MIN = 600
# each chain's joints, and the phasor steps' chains without the padding step
_CHAIN_JOINTS = (N_LUMBAR, N_THORACIC, len(CERVICAL))
_PHASOR_CHAIN_NO_PAD = np.array([0, 1] + [2] * len(CERVICAL))


def _phasor_coefficients(model: SpineModel, t: np.ndarray, coef: np.ndarray, pad: bool = True) -> None:
    """The phasor path's coefficients into coef (12, 3, 2, ...) (joint first, maybe a view), for
    the chains' angles t (3, ...): what np.cumprod of e^(i t step) and the products after
    it give, bit for bit (a complex product's parts as np.cumprod computes them; cos and sin
    as np.exp computes e^(i a)), with the points on the last axis; past a chain's joints zero
    (pad) or left unset."""
    a = t.take(_PHASOR_CHAIN_NO_PAD, axis=0) * model.phasor_half_steps.reshape((-1,) + (1,) * (t.ndim - 1))
    c, s = np.cos(a), np.sin(a)  # the steps: lumbar, thoracic (each joint's), then the cervical joints'
    lead = t.shape[1:]
    nc = len(CERVICAL)
    zr = np.empty((N_THORACIC, 3) + lead)
    zi = np.empty((N_THORACIC, 3) + lead)
    zr[0], zi[0] = c[:3], s[:3]
    tmp = np.empty((2,) + lead)
    for k in range(1, N_THORACIC):
        trunk = slice(0 if k < N_LUMBAR else 1, 2)  # the lumbar and thoracic chains: one step each
        runs = [(trunk, trunk)]  # (chains, their steps)
        if k < nc:
            runs.append((slice(2, 3), slice(2 + k, 3 + k)))  # the neck: its joint's own step
        for ch, st in runs:
            ar, ai, br, bi, o = zr[k - 1, ch], zi[k - 1, ch], c[st], s[st], tmp[:ch.stop - ch.start]
            np.multiply(ar, br, out=zr[k, ch])
            np.multiply(ai, bi, out=o)
            zr[k, ch] -= o
            np.multiply(ar, bi, out=zi[k, ch])
            np.multiply(ai, br, out=o)
            zi[k, ch] += o
    inv = 2.0 / t
    # each chain's joints: the lumbar and thoracic ones, the thoracic chain's last ones, the neck's
    for k, ch in ((slice(0, N_LUMBAR), slice(0, 2)), (slice(N_LUMBAR, None), slice(1, 2)), (slice(0, nc), slice(2, 3))):
        s2 = zi[k, ch] * inv[ch]  # 2 sin(k t / 2) / t
        np.multiply(s2, zr[k, ch], out=coef[k, ch, 0])  # sin(k t) / t
        np.multiply(0.5 * s2, s2, out=coef[k, ch, 1])  # (1 - cos(k t)) / t^2
    if pad:  # past a chain's end: zero, as good as any finite value against its zero offsets
        coef[N_LUMBAR:, 0] = 0.0
        coef[nc:, 2] = 0.0


def _rotvec_of_unit_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle in [0, pi]) of unit (w, x, y, z) quaternions."""
    return components_last(_planar_rotvec(components_first(q), not q.flags.c_contiguous))


def _planar_rotvec(q: np.ndarray, in_order: bool) -> np.ndarray:
    """Rotation vectors (3, ...) (angle in [0, pi]) of unit (w, x, y, z) quaternions (4, ...),
    rounded as :func:`_rotvec_of_unit_quat` rounds them for quaternions in a strided array
    (in_order, what transforms.quat_multiply gives for few) or a contiguous one (see :func:`_norm3`)."""
    w, v = q[0], q[1:]
    s = _norm3(v, in_order) + 1e-300
    # the sign that makes w >= 0 taken into the factor: v (-f) rounds as (-v) f
    return v * np.copysign(2.0 * np.arctan2(s, np.abs(w)) / s, w)


# Quaternion products as transforms.quat_multiply computes them, rounding and memory layout
# (its two forms add the four products in different orders, and a later norm adds in an
# order that follows the layout): for few quaternions its gathered form, planar, the
# entries gathered by one take, a -1 sign by a negated copy.
_QM_SIGNED_B = _QM_B.ravel() + 3 * (_QM_SIGN.ravel() < 0)  # of (w, x, y, z, -x, -y, -z)


def _conj_product_factors(b: np.ndarray, lead: tuple[int, ...]) -> np.ndarray | None:
    """(4, 4, *lead): what :func:`_trunk_points` multiplies vt1's gathered quaternion by for
    conj(q_vt1) * b, b (..., 4) broadcasting against ``lead``; None where transforms.quat_multiply
    would take its other form."""
    if 4 * math.prod(lead) + b.size > _SMALL:
        return None
    f = components_first(b).take(_QM_B.ravel(), axis=0).reshape((4, 4) + b.shape[:-1])
    f = f * _QM_CONJ_SIGN.reshape((4, 4) + (1,) * (b.ndim - 1))  # (c a) b s rounds as a (b (c s))
    return np.broadcast_to(f.reshape((4, 4) + (1,) * (len(lead) - b.ndim + 1) + b.shape[:-1]), (4, 4) + lead).copy()


def _trunk_points(model: SpineModel, trunk: np.ndarray, head_rel_q: np.ndarray):
    """The chain for per-segment lumbar and thoracic rotation vectors ``trunk`` (..., 2, 3)
    and the head's (w, x, y, z) rotation relative to the root, without building the chain's
    matrices (what :func:`_skull_base` gives for :func:`_chain_rotations`, to rounding).

    Returns the skull base position (..., 3) relative to vl5 in the root frame, the same
    for vt1 plus vt1's turned :attr:`SpineModel.vc7_offset`, vt1's (w, x, y, z) rotation
    (..., 4) relative to the root, and the neck's rotation vector (..., 3) in vt1's frame."""
    factors = _conj_product_factors(head_rel_q, trunk.shape[:-2])
    return tuple(components_last(a) for a in _chain_points(model, trunk, head_rel_q, factors))


def _quat_multiply_large(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a * b (4, ...) for quaternions a, b (4, ...) (broadcasting), as transforms.quat_multiply
    computes it for many quaternions (its products in its order)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    out = np.empty((4,) + np.broadcast_shapes(a.shape[1:], b.shape[1:]))
    out[0] = aw * bw - ax * bx - ay * by - az * bz
    out[1] = aw * bx + ax * bw + ay * bz - az * by
    out[2] = aw * by - ax * bz + ay * bw + az * bx
    out[3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def _chain_points(model: SpineModel, trunk: np.ndarray, head_rel_q: np.ndarray, head_factors: np.ndarray | None,
                  few: bool | None = None, phasors: bool | None = None):
    """:func:`_trunk_points`, planar ((3, ...), (3, ...), (4, ...), (3, ...)), given
    :func:`_conj_product_factors` (head_rel_q). ``few`` and ``phasors`` pick the paths (by
    default by the number of points): the products' gathered form (transforms.quat_multiply's
    for few quaternions) and :func:`_rodrigues_sums`' phasors; a point gets the same result
    alone as with others only on the same paths."""
    lead = trunk.shape[:-2]
    half_turns = _HALF_TURNS.reshape((2,) + (1,) * len(lead))
    r = np.empty((3, 3) + lead)  # the chains' rotation vectors, planar: lumbar, thoracic, neck
    r[:, :2] = _planar(trunk)
    t = _norm3(r[:, :2], False) * half_turns  # (2, ...): half the turn of vl1 / vl5 and of vt1 / vl1
    # q (7, 2, ...): (w, x, y, z, -x, -y, -z) of the quaternions of vl1 / vl5 and vt1 / vl1
    q = np.empty((7, 2) + lead)
    q[0] = np.cos(t)
    q[1:4] = (sinc(t) * half_turns) * r[:, :2]
    if 4 * t.size <= _SMALL if few is None else few:  # transforms.quat_multiply's bound: both factors' entries
        np.negative(q[1:4], out=q[4:])
        g = q.reshape((14,) + lead).take(_QM_GATHER, axis=0)
        q_vt1 = np.add.reduce((g[:16] * g[16:]).reshape((4, 4) + lead), axis=1)  # (4, ...)
    else:
        q_vt1 = _quat_multiply_large(q[:4, 0], q[:4, 1])
    if head_factors is not None:
        nq = np.add.reduce(q_vt1.take(_QM_A.ravel(), axis=0).reshape((4, 4) + lead) * head_factors, axis=1)
    else:
        nq = _quat_multiply_large(q_vt1 * _CONJ.reshape((4,) + (1,) * len(lead)), components_first(head_rel_q))
    neck = _planar_rotvec(nq, head_factors is not None)  # (3, ...)
    r[:, 2] = neck
    sums = _chain_sums(model, r, phasors)  # xyz, then lumbar, thoracic, neck
    # the thoracic sum turned from vl1's frame, the neck's from vt1's: w + 2 u x (c w + u x w)
    # for the quaternions (c, u) of vl1 / vl5 and vt1 / vl5
    q[:4, 1] = q_vt1
    if math.prod(lead) >= _UNROLLED_MIN:
        w = sums[:, 1:]
        turned = w + 2.0 * _cross(q[1:4], q[0] * w + _cross(q[1:4], w))
        to_vt1 = sums[:, 0] + turned[:, 0]
        return to_vt1 + turned[:, 1], to_vt1, q_vt1, neck
    sums = sums.reshape((9,) + lead)
    u = q.reshape((14,) + lead).take(_U_PARTS, axis=0).reshape((3, 3, 2) + lead)  # u yzx, u zxy, c
    w = sums.take(_W_PARTS, axis=0).reshape((3, 3, 2) + lead)  # w, w zxy, w yzx
    inner = (u[2] * w[0] + (u[0] * w[1] - u[1] * w[2])).take(_ZXY_YZX, axis=0)
    turned = w[0] + 2.0 * (u[0] * inner[:3] - u[1] * inner[3:])
    to_vt1 = sums[::3] + turned[:, 0]  # up to vt1's centre plus vt1's turned vc7 offset
    return to_vt1 + turned[:, 1], to_vt1, q_vt1, neck


_HALF_TURNS = np.array([0.5 * N_LUMBAR, 0.5 * N_THORACIC])
# q (7, 2, ...) flattened: entry (component, chain) at 2 component + chain; the product's
# gathered lumbar entries, then its signed thoracic ones
_QM_GATHER = np.concatenate([2 * _QM_A.ravel(), 2 * _QM_SIGNED_B + 1])
_U_PARTS = np.array([4, 5, 6, 7, 2, 3, 6, 7, 2, 3, 4, 5, 0, 1, 0, 1, 0, 1])  # u yzx, u zxy, c of both
# sums (3, 3, ...) flattened: entry (component, chain) at 3 component + chain; the thoracic and
# neck ones, then rolled zxy and yzx
_W_PARTS = np.array([1, 2, 4, 5, 7, 8, 7, 8, 1, 2, 4, 5, 4, 5, 7, 8, 1, 2])
# phasor path: the per-joint step of each chain's multiplier is 1 for the lumbar and thoracic
# joints and the cervical weights for the neck; _PHASOR_CHAIN picks each step's chain,
# _PHASOR_GATHER lays the steps out as (chain, joint), padding on the last entry (step 0)
_PHASOR_CHAIN = np.array([0, 1] + [2] * len(CERVICAL) + [0])
_PHASOR_GATHER = np.full((3, N_THORACIC), 2 + len(CERVICAL))
_PHASOR_GATHER[0, :N_LUMBAR] = 0
_PHASOR_GATHER[1, :] = 1
_PHASOR_GATHER[2, :len(CERVICAL)] = np.arange(2, 2 + len(CERVICAL))
_PHASOR_GATHER = _PHASOR_GATHER.ravel()
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
_QM_CONJ_SIGN = _QM_SIGN * _CONJ[_QM_A]


_EPS = 1e-4
_PROBES = np.concatenate([np.zeros((1, 4)), _EPS * np.eye(4)])[:, None]  # (5, 1, 4)


def solve_spine_natural(
    model: SpineModel,
    root_rot: np.ndarray,
    root_pos: np.ndarray,
    head_rot: np.ndarray,
    skullbase_target: np.ndarray,
    local_rot: np.ndarray,
    hands_pos: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill ``local_rot`` (B, J, 3, 3) for the spine, neck and skull base; returns vt1's
    world rotation (B, 3, 3) and position (B, 3). ``hands_pos`` (B, 2, 3): the left and
    right hands' positions (world, m) for the hands' share of the twist; None: none.

    Stateless on purpose: every tick starts from the same even bend, so the live path
    gives exactly the offline result (a warm start from the previous tick saved time
    but let solutions drift along different branches, up to 12 cm in 1,000 ticks)."""
    p = model.params
    b = len(root_pos)
    rt = np.swapaxes(root_rot, -1, -2)
    head_rel = rt @ head_rot
    head_rel_q = quat_from_matrix(head_rel)
    target = np.einsum("bij,bj->bi", rt, skullbase_target - root_pos) - model.vl5_offset
    twist = 2.0 * np.arctan2(head_rel_q[:, 2], head_rel_q[:, 0])  # the head's twist about +Y
    twist = (twist + np.pi) % (2 * np.pi) - np.pi
    trunk_twist = np.zeros((b, 6))
    trunk_twist[:, 1] = twist * (p.trunk_twist_share * p.lumbar_twist_share / N_LUMBAR)
    trunk_twist[:, 4] = twist * (p.trunk_twist_share * (1 - p.lumbar_twist_share) / N_THORACIC)
    if hands_pos is not None and p.hand_twist_rad_per_m:
        # the shoulders turn with the arms, the left one forward when the left hand is ahead of
        # the right (the arms' swing in a gait, a one-handed reach); a turn about +Y takes the
        # left (+X) shoulder back, hence the minus
        ahead = np.einsum("bj,bj->b", root_rot[:, :, 2], hands_pos[:, 0] - hands_pos[:, 1])
        trunk_twist[:, 4] -= ahead * (p.hand_twist_rad_per_m / N_THORACIC)

    def rotvecs(x: np.ndarray) -> np.ndarray:
        """Per-segment lumbar and thoracic rotation vectors (..., B, 2, 3) for unknowns x (..., B, 4)."""
        return (x @ model.bend_map + trunk_twist).reshape(x.shape[:-1] + (2, 3))

    # unknowns: per-segment lumbar bend (x, z); thoracic = ratio * lumbar + its own (x, z);
    # start: the even bend that turns the straight spine's chord onto the target
    # (at zero trunk bend vt1 is the root's frame and the neck takes the head's whole rotation)
    straight = np.zeros((b, 3, 3))
    straight[:, 2] = _rotvec_of_unit_quat(head_rel_q)
    sums = _rodrigues_sums(model, straight)
    rest_chord = components_last(sums[:, 0] + sums[:, 1] + sums[:, 2])
    start = turn_between(rest_chord, target)
    x = np.zeros((b, 4))
    x[:, :2] = start[:, ::2] / np.asarray(model.bend_gain)[..., None]

    # the paths five points per avatar take, also for the last step's one point
    n_points = len(_PROBES)
    head_factors = _conj_product_factors(head_rel_q, (n_points, b))
    few = 4 * 2 * n_points * b <= _SMALL
    phasors = n_points * b * 9 >= 3 * _PHASOR_MIN

    def residual(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (n, B, 5) for the candidates x (n, B, 4) (a point and its probes, or the
        point alone), and the point's chain (10, B): what :func:`_trunk_points` gives besides
        the skull base, planar."""
        factors = head_factors if head_factors is None or len(x) == n_points else head_factors[:, :, :len(x)]
        pos, to_vt1, q_vt1, neck = _chain_points(model, rotvecs(x), head_rel_q, factors, few, phasors)
        r = np.empty(x.shape[:-1] + (5,))
        r[..., :3] = components_last(pos) - target
        r[..., 3:] = p.prior_weight_m * x[..., 2:]  # keep the thoracic bend near its share
        return r, np.concatenate([to_vt1[:, 0], q_vt1[:, 0], neck[:, 0]])

    # Each step costs one evaluation of five points: the new point and its four finite-
    # difference probes, so a step already has the next Jacobian (the last step needs none:
    # the point alone). Every step is taken: refusing the ones that do not lower the residual
    # is a branch, and neighbouring targets on either side of it gave thorax jumps. The
    # damping is proportional to the residual: near zero on a reachable target (fast, Gauss-
    # Newton convergence), and it keeps the steps short where the target is out of reach.
    r, kept = residual(x + _PROBES)  # (5, B, 5)
    for i in range(p.iterations):
        r0 = r[0]
        jac = ((r[1:] - r0) / _EPS).transpose(1, 2, 0)  # (B, 5, 4)
        jt = jac.swapaxes(1, 2)
        damping = np.sqrt(np.add.reduce(r0**2, axis=-1))[:, None, None] * model.damping_eye
        x = x + np.linalg.solve(jt @ jac + damping, -(jt @ r0[..., None]))[..., 0]
        r, kept = residual(x[None] if i + 1 == p.iterations else x + _PROBES)

    trunk = rotvecs(x)
    kept = np.ascontiguousarray(kept.T)
    to_vt1, q_vt1, neck_rv = kept[:, :3], kept[:, 3:7], kept[:, 7:]
    nc = len(model.cervical_weights)
    rv = np.empty((b, 2 + nc + 1, 3))
    rv[:, :2] = trunk
    rv[:, 2:2 + nc] = neck_rv[:, None, :] * model.cervical_weights[:, None]
    rv[:, -1] = neck_rv * model.cervical_share
    m = matrix_from_rotvec(rv)  # lumbar, thoracic, cervical joints, vc1 relative to vt1
    lumbar, thoracic, cervical = model.joint_slices
    local_rot[:, lumbar] = m[:, 0:1]
    local_rot[:, thoracic] = m[:, 1:2]
    local_rot[:, cervical] = m[:, 2:2 + nc]
    vt1_rel = matrix_from_quat(q_vt1)
    local_rot[:, model.skullbase] = np.swapaxes(vt1_rel @ m[:, -1], -1, -2) @ head_rel
    vt1_in_root = model.vl5_offset + to_vt1 - (vt1_rel @ model.vc7_offset[..., None])[..., 0]
    vt1_pos = root_pos + np.einsum("bij,bj->bi", root_rot, vt1_in_root)
    return root_rot @ vt1_rel, vt1_pos
