"""Fingers: a relaxed rest pose and a grip value 0..1 that curls them.

Each finger joint flexes about the axis perpendicular to its rest bone and to
the palm normal (the palm faces the thigh at rest: -X for the left hand, +X for
the right), so a positive angle curls the finger towards the palm.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..skeleton import Skeleton
from ..transforms import normalize

_EYE3 = np.eye(3)

RELAXED_DEG = {"carpometacarpal": 0.0, "metacarpophalangeal": 12.0, "proximal": 15.0, "distal": 8.0,
               "thumb": 8.0}
FIST_DEG = {"carpometacarpal": 0.0, "metacarpophalangeal": 85.0, "proximal": 100.0, "distal": 60.0,
            "thumb": 40.0}


def _kind(name: str) -> str:
    if name.endswith("_1"):
        return "thumb"
    for k in ("carpometacarpal", "metacarpophalangeal", "proximal", "distal"):
        if k in name:
            return k
    raise ValueError(name)


@dataclass(frozen=True)
class HandGeometry:
    skeleton: Skeleton
    side: str

    @cached_property
    def joints(self) -> np.ndarray:
        wrist = self.skeleton.index(f"{self.side}_radiocarpal")
        return self.skeleton.descendants(wrist)

    @cached_property
    def axes(self) -> np.ndarray:
        """(N, 3) flexion axis of each finger joint, in its own (rest-aligned) frame; (B, N, 3)
        on a :class:`~avatar_server.solvers.batch.SkeletonBatch`."""
        skel = self.skeleton
        palm = np.array([-1.0, 0.0, 0.0]) if self.side == "l" else np.array([1.0, 0.0, 0.0])
        axes = []
        for j in self.joints:
            children = np.flatnonzero(skel.parents == j)
            bone = skel.offsets_m[..., children[0] if len(children) else j, :]
            axes.append(normalize(np.cross(bone, palm)))
        return np.stack(axes, axis=-2)

    @cached_property
    def relaxed_rad(self) -> np.ndarray:
        return np.radians([RELAXED_DEG[_kind(self.skeleton.names[j])] for j in self.joints])

    @cached_property
    def fist_rad(self) -> np.ndarray:
        return np.radians([FIST_DEG[_kind(self.skeleton.names[j])] for j in self.joints])

    @cached_property
    def curl_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """[axis]x and [axis]x^2 of every joint (:func:`_curl`)."""
        return _curl(self.axes)


def _curl(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[k]x and [k]x^2 (..., N, 3, 3) of unit axes k (..., N, 3): Rodrigues' rotation by t about k is
    I + sin(t) [k]x + (1 - cos(t)) [k]x^2."""
    k = np.swapaxes(np.cross(axes[..., None, :], _EYE3), -1, -2)  # column j: axis x e_j
    return k, k @ k


def _rotations(k: np.ndarray, k2: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(B, N, 3, 3) rotations by angle (B, N) rad about the axes of :func:`_curl`."""
    return _EYE3 + np.sin(angle)[..., None, None] * k + (1.0 - np.cos(angle))[..., None, None] * k2


def _grip(grip: np.ndarray) -> np.ndarray:
    """Grip clipped to 0..1, NaN as 0 (fmax and fmin skip NaN)."""
    return np.fmin(np.fmax(np.asarray(grip, dtype=float), 0.0), 1.0)


def solve_fingers(geom: HandGeometry, grip: np.ndarray, local_rot: np.ndarray) -> None:
    """Fill the finger joints of one hand in ``local_rot`` (B, J, 3, 3); grip (B,) in 0..1."""
    angle = geom.relaxed_rad + _grip(grip)[:, None] * (geom.fist_rad - geom.relaxed_rad)  # (B, N)
    local_rot[:, geom.joints] = _rotations(*geom.curl_axes, angle)


@dataclass(frozen=True)
class BothHands:
    """Both hands' finger joints as one set, so one call curls all of them."""

    hands: tuple[HandGeometry, HandGeometry]

    @cached_property
    def joints(self) -> np.ndarray:
        return np.concatenate([h.joints for h in self.hands])

    @cached_property
    def axes(self) -> np.ndarray:
        return np.concatenate([h.axes for h in self.hands], axis=-2)

    @cached_property
    def relaxed_rad(self) -> np.ndarray:
        return np.concatenate([h.relaxed_rad for h in self.hands])

    @cached_property
    def curl_rad(self) -> np.ndarray:
        return np.concatenate([h.fist_rad - h.relaxed_rad for h in self.hands])

    @cached_property
    def side_of_joint(self) -> np.ndarray:
        """0 (left) or 1 (right) for each of :attr:`joints`."""
        return np.repeat([0, 1], [len(h.joints) for h in self.hands])

    @cached_property
    def curl_by_side(self) -> np.ndarray:
        """(2, N) grip (left, right) to curl angle of each joint: :attr:`curl_rad` in its
        side's row, zero in the other."""
        out = np.zeros((2, len(self.joints)))
        out[self.side_of_joint, np.arange(len(self.joints))] = self.curl_rad
        return out

    @cached_property
    def curl_axes(self) -> tuple[np.ndarray, np.ndarray]:
        return _curl(self.axes)

    @cached_property
    def distinct_angles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The joints' angles follow few distinct rules (side and kind of joint): each rule's
        relaxed angle (U,), curl (U,) and side (U,), and the rule of each entry of the joints'
        matrices (9 N,)."""
        rules, which = np.unique(np.stack([self.relaxed_rad, self.curl_rad, self.side_of_joint]), axis=1,
                                 return_inverse=True)
        return rules[0], rules[1], rules[2].astype(int), np.repeat(which.ravel(), 9)

    @cached_property
    def flat_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """[axis]x, [axis]x^2 and the identity of every joint (:func:`_curl`), row-major
        entries of the joints in turn: (..., 9 N)."""
        k, k2 = self.curl_axes
        n = len(self.joints)
        return k.reshape(k.shape[:-3] + (9 * n,)), k2.reshape(k2.shape[:-3] + (9 * n,)), np.tile(_EYE3.ravel(), n)

    @cached_property
    def runs(self) -> tuple[tuple[int, int, int], ...]:
        """(skeleton index of the first joint, first, end) of each run of consecutive joint
        indices, first and end as positions in :attr:`joints`."""
        cut = np.flatnonzero(np.diff(self.joints) != 1) + 1
        edges = [0, *cut.tolist(), len(self.joints)]
        return tuple((int(self.joints[a]), a, b) for a, b in zip(edges[:-1], edges[1:], strict=True))


# From this many avatars on, solve_both_hands takes the sines once per distinct angle (a
# quarter of the joints) and writes each run of joints in place, all its matrices' entries
# as one row per avatar (numpy loops over the 3 x 3 matrices' short axes slowly); below,
# the fewer numpy calls of the plain way pay more. (As matrix products with the entries
# spread over their rules it is exact too, but OpenBLAS runs a product that size on
# several threads, which on a busy machine costs several times what it saves.)
_MANY_AVATARS = 12


def solve_both_hands(hands: BothHands, grip: np.ndarray, local_rot: np.ndarray) -> None:
    """:func:`solve_fingers` for both hands at once; grip (B, 2) in 0..1, left then right."""
    g = _grip(grip)
    if len(g) < _MANY_AVATARS or local_rot.strides[-3:] != tuple(np.array([9, 3, 1]) * local_rot.itemsize):
        angle = hands.relaxed_rad + g @ hands.curl_by_side  # (B, N): one non-zero term per joint
        local_rot[:, hands.joints] = _rotations(*hands.curl_axes, angle)
        return
    relaxed, curl, side, rule = hands.distinct_angles
    angle = relaxed + g[:, side] * curl  # (B, U): the sums above (the other side's term is 0)
    sin, vers = np.sin(angle), 1.0 - np.cos(angle)
    k, k2, eye = hands.flat_terms
    for joint, first, end in hands.runs:
        # _rotations' I + sin [k]x + (1 - cos) [k]x^2 with the identity added last: it
        # changes only the diagonal, where [k]x is zero, so every sum rounds alike
        out = local_rot[:, joint:joint + end - first].reshape(len(g), -1)
        at = slice(9 * first, 9 * end)
        np.multiply(sin[:, rule[at]], k[..., at], out=out)
        term = vers[:, rule[at]]
        term *= k2[..., at]
        out += term
        out += eye[at]
