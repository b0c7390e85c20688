"""Each avatar's body mesh (glTF binary) for ``GET /avatars/<id>/body.glb``, built on
first request in a worker thread and cached per skeleton.

The cache key is the skeleton's content (offsets, head top, dimensions), so avatars
with the same body share one mesh and an avatar whose skeleton changes (a reload, a
calibration) gets a new one on its next request. trimesh is imported on the first
build only: a daemon nobody asks for a mesh never loads it.
"""

from __future__ import annotations

import asyncio
import hashlib
from collections import OrderedDict

from ..skeleton import Skeleton


def skeleton_key(skeleton: Skeleton) -> str:
    """A digest of everything the mesh is built from."""
    h = hashlib.sha256()
    h.update("\n".join(skeleton.names).encode())
    for arr in (skeleton.parents, skeleton.offsets_m, skeleton.head_top_m):
        h.update(arr.tobytes())
    h.update(repr(sorted(skeleton.dims.to_dict().items())).encode())
    return h.hexdigest()[:32]


def _build(skeleton: Skeleton) -> bytes:
    from ..mesh.gltf import body_glb

    return body_glb(skeleton)


class BodyMeshes:
    """Built meshes by skeleton key (at most ``size``, least recently used dropped);
    concurrent requests for one skeleton share one build."""

    def __init__(self, size: int = 32) -> None:
        self.size = size
        self._done: OrderedDict[str, bytes] = OrderedDict()
        self._building: dict[str, asyncio.Task] = {}
        self.builds = 0

    async def get(self, skeleton: Skeleton) -> tuple[str, bytes]:
        """(key, glb bytes) for a skeleton."""
        key = skeleton_key(skeleton)
        data = self._done.get(key)
        if data is not None:
            self._done.move_to_end(key)
            return key, data
        task = self._building.get(key)
        if task is None:
            task = asyncio.get_running_loop().create_task(asyncio.to_thread(_build, skeleton))
            self._building[key] = task
            task.add_done_callback(lambda t: self._finish(key, t))
            self.builds += 1
        return key, await asyncio.shield(task)

    def _finish(self, key: str, task: asyncio.Task) -> None:
        self._building.pop(key, None)
        if task.cancelled() or task.exception() is not None:
            return
        self._done[key] = task.result()
        while len(self._done) > self.size:
            self._done.popitem(last=False)
