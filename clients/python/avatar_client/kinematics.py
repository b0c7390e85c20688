"""Forward kinematics from the skeleton a hello announces. Pure numpy: no I/O, no clock.

The rules are ``protocol/SPEC.md`` section 1, with quaternions (w, x, y, z) acting on
column vectors::

    world_rot[j] = world_rot[parent[j]] * local_rot[j]        (the root's local rotation is its world rotation)
    world_pos[j] = world_pos[parent[j]] + world_rot[parent[j]] * offset[j]
    world_pos[root] = root_pos

Joints are grouped by depth (the root is level 0), so one level is one vectorised
step: about 20 numpy calls for the 87-joint skeleton instead of one per joint, and
any leading batch dimensions (frames, avatars) come for free.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from avatar_server.wire import AvatarInfo


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions (..., 4), (w, x, y, z): rotate by b, then by a."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack((
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ), axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4), (w, x, y, z)."""
    q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


@dataclass(frozen=True, eq=False)
class Rig:
    """A skeleton as FK needs it: parents (J,) int, -1 for the root at joint 0 and
    ``parents[j] < j`` otherwise; offsets_m (J, 3), each joint's rest offset from its
    parent in the parent's frame, metres; names (J,) for lookups."""

    parents: np.ndarray
    offsets_m: np.ndarray
    names: tuple[str, ...] = ()
    _levels: tuple[np.ndarray, ...] = field(init=False, repr=False, default=())

    def __post_init__(self) -> None:
        parents = np.asarray(self.parents, dtype=np.int64)
        offsets = np.asarray(self.offsets_m, dtype=float)
        n = len(parents)
        if n == 0 or parents[0] != -1:
            raise ValueError("joint 0 must be the root (parent -1)")
        if np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, n)):
            raise ValueError("every joint but the root needs a parent with a smaller index")
        if offsets.shape != (n, 3):
            raise ValueError(f"offsets_m must be ({n}, 3), got {offsets.shape}")
        if self.names and len(self.names) != n:
            raise ValueError(f"{len(self.names)} names for {n} joints")
        depth = np.zeros(n, dtype=np.int64)
        for j in range(1, n):
            depth[j] = depth[parents[j]] + 1
        levels = tuple(np.flatnonzero(depth == d) for d in range(1, int(depth.max()) + 1))
        for name, value in (("parents", parents), ("offsets_m", offsets), ("_levels", levels)):
            object.__setattr__(self, name, value)

    @classmethod
    def from_info(cls, info: AvatarInfo) -> Rig:
        """From an :class:`avatar_server.wire.AvatarInfo` (a hello's or an event's skeleton)."""
        return cls(np.array(info.parents), np.array(info.offsets_m, dtype=float).reshape(-1, 3), tuple(info.joints))

    @property
    def n_joints(self) -> int:
        return len(self.parents)

    def index(self, joint: str) -> int:
        """The wire index of a joint name (e.g. "l_wrist")."""
        try:
            return self.names.index(joint)
        except ValueError:
            raise KeyError(f"no joint {joint!r} in this skeleton") from None

    def forward(self, local_quat: np.ndarray, root_pos_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (..., J, 4) (w, x, y, z) and positions (..., J, 3) metres from local
        rotations (..., J, 4) and the root's world position (..., 3)."""
        local = np.asarray(local_quat, dtype=float)
        root = np.asarray(root_pos_m, dtype=float)
        if local.shape[-2:] != (self.n_joints, 4):
            raise ValueError(f"local_quat must be (..., {self.n_joints}, 4), got {local.shape}")
        batch = np.broadcast_shapes(local.shape[:-2], root.shape[:-1])
        world_q = np.empty(batch + (self.n_joints, 4))
        world_p = np.empty(batch + (self.n_joints, 3))
        world_q[..., 0, :] = local[..., 0, :]
        world_p[..., 0, :] = root
        for idx in self._levels:
            par = self.parents[idx]
            pq = world_q[..., par, :]
            world_q[..., idx, :] = quat_multiply(pq, local[..., idx, :])
            world_p[..., idx, :] = world_p[..., par, :] + quat_rotate(pq, self.offsets_m[idx])
        return world_q, world_p


def forward_kinematics(parents, offsets_m, local_quat, root_pos_m) -> tuple[np.ndarray, np.ndarray]:
    """One-shot :meth:`Rig.forward`; build a :class:`Rig` once when calling it per frame."""
    return Rig(np.asarray(parents), np.asarray(offsets_m, dtype=float)).forward(local_quat, root_pos_m)
