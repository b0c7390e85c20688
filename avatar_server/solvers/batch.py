"""Many skeletons of one topology as one batch, for solving avatars of different
sizes in one vectorized call.

A :class:`SkeletonBatch` has a :class:`~avatar_server.skeleton.Skeleton`'s joint
names, parents and index look-ups, with ``offsets_m`` and ``rest_positions_m`` of shape
(B, J, 3): one row per avatar. The solvers' geometry objects index joints as
``offsets_m[..., j, :]``, so built on a batch they hold (B, ...) arrays and broadcast
against the tick's (B, ...) inputs exactly as a single skeleton's (...) arrays do.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from ..skeleton import Skeleton


class SkeletonBatch:
    """B skeletons with the same joints (names and parents), different bone offsets."""

    def __init__(self, skeletons: list[Skeleton]) -> None:
        if not skeletons:
            raise ValueError("a skeleton batch needs at least one skeleton")
        first = skeletons[0]
        for s in skeletons[1:]:
            if s.names != first.names or not np.array_equal(s.parents, first.parents):
                raise ValueError("every skeleton of a batch needs the same joints (names and parents)")
        self.skeletons = list(skeletons)
        self.names = first.names
        self.parents = first.parents
        self.offsets_m = np.stack([s.offsets_m for s in skeletons])
        self.rest_positions_m = np.stack([s.rest_positions_m for s in skeletons])
        self._first = first

    def __len__(self) -> int:
        return len(self.skeletons)

    @property
    def n_joints(self) -> int:
        return self._first.n_joints

    def index(self, name: str) -> int:
        return self._first.index(name)

    def indices(self, *names: str) -> np.ndarray:
        return self._first.indices(*names)

    @cached_property
    def levels(self) -> tuple[np.ndarray, ...]:
        return self._first.levels

    def descendants(self, joint: int) -> np.ndarray:
        return self._first.descendants(joint)
