"""The body mesh as a glTF 2.0 binary (.glb) scene graph, written with trimesh.

One node per joint, named exactly as the skeleton's joint (H-Anim 2.0), with the
skeleton's hierarchy; each node's rest transform is a translation by the joint's rest
offset from its parent (metres, the parent's frame; the root's: its rest position) and
no rotation, and carries its segment's mesh (:mod:`.body`) in its own frame. Setting
every node's rotation to the joint's local rotation (glTF quaternions are x, y, z, w:
reorder ours, w, x, y, z) and the root node's translation to the root position poses
the body (protocol/SPEC.md, "HTTP"). glTF axes are ours: Y up, +Z forward, metres.

Only the I/O layers (the CLI, the daemon's HTTP route) import this module: trimesh is
kept off the solve path (tests/test_architecture.py).
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..skeleton import Skeleton
from .body import body_parts
from .shapes import vertex_normals

GLB_CONTENT_TYPE = "model/gltf-binary"
SKIN_RGBA = (0.80, 0.64, 0.52, 1.0)
LEFT_RGBA = (0.56, 0.66, 0.82, 1.0)
"""Linear base colours: the body, and the left hand and foot (to tell left from right)."""
WORLD = "__world__"  # trimesh's base frame; not written as a node


def _material(rgba: tuple[float, ...]) -> trimesh.visual.material.PBRMaterial:
    return trimesh.visual.material.PBRMaterial(baseColorFactor=list(rgba), metallicFactor=0.0, roughnessFactor=0.8)


def body_scene(skeleton: Skeleton) -> trimesh.Scene:
    """The posable body as a trimesh scene graph (node per joint, see the module docstring)."""
    parts = body_parts(skeleton)
    skin, left = _material(SKIN_RGBA), _material(LEFT_RGBA)
    scene = trimesh.Scene(base_frame=WORLD)
    for j, name in enumerate(skeleton.names):
        p = int(skeleton.parents[j])
        parent = WORLD if p < 0 else skeleton.names[p]
        transform = np.eye(4)
        transform[:3, 3] = skeleton.offsets_m[j]
        part = parts.get(name)
        if part is None:
            scene.graph.update(frame_from=parent, frame_to=name, matrix=transform)
            continue
        mat = left if name.startswith("l_") and _is_extremity(name) else skin
        mesh = trimesh.Trimesh(part.vertices, part.faces, vertex_normals=vertex_normals(part), process=False,
                               visual=trimesh.visual.TextureVisuals(material=mat))
        scene.add_geometry(mesh, geom_name=name, node_name=name, parent_node_name=parent, transform=transform)
    return scene


def _is_extremity(name: str) -> bool:
    return any(k in name for k in ("carp", "phalang", "talocrural", "tarso", "tarsal"))


def _translations_not_matrices(tree: dict) -> None:
    """trimesh writes node matrices; write translation (rotation identity at rest) so a
    viewer sets rotation and translation directly, as glTF animation does."""
    for node in tree.get("nodes", []):
        m = node.pop("matrix", None)
        if m is None:
            continue
        m = np.asarray(m, dtype=float).reshape(4, 4).T  # glTF matrices are column-major
        if not np.allclose(m[:3, :3], np.eye(3), atol=1e-12):
            raise ValueError(f"node {node.get('name')!r} has a rest rotation; the body mesh expects none")
        node["translation"] = [float(v) for v in m[:3, 3]]


def body_glb(skeleton: Skeleton) -> bytes:
    """The body as glTF binary bytes (``model/gltf-binary``)."""
    return trimesh.exchange.gltf.export_glb(body_scene(skeleton), include_normals=True,
                                            tree_postprocessor=_translations_not_matrices)
