"""The immutable H-Anim skeleton built from body dimensions, and forward kinematics.

Frames: the avatar frame is right-handed, Y up, +Z forward (the figure faces +Z),
+X the figure's left, metres. In the rest pose every joint rotation is identity
and every joint frame is parallel to the avatar frame (H-Anim default pose:
standing, arms straight down, palms facing the thighs). The rest pose stands
with the soles on y = 0.

A pose is a root position (..., 3) in metres plus local joint rotations
(..., J, 4) as (w, x, y, z) quaternions or (..., J, 3, 3) matrices; the root's
local rotation is its world rotation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from functools import cached_property

import numpy as np

from .joints import joint_table
from .transforms import matrix_from_quat

DEFAULT_HEIGHT_M = 1.7504
"""Skull-tip height of the H-Anim default figure."""

_DEFAULT_HEAD_TOP_ABOVE_SKULLBASE_M = DEFAULT_HEIGHT_M - 1.6209


OFFSET_DIMENSIONS = frozenset({"neck_forward", "head_forward", "shoulder_forward"})


@dataclass(frozen=True)
class BodyDimensions:
    """A user's body measurements in metres; None means "from the proportions".

    height: floor to top of the skull, standing.
    upper_arm: shoulder joint to elbow. forearm: elbow to wrist.
    hand: wrist to the last middle-finger joint (distal interphalangeal).
    thigh: hip joint to knee. shank: knee to ankle. foot: ankle to the ball of the
    foot (metatarsophalangeal joint). ankle_height: ankle above the sole.
    shoulder_width: between the shoulder joint centres. shoulder_drop: how far the
    shoulder joints sit below the base of the neck (vc7). hip_width: between the hip
    joint centres. pelvis_to_neck: hip-joint midpoint to the base of the neck
    (vc7). neck: vc7 to the skull base. head: skull base to the top of the skull.

    proportions_height: the height of the H-Anim default figure that sizes every
    part no other field names (clavicles, pelvis, hands' inner proportions); by
    default the one that makes the whole figure ``height`` tall.

    Posture offsets (may be negative), forward = +Z in the standing rest pose:
    neck_forward: vc7 ahead of the hip-joint midpoint. head_forward: skull base
    ahead of vc7. shoulder_forward: shoulder joints ahead of vc7.
    """

    height: float | None = None
    upper_arm: float | None = None
    forearm: float | None = None
    hand: float | None = None
    thigh: float | None = None
    shank: float | None = None
    foot: float | None = None
    ankle_height: float | None = None
    shoulder_width: float | None = None
    shoulder_drop: float | None = None
    hip_width: float | None = None
    pelvis_to_neck: float | None = None
    neck: float | None = None
    head: float | None = None
    neck_forward: float | None = None
    head_forward: float | None = None
    shoulder_forward: float | None = None
    proportions_height: float | None = None

    def to_dict(self) -> dict[str, float]:
        """The dimensions that are set, by name (metres)."""
        return {k: float(v) for k, v in asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, data: dict) -> BodyDimensions:
        """Inverse of :meth:`to_dict`; unknown keys or non-positive lengths raise ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(
                f"unknown body dimension(s) {sorted(unknown)}; expected some of {sorted(known)}"
            )
        out = {}
        for k, v in data.items():
            if v is None:
                continue
            v = float(v)
            if k in OFFSET_DIMENSIONS:
                if not np.isfinite(v) or abs(v) > 0.3:
                    raise ValueError(f"body posture offset {k!r} = {v!r} m is not within ±0.3 m")
            elif not np.isfinite(v) or v <= 0 or v > 3.0:
                raise ValueError(f"body dimension {k!r} = {v!r} m is not a plausible length")
            out[k] = v
        return cls(**out)


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A flat, immutable joint hierarchy with parents before children.

    names: H-Anim joint names. parents: (J,) int, -1 for the root.
    offsets_m: (J, 3) rest offset of each joint from its parent, in the parent's
    frame (the root's is its rest position in the avatar frame).
    head_top_m: (3,) the top of the skull relative to skullbase, in its frame.
    dims: the body dimensions, every field filled in with the value this skeleton has.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets_m: np.ndarray
    head_top_m: np.ndarray
    dims: BodyDimensions

    def __post_init__(self) -> None:
        for arr in (self.parents, self.offsets_m, self.head_top_m):
            arr.setflags(write=False)

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @cached_property
    def _index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.names)}

    def index(self, name: str) -> int:
        """Index of a joint by its H-Anim name."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no joint named {name!r} in this skeleton") from None

    def indices(self, *names: str) -> np.ndarray:
        return np.array([self.index(n) for n in names], dtype=np.int64)

    @cached_property
    def rest_positions_m(self) -> np.ndarray:
        """(J, 3) joint positions in the rest pose, avatar frame."""
        pos = np.zeros((self.n_joints, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets_m[j] if p < 0 else pos[p] + self.offsets_m[j]
        pos.setflags(write=False)
        return pos

    @cached_property
    def levels(self) -> tuple[np.ndarray, ...]:
        """Joint indices grouped by depth in the tree (root first), for batched FK."""
        depth = np.zeros(self.n_joints, dtype=np.int64)
        for j, p in enumerate(self.parents):
            depth[j] = 0 if p < 0 else depth[p] + 1
        return tuple(np.flatnonzero(depth == d) for d in range(depth.max() + 1))

    @cached_property
    def fk_plan(self) -> FkPlan:
        """The joints in level order for :func:`forward_kinematics`."""
        return FkPlan(self.parents, self.offsets_m)

    def descendants(self, joint: int) -> np.ndarray:
        """Indices of every joint below ``joint`` (not including it)."""
        inside = np.zeros(self.n_joints, dtype=bool)
        inside[joint] = True
        for j, p in enumerate(self.parents):
            if p >= 0 and inside[p]:
                inside[j] = True
        inside[joint] = False
        return np.flatnonzero(inside)

    def with_offsets(self, offsets_m: np.ndarray) -> Skeleton:
        return replace(self, offsets_m=np.array(offsets_m, dtype=float))


_FK_LARGE = 64
"""From this many poses on, :func:`forward_kinematics` works batch-last (see there)..."""
_FK_CHUNK = 256
"""... on this many at a time."""


def forward_kinematics(
    skeleton: Skeleton, local_rot: np.ndarray, root_pos_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World joint frames from a pose.

    local_rot: (..., J, 3, 3) rotation matrices or (..., J, 4) quaternions (w, x, y, z).
    root_pos_m: (..., 3) world position of the root joint.
    Returns (world_rot (..., J, 3, 3), world_pos_m (..., J, 3)).

    The tree is walked level by level. For a few poses (a live tick) each level is one
    product of the parents' 3 x 4 world transforms by the level's 4 x 4 local ones
    ([rotation, offset; 0 0 0 1]), with the joints in level order so that a level, and
    mostly its parents, are slices: few numpy calls. For many poses (a crowd, a clip)
    the poses are the last axis and the 3 x 3 products are written out entry by entry:
    numpy's matrix product costs about 0.1 us per small matrix, the entry-wise sums a
    quarter of that.
    """
    local_rot = np.asarray(local_rot, dtype=float)
    if local_rot.shape[-1] == 4:
        local_rot = matrix_from_quat(local_rot)
    batch = local_rot.shape[:-3]
    n_joints = local_rot.shape[-3]
    rot = local_rot.reshape((-1, n_joints, 3, 3))
    root = np.broadcast_to(np.asarray(root_pos_m, dtype=float).reshape((-1, 3)), (len(rot), 3))
    if len(rot) >= _FK_LARGE:
        world_rot, world_pos = _fk_batch_last(skeleton, rot, root)
    else:
        world_rot, world_pos = _fk_level_order(skeleton, rot, root)
    return world_rot.reshape(batch + (n_joints, 3, 3)), world_pos.reshape(batch + (n_joints, 3))


def _fk_level_order(skeleton: Skeleton, rot: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`forward_kinematics` of N poses (N, J, 3, 3), roots (N, 3): 3 x 4 world
    transforms in level order."""
    plan = skeleton.fk_plan if isinstance(skeleton, Skeleton) else FkPlan(skeleton.parents, skeleton.offsets_m)
    n, n_joints = rot.shape[:2]
    local = np.empty((n, n_joints, 4, 4))
    local[..., :3, :3] = rot[:, plan.order]
    local[..., :3, 3] = plan.offsets.reshape((-1, n_joints, 3))
    local[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    world = np.empty((n, n_joints, 3, 4))
    roots = slice(0, plan.n_roots)
    world[:, roots] = local[:, roots, :3]
    world[:, roots, :, 3] = root[:, None]
    for joints, parents in plan.steps:
        par = world.take(parents, axis=1) if isinstance(parents, np.ndarray) else world[:, parents]
        np.matmul(par, local[:, joints], out=world[:, joints])
    world = world[:, plan.inverse]
    return np.ascontiguousarray(world[..., :3]), np.ascontiguousarray(world[..., 3])


def _fk_batch_last(skeleton: Skeleton, rot: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`forward_kinematics` of N poses (N, J, 3, 3), roots (N, 3), with the poses
    the last axis: 3 x 4 world transforms (J, 3, 4, n) for chunks of n poses (a chunk's
    arrays stay small enough to be reused rather than mapped afresh on every call)."""
    n_poses, n_joints = rot.shape[:2]
    offsets = np.asarray(skeleton.offsets_m, dtype=float)  # (J, 3) or one skeleton per pose (N, J, 3)
    offsets = np.moveaxis(offsets, 0, -1) if offsets.ndim == 3 else offsets[..., None]  # (J, 3, N | 1)
    levels, parents = skeleton.levels, skeleton.parents
    world_rot = np.empty((n_poses, n_joints, 3, 3))
    world_pos = np.empty((n_poses, n_joints, 3))
    for start in range(0, n_poses, _FK_CHUNK):
        sel = slice(start, min(start + _FK_CHUNK, n_poses))
        local = np.empty((n_joints, 3, 4, sel.stop - start))
        local[:, :, :3] = np.moveaxis(rot[sel], 0, -1)
        local[:, :, 3] = offsets[..., sel] if offsets.shape[-1] > 1 else offsets
        world = np.empty_like(local)
        world[levels[0]] = local[levels[0]]
        world[levels[0], :, 3] = root[sel].T
        for idx in levels[1:]:
            par, child = world[parents[idx]], local[idx]
            out = par[:, :, 0, None] * child[:, None, 0]
            out += par[:, :, 1, None] * child[:, None, 1]
            out += par[:, :, 2, None] * child[:, None, 2]
            out[:, :, 3] += par[:, :, 3]
            world[idx] = out
        world = np.moveaxis(world, -1, 0)
        world_rot[sel], world_pos[sel] = world[..., :3], world[..., 3]
    return world_rot, world_pos


class FkPlan:
    """The joints of a tree in level order for :func:`forward_kinematics`: ``order`` (J,)
    the joint indices by depth, ``inverse`` its inverse permutation, ``offsets`` (..., J, 3)
    in that order, and per level below the roots (a slice of the order, its parents as a
    slice or an index array into the order)."""

    def __init__(self, parents: np.ndarray, offsets: np.ndarray) -> None:
        depth = np.zeros(len(parents), dtype=np.int64)
        for j, p in enumerate(parents):
            depth[j] = 0 if p < 0 else depth[p] + 1
        self.order = np.argsort(depth, kind="stable")
        self.inverse = np.argsort(self.order)
        self.offsets = np.asarray(offsets, dtype=float)[..., self.order, :]
        self.n_roots = int(np.sum(depth == 0))
        self.steps: list[tuple[slice, slice | np.ndarray]] = []
        start = self.n_roots
        for d in range(1, int(depth.max(initial=0)) + 1):
            stop = start + int(np.sum(depth == d))
            par = self.inverse[parents[self.order[start:stop]]]
            if np.all(par == par[0]):
                spec: slice | np.ndarray = slice(int(par[0]), int(par[0]) + 1)  # one parent: broadcast
            elif np.all(np.diff(par) == 1):
                spec = slice(int(par[0]), int(par[-1]) + 1)
            else:
                spec = par
            self.steps.append((slice(start, stop), spec))
            start = stop


# --- building a skeleton from body dimensions --------------------------------


def _scale_offset_to(offsets: np.ndarray, j: int, length: float) -> None:
    n = np.linalg.norm(offsets[j])
    offsets[j] *= length / n


def build_skeleton(dims: BodyDimensions | None = None) -> Skeleton:
    """The 87-joint H-Anim skeleton for a body.

    The H-Anim default figure (1.7504 m) is scaled uniformly and then each given
    segment length replaces the scaled one; the scale is chosen so the figure's
    height is ``dims.height`` (as near as the given lengths allow). Left and right
    are symmetric; the rest pose stands with the soles on y = 0. Building again
    from the resolved ``skeleton.dims`` gives the same skeleton.
    """
    dims = dims or BodyDimensions()
    if dims.proportions_height:
        return _build(dims, dims.proportions_height / DEFAULT_HEIGHT_M)
    if not dims.height:
        return _build(dims, 1.0)
    scale = dims.height / DEFAULT_HEIGHT_M
    for _ in range(8):
        skel = _build(dims, scale)
        err = dims.height - skel.dims.height
        if abs(err) < 1e-9:
            break
        # d(height)/d(scale): what the scale still moves once named lengths are fixed
        probe = _build(dims, scale * 1.01).dims.height - skel.dims.height
        if abs(probe) < 1e-6:
            break
        scale = float(np.clip(scale + err * 0.01 * scale / probe, 0.3, 3.0))
    return _build(dims, scale)


def _build(dims: BodyDimensions, scale: float) -> Skeleton:
    table = joint_table()
    names, parents = table.names, table.parents
    ix = {n: i for i, n in enumerate(names)}
    centres = table.default_centres_m * scale
    offsets = centres.copy()
    offsets[1:] = centres[1:] - centres[parents[1:]]
    head_len = _DEFAULT_HEAD_TOP_ABOVE_SKULLBASE_M * scale

    def rest() -> np.ndarray:
        pos = np.zeros_like(offsets)
        for j, p in enumerate(parents):
            pos[j] = offsets[j] if p < 0 else pos[p] + offsets[j]
        return pos

    def scale_subtree(joint: str, factor: float | np.ndarray) -> None:
        j = ix[joint]
        inside = np.zeros(len(names), dtype=bool)
        inside[j] = True
        for k, p in enumerate(parents):
            if p >= 0 and inside[p]:
                inside[k] = True
        inside[j] = False
        offsets[inside] *= factor

    for side in "lr":
        if dims.upper_arm:
            _scale_offset_to(offsets, ix[f"{side}_elbow"], dims.upper_arm)
        if dims.forearm:
            _scale_offset_to(offsets, ix[f"{side}_radiocarpal"], dims.forearm)
        if dims.hand:
            pos = rest()
            cur = np.linalg.norm(
                pos[ix[f"{side}_carpal_distal_interphalangeal_3"]] - pos[ix[f"{side}_radiocarpal"]]
            )
            scale_subtree(f"{side}_radiocarpal", dims.hand / cur)
        if dims.thigh:
            _scale_offset_to(offsets, ix[f"{side}_knee"], dims.thigh)
        if dims.shank:
            _scale_offset_to(offsets, ix[f"{side}_talocrural"], dims.shank)
        if dims.foot or dims.ankle_height:
            pos = rest()
            v = pos[ix[f"{side}_metatarsophalangeal"]] - pos[ix[f"{side}_talocrural"]]
            length = dims.foot or float(np.linalg.norm(v))
            ah = dims.ankle_height or (-v[1] * length / np.linalg.norm(v))
            ah = min(ah, 0.95 * length)
            horiz = np.hypot(v[0], v[2])
            factor = np.array([np.sqrt(length**2 - ah**2) / horiz, ah / max(-v[1], 1e-6), 0.0])
            factor[2] = factor[0]
            scale_subtree(f"{side}_talocrural", factor)

    spine_up = ["vl5", "vl4", "vl3", "vl2", "vl1"] + [f"vt{i}" for i in range(12, 0, -1)] + ["vc7"]
    neck_up = ["vc6", "vc5", "vc4", "vc3", "vc2", "vc1", "skullbase"]

    def fit(chain: list[str], base: np.ndarray, tip: str, forward: float | None, length: float | None) -> None:
        """Shift the chain's offsets forward (z) so ``tip`` is ``forward`` ahead of ``base``,
        then stretch them vertically (y) so it is ``length`` from it: exact in one pass."""
        if forward is not None:
            delta = forward - (rest()[ix[tip], 2] - base[2])
            for n in chain:
                offsets[ix[n], 2] += delta / len(chain)
        if length:
            pos = rest()
            v = pos[ix[tip]] - base
            start = pos[parents[ix[chain[0]]], 1] - base[1]  # the part of v_y the chain does not hold
            want_y = np.sqrt(max(length**2 - v[0] ** 2 - v[2] ** 2, 1e-6))
            k = (want_y - start) / (v[1] - start)
            for n in chain:
                offsets[ix[n], 1] *= k

    pos = rest()
    fit(spine_up, 0.5 * (pos[ix["l_hip"]] + pos[ix["r_hip"]]), "vc7", dims.neck_forward, dims.pelvis_to_neck)
    fit(neck_up, rest()[ix["vc7"]], "skullbase", dims.head_forward, dims.neck)
    if dims.shoulder_forward is not None:
        pos = rest()
        for side in "lr":
            delta = (pos[ix["vc7"], 2] + dims.shoulder_forward) - pos[ix[f"{side}_shoulder"], 2]
            offsets[ix[f"{side}_shoulder"], 2] += delta
    if dims.shoulder_width:
        pos = rest()
        for side, sign in (("l", 1.0), ("r", -1.0)):
            delta = sign * dims.shoulder_width / 2 - pos[ix[f"{side}_shoulder"], 0]
            offsets[ix[f"{side}_shoulder"], 0] += delta
    if dims.shoulder_drop:
        pos = rest()
        for side in "lr":
            delta = (pos[ix["vc7"], 1] - dims.shoulder_drop) - pos[ix[f"{side}_shoulder"], 1]
            offsets[ix[f"{side}_shoulder"], 1] += delta
    if dims.hip_width:
        pos = rest()
        for side, sign in (("l", 1.0), ("r", -1.0)):
            delta = sign * dims.hip_width / 2 - pos[ix[f"{side}_hip"], 0]
            offsets[ix[f"{side}_hip"], 0] += delta
    if dims.head:
        head_len = dims.head

    # Soles on the floor: the lower of the ball-of-foot and the subtalar points at y = 0.
    pos = rest()
    feet = [ix[f"{s}_{n}"] for s in "lr" for n in ("metatarsophalangeal", "tarsometatarsal")]
    offsets[0, 1] -= pos[feet, 1].min()
    pos = rest()
    head_top = np.array([0.0, head_len, 0.0])

    def dist(a: str, b: str) -> float:
        return float(np.linalg.norm(pos[ix[a]] - pos[ix[b]]))

    hipmid = 0.5 * (pos[ix["l_hip"]] + pos[ix["r_hip"]])
    resolved = BodyDimensions(
        height=float(pos[ix["skullbase"], 1] + head_len),
        upper_arm=dist("l_shoulder", "l_elbow"),
        forearm=dist("l_elbow", "l_radiocarpal"),
        hand=dist("l_radiocarpal", "l_carpal_distal_interphalangeal_3"),
        thigh=dist("l_hip", "l_knee"),
        shank=dist("l_knee", "l_talocrural"),
        foot=dist("l_talocrural", "l_metatarsophalangeal"),
        ankle_height=float(pos[ix["l_talocrural"], 1] - pos[ix["l_metatarsophalangeal"], 1]),
        shoulder_width=dist("l_shoulder", "r_shoulder"),
        shoulder_drop=float(pos[ix["vc7"], 1] - pos[ix["l_shoulder"], 1]),
        hip_width=dist("l_hip", "r_hip"),
        pelvis_to_neck=float(np.linalg.norm(pos[ix["vc7"]] - hipmid)),
        neck=dist("vc7", "skullbase"),
        head=float(head_len),
        neck_forward=float(pos[ix["vc7"], 2] - hipmid[2]),
        head_forward=float(pos[ix["skullbase"], 2] - pos[ix["vc7"], 2]),
        shoulder_forward=float(pos[ix["l_shoulder"], 2] - pos[ix["vc7"], 2]),
        proportions_height=float(scale * DEFAULT_HEIGHT_M),
    )
    return Skeleton(names, parents.copy(), offsets, head_top, resolved)
