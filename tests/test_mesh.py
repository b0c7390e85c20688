"""The body mesh: shapes, the torso the arm solver uses, the glTF node graph, and posing it.

The glTF checks read the binary back two ways: our own reading of the JSON chunk (glTF
2.0: local = T * R * S, world = parent world * local) and trimesh's loader.
"""

from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest
import trimesh

from avatar_server.cli import main
from avatar_server.mesh.body import body_parts
from avatar_server.mesh.gltf import body_glb
from avatar_server.mesh.shapes import box, ellipsoid, tapered_capsule
from avatar_server.mesh.torso import SPINE, rest_torso, torso_sections
from avatar_server.skeleton import BodyDimensions, build_skeleton, forward_kinematics
from avatar_server.solvers.natural_arms import torso_depth
from avatar_server.transforms import matrix_from_quat, quat_normalize


def gltf_json(glb: bytes) -> dict:
    """The JSON chunk of a glTF binary (glTF 2.0 section 4.4)."""
    magic, version, length = struct.unpack_from("<4sII", glb, 0)
    assert (magic, version, length) == (b"glTF", 2, len(glb))
    chunk_len, chunk_type = struct.unpack_from("<II", glb, 12)
    assert chunk_type == 0x4E4F534A  # "JSON"
    return json.loads(glb[20:20 + chunk_len])


def node_graph(doc: dict) -> tuple[list[str], list[int], np.ndarray]:
    """Node names, parent indices (-1 for a scene root) and translations."""
    nodes = doc["nodes"]
    parents = [-1] * len(nodes)
    for i, n in enumerate(nodes):
        for c in n.get("children", []):
            parents[c] = i
    trans = np.array([n.get("translation", [0.0, 0.0, 0.0]) for n in nodes])
    return [n["name"] for n in nodes], parents, trans


def gltf_world_positions(doc: dict, rotations_xyzw: dict[str, np.ndarray], root_translation: np.ndarray,
                         root: str) -> dict[str, np.ndarray]:
    """World node origins with node rotations set (glTF x, y, z, w) and the root moved."""
    nodes = doc["nodes"]
    out: dict[str, np.ndarray] = {}

    def visit(i: int, parent_m: np.ndarray) -> None:
        n = nodes[i]
        assert "matrix" not in n and "scale" not in n
        t = np.asarray(root_translation if n["name"] == root else n["translation"], dtype=float)
        x, y, z, w = rotations_xyzw.get(n["name"], n.get("rotation", [0.0, 0.0, 0.0, 1.0]))
        local = np.eye(4)
        local[:3, :3] = matrix_from_quat(np.array([w, x, y, z]))
        local[:3, 3] = t
        m = parent_m @ local
        out[n["name"]] = m[:3, 3]
        for c in n.get("children", []):
            visit(c, m)

    for r in doc["scenes"][doc.get("scene", 0)]["nodes"]:
        visit(r, np.eye(4))
    return out


@pytest.fixture(scope="module")
def skel():
    return build_skeleton(BodyDimensions(height=1.8))


@pytest.fixture(scope="module")
def glb(skel):
    return body_glb(skel)


# --- shapes -------------------------------------------------------------------------------


@pytest.mark.parametrize("part", [
    tapered_capsule([0, 0, 0], [0.05, -0.3, 0.02], 0.05, 0.03),
    tapered_capsule([0, 0, 0], [0.1, 0, 0], 0.02, 0.03, u_hint=(0, 1, 0), scale_u=(0.5, 1.0)),
    ellipsoid([0, 1, 0], [0.1, 0.2, 0.15]),
    box([0, 0, 0], [0.1, 0.2, 0.3]),
], ids=["capsule", "flattened capsule", "ellipsoid", "box"])
def test_shapes_are_closed_and_wound_outwards(part):
    m = trimesh.Trimesh(part.vertices, part.faces)  # merges the box's split corners
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0  # outward normals


def test_capsule_and_ellipsoid_sizes():
    c = tapered_capsule([0, 0, 0], [0, -0.3, 0], 0.05, 0.03, n_around=64, n_cap=16)
    assert c.vertices[:, 1].max() == pytest.approx(0.05, abs=1e-9)
    assert c.vertices[:, 1].min() == pytest.approx(-0.33, abs=1e-9)
    assert np.abs(c.vertices[:, 0]).max() == pytest.approx(0.05, abs=1e-3)
    e = ellipsoid([0, 1, 0], [0.1, 0.2, 0.15])
    assert np.allclose(e.vertices.max(axis=0), [0.1, 1.2, 0.15], atol=2e-3)
    assert np.allclose(e.vertices.min(axis=0), [-0.1, 0.8, -0.15], atol=2e-3)


# --- the torso is the arm solver's --------------------------------------------------------


def test_torso_sections_lie_on_the_arm_solvers_capsule(skel):
    torso = rest_torso(skel)
    sections = torso_sections(skel)
    assert set(sections) == set(SPINE)
    for name, part in sections.items():
        depth, _ = torso_depth(torso, part.vertices)
        on_surface = np.abs(depth) < 1e-6
        # the flat caps where neighbours meet are inside; nothing is outside
        assert on_surface.mean() > 0.8, name
        assert depth.min() > -1e-6, name
    # with the margin the arm solver adds, the same surface is 3 cm inside its capsule
    widened = rest_torso(skel, margin_m=0.03)
    assert torso_depth(widened, sections["vt8"].vertices)[0].min() > 0
    assert widened.half_width - torso.half_width == pytest.approx(0.03)


def test_every_body_part_is_closed_and_wound_outwards(skel):
    parts = body_parts(skel)
    assert len(parts) > 60
    for name, part in parts.items():
        m = trimesh.Trimesh(part.vertices, part.faces)
        assert m.is_winding_consistent and m.volume > 0, name
    # fingers, hands, feet and head are there on both sides
    for n in ("skullbase", "l_radiocarpal", "r_carpal_distal_interphalangeal_5", "l_talocrural", "r_knee"):
        assert n in parts


def test_soles_on_the_floor_and_head_at_the_height(skel):
    parts = body_parts(skel)
    rest = skel.rest_positions_m
    world_min_y = {n: (p.vertices + rest[skel.index(n)])[:, 1].min() for n, p in parts.items()}
    for s in "lr":
        feet = [world_min_y[f"{s}_{n}"] for n in ("talocrural", "tarsometatarsal", "metatarsophalangeal")]
        assert min(feet) == pytest.approx(0.0, abs=3e-3)
    head = parts["skullbase"].vertices + rest[skel.index("skullbase")]
    assert head[:, 1].max() == pytest.approx(skel.dims.height, abs=0.03)
    assert min(world_min_y.values()) > -1e-3


def test_segment_sizes_scale_with_height():
    small, tall = build_skeleton(BodyDimensions(height=1.5)), build_skeleton(BodyDimensions(height=1.9))
    ps, pt = body_parts(small), body_parts(tall)
    k = 1.9 / 1.5
    for name in ("l_shoulder", "l_hip", "skullbase", "vt8", "r_radiocarpal", "l_talocrural"):
        ext_s = np.ptp(ps[name].vertices, axis=0)
        ext_t = np.ptp(pt[name].vertices, axis=0)
        assert np.allclose(ext_t / ext_s, k, rtol=0.02), (name, ext_t / ext_s)
    # limb radii follow the height, lengths the given dimensions
    long_arms = build_skeleton(BodyDimensions(height=1.5, upper_arm=0.4))
    arm = body_parts(long_arms)["l_shoulder"].vertices
    assert np.ptp(arm[:, 1]) > np.ptp(ps["l_shoulder"].vertices[:, 1]) + 0.08
    assert np.ptp(arm[:, 0]) == pytest.approx(np.ptp(ps["l_shoulder"].vertices[:, 0]), rel=0.02)


# --- the glTF node graph --------------------------------------------------------------------


def test_glb_nodes_are_the_joints_with_their_hierarchy_and_rest_offsets(skel, glb):
    doc = gltf_json(glb)
    names, parents, trans = node_graph(doc)
    assert sorted(names) == sorted(skel.names) and len(names) == 87
    order = [names.index(n) for n in skel.names]
    for j, i in enumerate(order):
        p = parents[i]
        assert (names[p] if p >= 0 else None) == (skel.names[skel.parents[j]] if skel.parents[j] >= 0 else None)
    assert np.abs(trans[order] - skel.offsets_m).max() < 1e-6
    for n in doc["nodes"]:
        assert "matrix" not in n and n.get("rotation", [0, 0, 0, 1]) == [0, 0, 0, 1]
        if "mesh" in n:
            assert doc["meshes"][n["mesh"]]["primitives"][0]["attributes"]["NORMAL"] >= 0
    assert doc["scenes"][0]["nodes"] == [names.index("humanoid_root")]


def test_posing_the_glb_node_graph_gives_the_skeletons_forward_kinematics(skel, glb):
    doc = gltf_json(glb)
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = quat_normalize(rng.normal(size=(skel.n_joints, 4)))
        root = rng.normal(size=3)
        _, world = forward_kinematics(skel, q, root)
        rot_xyzw = {n: q[j, [1, 2, 3, 0]].tolist() for j, n in enumerate(skel.names)}
        got = gltf_world_positions(doc, rot_xyzw, root, "humanoid_root")
        assert np.abs(np.array([got[n] for n in skel.names]) - world).max() < 1e-6


def test_trimesh_loads_the_glb_and_poses_it_the_same(skel, glb):
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    assert len(scene.geometry) == len(body_parts(skel))
    rng = np.random.default_rng(3)
    q = quat_normalize(rng.normal(size=(skel.n_joints, 4)))
    root = np.array([0.3, 1.1, -0.2])
    _, world = forward_kinematics(skel, q, root)
    for j, n in enumerate(skel.names):
        m = np.eye(4)
        m[:3, :3] = matrix_from_quat(q[j])
        m[:3, 3] = root if j == 0 else skel.offsets_m[j]
        parent = scene.graph.transforms.parents[n]
        scene.graph.update(frame_from=parent, frame_to=n, matrix=m)
    for j, n in enumerate(skel.names):
        assert np.abs(scene.graph.get(n)[0][:3, 3] - world[j]).max() < 1e-6
    # a node's geometry moves with it: the posed hand mesh is around the posed wrist
    wrist = skel.index("l_radiocarpal")
    transform, geom = scene.graph.get("l_radiocarpal")
    verts = trimesh.transform_points(scene.geometry[geom].vertices, transform)
    assert np.linalg.norm(verts.mean(axis=0) - world[wrist]) < 0.12


def test_export_mesh_command(tmp_path, capsys):
    out = tmp_path / "body.glb"
    assert main(["export-mesh", "--height", "1.6", str(out)]) == 0
    doc = gltf_json(out.read_bytes())
    names, _, trans = node_graph(doc)
    skel = build_skeleton(BodyDimensions(height=1.6))
    assert np.abs(trans[names.index("l_elbow")] - skel.offsets_m[skel.index("l_elbow")]).max() < 1e-6
    body = tmp_path / "body.json"
    body.write_text(json.dumps({"height": 1.7, "upper_arm": 0.35}))
    assert main(["export-mesh", "--body-json", str(body), str(out)]) == 0
    names, _, trans = node_graph(gltf_json(out.read_bytes()))
    assert np.linalg.norm(trans[names.index("l_elbow")]) == pytest.approx(0.35, abs=1e-6)
    body.write_text(json.dumps({"height": 1.7, "arm": 0.35}))
    assert main(["export-mesh", "--body-json", str(body), str(out)]) == 1
    assert "unknown body dimension" in capsys.readouterr().err
