"""The natural head and spine: a distribution that follows the real spine, solved
so the skull base lands where the head sensor puts it.

- Bend: the 5 lumbar segments share one per-segment bend and the 12 thoracic ones
  another; the pair is solved (Gauss-Newton, a few steps) so the skull base reaches
  its target, with a prior that a thoracic segment bends ``thoracic_bend_ratio``
  as much as a lumbar one (the lumbar spine does most of the flexion).
- Twist: ``trunk_twist_share`` of the head's twist relative to the pelvis goes to
  the trunk, most of it to the thoracic segments (``lumbar_twist_share`` to the
  lumbar ones); the neck takes the rest.
- Neck: the head's orientation relative to vt1 is spread over the seven cervical
  joints (``neck_share`` of it) and the skull base takes the remainder, so the
  head has exactly the sensor's orientation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..skeleton import Skeleton
from ..transforms import (
    cross,
    matrix_from_quat,
    matrix_from_rotvec,
    norm,
    quat_from_matrix,
    quat_multiply,
    rotvec_from_matrix,
)
from .spine import (
    CERVICAL,
    SpineJoints,
    shared_axis_coefficients,
    shared_axis_multipliers,
    shared_axis_sums,
    sinc,
    turn_between,
)

N_LUMBAR = 5
N_THORACIC = 12


@dataclass(frozen=True)
class NaturalSpineParams:
    trunk_twist_share: float = 0.4
    lumbar_twist_share: float = 0.25
    thoracic_bend_ratio: float = 0.5
    neck_share: float = 0.65
    prior_weight_m: float = 0.05  # how strongly (m of skull-base error per rad) the bend prior holds
    damping: float = 1e-5  # Levenberg-Marquardt damping (m^2 per rad^2)
    iterations: int = 4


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
    def cervical_cumulative(self) -> np.ndarray:
        """How much of the neck rotation each cervical joint's frame has turned (vc7 .. vc1)."""
        return np.cumsum(self.cervical_weights)

    @cached_property
    def chain_multipliers(self) -> np.ndarray:
        """(3, 2, 12): for the lumbar, thoracic and neck chains, the multiple k of the chain's
        per-segment rotation vector that turns each offset (zero-padded), and k^2 / 2."""
        k = np.zeros((3, N_THORACIC))
        k[0, :N_LUMBAR] = np.arange(1, N_LUMBAR + 1)
        k[1] = np.arange(1, N_THORACIC + 1)
        k[2, :len(CERVICAL)] = self.cervical_cumulative
        return shared_axis_multipliers(k)

    @cached_property
    def phasor_steps(self) -> np.ndarray:
        """(10,): half the per-joint multiplier steps the phasor path turns by (see _PHASOR_CHAIN)."""
        return 0.5 * np.concatenate([[1.0, 1.0], self.cervical_weights, [0.0]])

    @cached_property
    def chain_offset_sums(self) -> np.ndarray:
        """(3, 3) or (B, 3, 3): each chain's offsets summed (its sum at zero rotation)."""
        return self.chain_offsets.sum(axis=-2)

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


def _rodrigues_sums(model: SpineModel, r: np.ndarray) -> np.ndarray:
    """sum_i exp(k_ci r_c) offsets_ci for the lumbar, thoracic and neck chains at once:
    rotation vectors r (..., 3, 3) (chain, xyz); multipliers k and offsets from the model
    (:attr:`SpineModel.chain_multipliers`, :attr:`SpineModel.chain_offsets`; zero-padded
    offsets add nothing).
    Every rotation of a chain shares its axis (spine.py: sums of rotations that share an axis)."""
    t = norm(r) + 1e-300
    if r.size < 3 * _PHASOR_MIN:
        v = np.matmul(shared_axis_coefficients(t, model.chain_multipliers), model.chain_offsets)  # (..., C, 2, 3)
    else:
        # Many points: e^(i k t / 2) by a running product of each chain's per-joint phasors
        # (a few distinct sines per point instead of 2 n), then one matrix product per chain.
        z = np.cumprod(np.exp(1j * (t[..., _PHASOR_CHAIN] * model.phasor_steps))[..., _PHASOR_GATHER], axis=-1)
        s2 = z.imag * (2.0 / t)[..., None]  # 2 sin(k t / 2) / t
        lead = z.shape[:-2]
        coef = np.empty((3,) + lead + (2, N_THORACIC))  # chain first, for one product per chain
        cz = np.moveaxis(coef, 0, -3)
        cz[..., 0, :] = s2 * z.real  # sin(k t) / t
        cz[..., 1, :] = 0.5 * s2 * s2  # (1 - cos(k t)) / t^2
        off = model.chain_offsets
        if off.ndim == 3:
            v = np.moveaxis(np.matmul(coef.reshape(3, -1, N_THORACIC), off).reshape((3,) + lead + (2, 3)), 0, -3)
        else:
            v = np.matmul(cz, off)
    return shared_axis_sums(r, v, model.chain_offset_sums)


def _rotvec_of_unit_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle in [0, pi]) of unit (w, x, y, z) quaternions."""
    v = q[..., 1:] * np.copysign(1.0, q[..., :1])
    s = norm(v)[..., None] + 1e-300
    return v * (2.0 * np.arctan2(s, np.abs(q[..., :1])) / s)


def _trunk_points(model: SpineModel, trunk: np.ndarray, head_rel_q: np.ndarray):
    """The chain for per-segment lumbar and thoracic rotation vectors ``trunk`` (..., 2, 3)
    and the head's (w, x, y, z) rotation relative to the root, without building the chain's
    matrices (what :func:`_skull_base` gives for :func:`_chain_rotations`, to rounding).

    Returns the skull base position (..., 3) relative to vl5 in the root frame, the same
    for vt1 plus vt1's turned :attr:`SpineModel.vc7_offset`, vt1's (w, x, y, z) rotation
    (..., 4) relative to the root, and the neck's rotation vector (..., 3) in vt1's frame."""
    t = norm(trunk)[..., None] * _HALF_TURNS
    q = np.concatenate([np.cos(t), _HALF_TURNS * sinc(t) * trunk], axis=-1)  # vl1 / vl5, vt1 / vl1
    q_lum = q[..., 0, :]
    q_vt1 = quat_multiply(q_lum, q[..., 1, :])
    neck = _rotvec_of_unit_quat(quat_multiply(q_vt1 * _CONJ, head_rel_q))
    sums = _rodrigues_sums(model, np.concatenate([trunk, neck[..., None, :]], axis=-2))
    # sums (..., 3, 3): lumbar, thoracic, neck, each in its base frame
    # the thoracic sum turned from vl1's frame, the neck's from vt1's
    carry = np.concatenate([q_lum[..., None, :], q_vt1[..., None, :]], axis=-2)
    u = carry[..., 1:]
    w = sums[..., 1:, :]
    turned = w + 2.0 * cross(u, carry[..., :1] * w + cross(u, w))
    to_vt1 = sums[..., 0, :] + turned[..., 0, :]  # up to vt1's centre plus vt1's turned vc7 offset
    return to_vt1 + turned[..., 1, :], to_vt1, q_vt1, neck


_HALF_TURNS = np.array([[0.5 * N_LUMBAR], [0.5 * N_THORACIC]])
# phasor path: the per-joint step of each chain's multiplier is 1 for the lumbar and thoracic
# joints and the cervical weights for the neck; _PHASOR_CHAIN picks each step's chain,
# _PHASOR_GATHER lays the steps out as (chain, joint), padding on the last entry (step 0)
_PHASOR_CHAIN = np.array([0, 1] + [2] * len(CERVICAL) + [0])
_PHASOR_GATHER = np.full((3, N_THORACIC), 2 + len(CERVICAL))
_PHASOR_GATHER[0, :N_LUMBAR] = 0
_PHASOR_GATHER[1, :] = 1
_PHASOR_GATHER[2, :len(CERVICAL)] = np.arange(2, 2 + len(CERVICAL))
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


_EPS = 1e-4
_PROBES = np.concatenate([np.zeros((1, 4)), _EPS * np.eye(4)])
_EYE4 = np.eye(4)


def solve_spine_natural(
    model: SpineModel,
    root_rot: np.ndarray,
    root_pos: np.ndarray,
    head_rot: np.ndarray,
    skullbase_target: np.ndarray,
    local_rot: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill ``local_rot`` (B, J, 3, 3) for the spine, neck and skull base; returns vt1's
    world rotation (B, 3, 3) and position (B, 3).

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

    def rotvecs(x: np.ndarray) -> np.ndarray:
        """Per-segment lumbar and thoracic rotation vectors (..., B, 2, 3) for unknowns x (..., B, 4)."""
        return (x @ model.bend_map + trunk_twist).reshape(x.shape[:-1] + (2, 3))

    # unknowns: per-segment lumbar bend (x, z); thoracic = ratio * lumbar + its own (x, z);
    # start: the even bend that turns the straight spine's chord onto the target
    # (at zero trunk bend vt1 is the root's frame and the neck takes the head's whole rotation)
    straight = np.zeros((b, 3, 3))
    straight[:, 2] = _rotvec_of_unit_quat(head_rel_q)
    sums = _rodrigues_sums(model, straight)
    rest_chord = sums[:, 0] + sums[:, 1] + sums[:, 2]
    start = turn_between(rest_chord, target)
    x = np.zeros((b, 4))
    x[:, :2] = start[:, ::2] / np.asarray(model.bend_gain)[..., None]

    def residual(x: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Residuals (5, B, 5) for the candidates x (5, B, 4) (a point and its probes), and
        the point's chain (what :func:`_trunk_points` gives besides the skull base)."""
        pos, to_vt1, q_vt1, neck = _trunk_points(model, rotvecs(x), head_rel_q)
        prior = p.prior_weight_m * x[..., 2:]  # keep the thoracic bend near its share
        return np.concatenate([pos - target, prior], axis=-1), (to_vt1[0], q_vt1[0], neck[0])

    # Each step costs one evaluation of five points: the new point and its four finite-
    # difference probes, so an accepted step already has the next Jacobian. A step that
    # does not lower the residual is refused and retried at a quarter of its length.
    r, kept = residual(x[None] + _PROBES[:, None])  # (5, B, 5)
    scale = np.ones((b, 1))
    for _ in range(p.iterations):
        jac = np.moveaxis((r[1:] - r[0]) / _EPS, 0, -1)  # (B, 5, 4)
        jt = np.swapaxes(jac, 1, 2)
        step = np.linalg.solve(jt @ jac + p.damping * _EYE4, -(jt @ r[0][..., None]))[..., 0]
        x_new = x + scale * step
        r_new, new = residual(x_new[None] + _PROBES[:, None])
        improved = np.sum(r_new[0] ** 2, axis=-1) < np.sum(r[0] ** 2, axis=-1)
        x = np.where(improved[:, None], x_new, x)
        r = np.where(improved[None, :, None], r_new, r)
        kept = tuple(np.where(improved[:, None], a, k) for a, k in zip(new, kept, strict=True))
        scale = np.where(improved[:, None], 1.0, 0.25 * scale)

    trunk = rotvecs(x)
    to_vt1, q_vt1, neck_rv = kept
    nl = N_LUMBAR
    nc = len(model.cervical_weights)
    rv = np.empty((b, 2 + nc + 1, 3))
    rv[:, :2] = trunk
    rv[:, 2:2 + nc] = neck_rv[:, None, :] * model.cervical_weights[:, None]
    rv[:, -1] = neck_rv * model.cervical_weights.sum()
    m = matrix_from_rotvec(rv)  # lumbar, thoracic, cervical joints, vc1 relative to vt1
    local_rot[:, model.lt_index[:nl]] = m[:, 0:1]
    local_rot[:, model.lt_index[nl:]] = m[:, 1:2]
    local_rot[:, model.cervical_index] = m[:, 2:2 + nc]
    vt1_rel = matrix_from_quat(q_vt1)
    local_rot[:, model.skullbase] = np.swapaxes(vt1_rel @ m[:, -1], -1, -2) @ head_rel
    vt1_in_root = model.vl5_offset + to_vt1 - (vt1_rel @ model.vc7_offset[..., None])[..., 0]
    vt1_pos = root_pos + np.einsum("bij,bj->bi", root_rot, vt1_in_root)
    return root_rot @ vt1_rel, vt1_pos
