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
from ..transforms import matrix_from_rotvec, norm, rotation_between, rotvec_from_matrix, swing_twist
from .spine import CERVICAL, SpineJoints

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
    iterations: int = 3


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
    cum = np.cumsum(model.cervical_weights)
    neck = vt1[..., None, :, :] @ matrix_from_rotvec(neck_rv[..., None, :] * cum[:, None])  # (..., 7, 3, 3)
    carriers = np.concatenate([chain, neck], axis=-3)  # (..., 24, 3, 3): carry vl4..skullbase offsets
    pos = np.einsum("...kij,...kj->...i", carriers, model.offsets)
    return pos, neck_rv


_EPS = 1e-4
_PROBES = np.concatenate([np.zeros((1, 4)), _EPS * np.eye(4)])
_FRACS = np.array([1.0, 0.5, 0.25])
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
    target = np.einsum("bij,bj->bi", rt, skullbase_target - root_pos) - model.vl5_offset
    _, twist = swing_twist(head_rel, np.array([0.0, 1.0, 0.0]))
    trunk_twist = p.trunk_twist_share * twist
    tw_l = trunk_twist * p.lumbar_twist_share / N_LUMBAR
    tw_t = trunk_twist * (1 - p.lumbar_twist_share) / N_THORACIC

    # unknowns: per-segment lumbar bend (x, z); thoracic = ratio * lumbar + its own (x, z)
    ratio = p.thoracic_bend_ratio
    iterations = p.iterations
    x = np.zeros((b, 4))
    rest_chord, _ = _skull_base(model, _chain_rotations(model, np.zeros((b, 3)), np.zeros((b, 3))), head_rel)
    start = rotvec_from_matrix(rotation_between(rest_chord, target)) / np.asarray(model.bend_gain)[..., None]
    x[:, 0], x[:, 1] = start[:, 0], start[:, 2]

    def rotvecs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-segment lumbar and thoracic rotation vectors for unknowns x (..., B, 4)."""
        lum = np.empty(x.shape[:-1] + (3,))
        tho = np.empty(x.shape[:-1] + (3,))
        lum[..., 0], lum[..., 1], lum[..., 2] = x[..., 0], tw_l, x[..., 1]
        tho[..., 0], tho[..., 1], tho[..., 2] = ratio * x[..., 0] + x[..., 2], tw_t, ratio * x[..., 1] + x[..., 3]
        return lum, tho

    def residual(x: np.ndarray) -> np.ndarray:
        """Residuals (..., B, 5) for unknowns x (..., B, 4): many candidates in one call."""
        lum, tho = rotvecs(x)
        pos, _ = _skull_base(model, _chain_rotations(model, lum, tho), head_rel)
        prior = p.prior_weight_m * x[..., 2:]  # keep the thoracic bend near its share
        return np.concatenate([pos - target, prior], axis=-1)

    fracs = _FRACS[:, None, None]
    cols = np.arange(b)
    for _ in range(iterations):
        r = residual(x[None] + _PROBES[:, None])  # (5, B, 5): base point and 4 finite differences
        r0 = r[0]
        jac = np.moveaxis((r[1:] - r0) / _EPS, 0, -1)  # (B, 5, 4)
        jt = np.swapaxes(jac, 1, 2)
        step = np.linalg.solve(jt @ jac + p.damping * _EYE4, -np.einsum("bij,bj->bi", jt, r0)[..., None])[..., 0]
        # backtracking: the full, half or quarter step, whichever leaves the smallest residual
        cands = x[None] + fracs * step[None]
        cost = np.sum(residual(cands) ** 2, axis=-1)  # (3, B)
        best = np.argmin(cost, axis=0)
        improved = cost[best, cols] < np.sum(r0**2, axis=-1)
        x = np.where(improved[:, None], cands[best, cols], x)

    lum, tho = rotvecs(x)
    chain = _chain_rotations(model, lum, tho)
    _, neck_rv = _skull_base(model, chain, head_rel)
    nl = N_LUMBAR
    nc = len(model.cervical_weights)
    rv = np.empty((b, 2 + nc + 1, 3))
    rv[:, 0], rv[:, 1] = lum, tho
    rv[:, 2:2 + nc] = neck_rv[:, None, :] * model.cervical_weights[:, None]
    rv[:, -1] = neck_rv * model.cervical_weights.sum()
    m = matrix_from_rotvec(rv)  # lumbar, thoracic, cervical joints, vc1 relative to vt1
    local_rot[:, model.lt_index[:nl]] = m[:, 0:1]
    local_rot[:, model.lt_index[nl:]] = m[:, 1:2]
    local_rot[:, model.cervical_index] = m[:, 2:2 + nc]
    vt1_rel = chain[:, -1]
    vc1_rel = vt1_rel @ m[:, -1]
    local_rot[:, model.skullbase] = np.swapaxes(vc1_rel, -1, -2) @ head_rel
    vt1_in_root = model.vl5_offset + np.einsum("...kij,...kj->...i", chain[:, :-1],
                                               model.offsets[..., : N_LUMBAR + N_THORACIC - 1, :])
    vt1_pos = root_pos + np.einsum("bij,bj->bi", root_rot, vt1_in_root)
    return root_rot @ vt1_rel, vt1_pos
