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
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..skeleton import Skeleton
from ..transforms import matrix_from_rotvec, normalize, rotation_between, rotvec_from_matrix, swing_twist

LUMBAR_THORACIC = ("vl5", "vl4", "vl3", "vl2", "vl1") + tuple(f"vt{i}" for i in range(12, 0, -1))
CERVICAL = ("vc7", "vc6", "vc5", "vc4", "vc3", "vc2", "vc1")
SPINE_ITERATIONS = 4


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
    def gain(self) -> float:
        """How far the vl5->skullbase chord turns per radian of per-segment bend."""
        beta = 1e-3
        c0 = self.lever_offsets.sum(axis=0)
        c1 = chord(self, np.array([[beta, 0.0, 0.0]]))[0]
        ang = np.arccos(np.clip(np.dot(normalize(c0), normalize(c1)), -1, 1))
        return float(ang / beta)


def segment_powers(rotvec: np.ndarray, n: int) -> np.ndarray:
    """(B, n, 3, 3): rotations k * rotvec for k = 1..n (one segment's rotation applied k times)."""
    k = np.arange(1, n + 1, dtype=float)
    return matrix_from_rotvec(rotvec[:, None, :] * k[None, :, None])


def chord(geom: SpineGeometry, rotvec: np.ndarray) -> np.ndarray:
    """(B, 3) vl5 -> skullbase vector in the root frame when every lumbar/thoracic
    segment has local rotation exp(rotvec) and the neck is at rest."""
    powers = segment_powers(rotvec, len(LUMBAR_THORACIC))
    return np.einsum("bkij,kj->bi", powers, geom.lever_offsets)


def solve_spine_paper(
    geom: SpineGeometry,
    root_rot: np.ndarray,
    root_pos: np.ndarray,
    head_rot: np.ndarray,
    skullbase_target: np.ndarray,
    local_rot: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill ``local_rot`` (B, J, 3, 3) for vl5..vt1, vc7..vc1 and skullbase.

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
    c = geom.lever_offsets.sum(axis=0)
    delta = rotvec_from_matrix(rotation_between(np.broadcast_to(c, target.shape), target))
    rv[:, [0, 2]] += delta[:, [0, 2]] / geom.gain
    for _ in range(SPINE_ITERATIONS):
        c = chord(geom, rv)
        delta = rotvec_from_matrix(rotation_between(c, target))
        rv[:, [0, 2]] += delta[:, [0, 2]] / geom.gain

    powers = segment_powers(rv, n)
    local_rot[:, geom.lt_index] = powers[:, :1]
    local_rot[:, geom.cervical_index] = np.eye(3)
    vt1_rot = root_rot @ powers[:, -1]
    # cervical joints are identity, so vc1's world rotation is vt1's
    local_rot[:, geom.skullbase] = np.swapaxes(vt1_rot, -1, -2) @ head_rot
    vt1_in_root = geom.vl5_offset + np.einsum("bkij,kj->bi", powers[:, :-1], geom.lever_offsets[:-1])
    vt1_pos = root_pos + np.einsum("bij,bj->bi", root_rot, vt1_in_root)
    return vt1_rot, vt1_pos
