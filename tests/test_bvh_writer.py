"""BVH writer: Euler conversion, file structure, and a write -> parse -> FK round trip."""

from __future__ import annotations

import io
import itertools
import re

import numpy as np
import pytest

from avatar_server.bvh_writer import _format_rows, bvh_text, write_bvh
from avatar_server.mocap.bvh import bvh_forward_kinematics, parse_bvh
from avatar_server.skeleton import BodyDimensions, build_skeleton, forward_kinematics
from avatar_server.transforms import (
    euler_from_matrix,
    matrix_from_euler,
    matrix_from_quat,
    quat_from_axis_angle,
    quat_normalize,
)

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]
SKEL = build_skeleton()


def euler_deg_from_matrix(m: np.ndarray, order: str) -> np.ndarray:
    """The angles the writer puts in a MOTION row: transforms.euler_from_matrix in degrees."""
    return np.degrees(euler_from_matrix(m, order))


def random_pose(rng: np.random.Generator, n_frames: int, spread: float = 1.0):
    """(F, J, 4) quaternions with rotation angles up to ~spread rad, and (F, 3) root positions."""
    axis = rng.normal(size=(n_frames, SKEL.n_joints, 3))
    angle = rng.uniform(-spread, spread, size=(n_frames, SKEL.n_joints))
    q = quat_from_axis_angle(axis, angle)
    root = rng.uniform(-2.0, 2.0, size=(n_frames, 3)) + np.array([0.0, 1.0, 0.0])
    return q, root


def read_back(text: str, scale_to_m: float = 1.0):
    """Joint positions (F, J, 3) in metres, in our skeleton's joint order, from BVH text."""
    clip = parse_bvh(text, scale_to_m=scale_to_m)
    world_rot, world_pos = bvh_forward_kinematics(clip)
    order = [clip.names.index(n) for n in SKEL.names]
    return clip, world_rot[:, order], world_pos[:, order]


# --- Euler angles -------------------------------------------------------------


@pytest.mark.parametrize("order", ORDERS)
def test_euler_inverts_matrix_from_euler_for_random_rotations(order):
    rng = np.random.default_rng(1)
    m = matrix_from_quat(rng.normal(size=(5000, 4)))
    deg = euler_deg_from_matrix(m, order)
    assert np.all(np.abs(deg[:, 1]) <= 90.0) and np.all(np.abs(deg) <= 180.0)
    np.testing.assert_allclose(matrix_from_euler(np.radians(deg), order), m, atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("away_rad", [0.0, 1e-15, 1e-12, 1e-9, 1e-7, 1e-5, 4e-5, 1e-3])
def test_euler_is_exact_at_and_near_gimbal(order, away_rad):
    rng = np.random.default_rng(2)
    ang = rng.uniform(-np.pi, np.pi, size=(400, 3))
    ang[:200, 1] = np.pi / 2 - away_rad
    ang[200:, 1] = -np.pi / 2 + away_rad
    m = matrix_from_euler(ang, order)
    back = matrix_from_euler(np.radians(euler_deg_from_matrix(m, order)), order)
    np.testing.assert_allclose(back, m, atol=1e-12)


def test_euler_rejects_a_non_tait_bryan_order():
    with pytest.raises(ValueError):
        euler_deg_from_matrix(np.eye(3), "ZXZ")


# --- number formatting ----------------------------------------------------------


def test_format_rows_matches_savetxt():
    rng = np.random.default_rng(3)
    data = np.concatenate(
        [rng.normal(size=(50, 7)) * s for s in (1e-4, 1.0, 100.0, 1e5)] + [np.full((1, 7), 1e6 - 1e-7)]
    )
    data[0, :3] = (0.0, 1.0, -1.0)
    ref = io.StringIO()
    np.savetxt(ref, data, fmt="%.6f")
    # savetxt prints values that round to zero from below as "-0.000000"; we print "0.000000"
    assert _format_rows(data, 6) == ref.getvalue().replace("-0.000000", "0.000000")


def test_format_rows_prints_no_negative_zero():
    assert _format_rows(np.array([[-0.0, -1e-9, 1e-9, -4e-7]]), 6) == "0.000000 0.000000 0.000000 0.000000\n"


# --- file structure ---------------------------------------------------------------


def test_structure_of_the_file():
    rng = np.random.default_rng(4)
    q, root = random_pose(rng, 5)
    text = bvh_text(SKEL, q, root, 1 / 60)
    lines = text.splitlines()
    assert lines[0] == "HIERARCHY"
    assert lines[1] == "ROOT humanoid_root"
    assert lines[3].split() == ["OFFSET", "0", "0", "0"]
    root_channels = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
    assert lines[4].split() == root_channels.split()
    joints = re.findall(r"^\s*(?:ROOT|JOINT) (\S+)$", text, flags=re.M)
    assert sorted(joints) == sorted(SKEL.names)
    assert text.count("{") == text.count("}") == SKEL.n_joints + text.count("End Site")
    leaves = set(range(SKEL.n_joints)) - set(SKEL.parents.tolist())
    assert text.count("End Site") == len(leaves) == 13
    assert text.count("CHANNELS 3 Zrotation Xrotation Yrotation") == SKEL.n_joints - 1

    m = lines.index("MOTION")
    assert lines[m + 1] == "Frames: 5"
    assert lines[m + 2] == f"Frame Time: {1 / 60!r}"
    rows = lines[m + 3 :]
    assert len(rows) == 5
    assert all(len(r.split()) == 3 + 3 * SKEL.n_joints for r in rows)


def test_frame_time_is_written_exactly():
    q = np.tile([1.0, 0, 0, 0], (2, SKEL.n_joints, 1))
    for ft in (0.0333332, 1 / 120, 0.01):
        text = bvh_text(SKEL, q, np.zeros((2, 3)), ft)
        (line,) = [ln for ln in text.splitlines() if ln.startswith("Frame Time:")]
        assert float(line.split(":")[1]) == ft
        assert parse_bvh(text, scale_to_m=1.0).frame_time_s == ft


def test_rest_pose_writes_zero_angles_and_our_offsets():
    q = np.tile([1.0, 0, 0, 0], (1, SKEL.n_joints, 1))
    root = SKEL.offsets_m[0][None]
    clip = parse_bvh(bvh_text(SKEL, q, root, 0.01), scale_to_m=1.0)
    np.testing.assert_array_equal(clip.motion[0, 3:], 0.0)
    np.testing.assert_allclose(clip.motion[0, :3], root[0], atol=5e-7)
    for j, name in enumerate(SKEL.names[1:], start=1):
        np.testing.assert_allclose(clip.offsets[clip.names.index(name)], SKEL.offsets_m[j], atol=1e-9)


def test_end_sites_continue_the_bone_and_the_head_reaches_the_skull_top():
    q = np.tile([1.0, 0, 0, 0], (1, SKEL.n_joints, 1))
    clip = parse_bvh(bvh_text(SKEL, q, np.zeros((1, 3)), 0.01), scale_to_m=1.0)
    assert len(clip.end_sites) == 13
    for j, end in clip.end_sites.items():
        name = clip.names[j]
        assert np.linalg.norm(end) > 0.005, name
        if name == "skullbase":
            np.testing.assert_allclose(end, SKEL.head_top_m, atol=1e-9)
        else:
            bone = SKEL.offsets_m[SKEL.index(name)]
            np.testing.assert_allclose(end, 0.6 * bone, atol=1e-9)


def test_units_cm_scales_lengths_only():
    rng = np.random.default_rng(5)
    q, root = random_pose(rng, 3)
    m_clip = parse_bvh(bvh_text(SKEL, q, root, 0.01), scale_to_m=1.0)
    cm_clip = parse_bvh(bvh_text(SKEL, q, root, 0.01, units="cm"), scale_to_m=0.01)
    np.testing.assert_allclose(cm_clip.offsets, 100 * m_clip.offsets, atol=1e-7)
    np.testing.assert_allclose(cm_clip.motion[:, :3], 100 * m_clip.motion[:, :3], atol=1e-4)
    np.testing.assert_allclose(cm_clip.motion[:, 3:], m_clip.motion[:, 3:], atol=0)


def test_write_bvh_writes_the_text(tmp_path):
    rng = np.random.default_rng(6)
    q, root = random_pose(rng, 4)
    path = tmp_path / "out.bvh"
    write_bvh(path, SKEL, q, root, 1 / 30, order="XYZ", units="cm")
    assert path.read_bytes() == bvh_text(SKEL, q, root, 1 / 30, order="XYZ", units="cm").encode("ascii")


# --- round trip through the BVH reader ------------------------------------------


@pytest.mark.parametrize(
    ("order", "units", "scale_to_m"), [("ZXY", "m", 1.0), ("XYZ", "m", 1.0), ("ZXY", "cm", 0.01)]
)
def test_round_trip_reproduces_joint_positions(order, units, scale_to_m):
    rng = np.random.default_rng(7)
    q, root = random_pose(rng, 40, spread=np.pi)
    text = bvh_text(SKEL, q, root, 1 / 60, order=order, units=units)
    clip, rot_back, pos_back = read_back(text, scale_to_m)
    assert clip.motion.shape == (40, 3 + 3 * SKEL.n_joints)
    rot, pos = forward_kinematics(SKEL, q, root)
    np.testing.assert_allclose(pos_back, pos, atol=1e-5)
    assert np.abs(pos_back - pos).max() < 2e-6
    np.testing.assert_allclose(rot_back, rot, atol=1e-6)


def test_round_trip_of_matrices_and_of_a_scaled_skeleton():
    rng = np.random.default_rng(8)
    skel = build_skeleton(BodyDimensions(height=1.93, upper_arm=0.36))
    q = quat_normalize(rng.normal(size=(10, skel.n_joints, 4)))
    root = rng.normal(size=(10, 3))
    text = bvh_text(skel, matrix_from_quat(q), root, 0.01, order="YZX")
    clip = parse_bvh(text, scale_to_m=1.0)
    _, pos_back = bvh_forward_kinematics(clip)
    _, pos = forward_kinematics(skel, q, root)
    np.testing.assert_allclose(pos_back[:, [clip.names.index(n) for n in skel.names]], pos, atol=1e-5)
    # q and -q are the same rotation
    assert bvh_text(skel, -q, root, 0.01, order="YZX") == text


@pytest.mark.parametrize("order", ["ZXY", "XYZ"])
@pytest.mark.parametrize("middle_deg", [90.0, -90.0, 90.0 - 1e-4, -90.0 + 2e-3])
def test_gimbal_poses_round_trip_in_position(order, middle_deg):
    rng = np.random.default_rng(9)
    n_frames = 20
    ang = rng.uniform(-np.pi, np.pi, size=(n_frames, SKEL.n_joints, 3))
    ang[..., 1] = np.radians(middle_deg)  # every joint at (or next to) the pole of the middle axis
    local = matrix_from_euler(ang, order)
    root = rng.normal(size=(n_frames, 3))
    _, _, pos_back = read_back(bvh_text(SKEL, local, root, 1 / 60, order=order))
    _, pos = forward_kinematics(SKEL, local, root)
    np.testing.assert_allclose(pos_back, pos, atol=1e-5)


# --- bad input -----------------------------------------------------------------------


def test_rejects_nan_and_bad_arguments():
    q = np.tile([1.0, 0, 0, 0], (3, SKEL.n_joints, 1))
    root = np.zeros((3, 3))
    bad_q = q.copy()
    bad_q[1, 5, 2] = np.nan
    bad_root = root.copy()
    bad_root[2, 0] = np.inf
    bad_m = matrix_from_quat(q)
    bad_m[0, 0, 0, 0] = np.nan
    for args in ((bad_q, root, 0.01), (q, bad_root, 0.01), (bad_m, root, 0.01)):
        with pytest.raises(ValueError, match="NaN"):
            bvh_text(SKEL, *args)
    with pytest.raises(ValueError, match="shape"):
        bvh_text(SKEL, q[:, :10], root, 0.01)
    with pytest.raises(ValueError, match="shape"):
        bvh_text(SKEL, q, root[:2], 0.01)
    with pytest.raises(ValueError, match="frame"):
        bvh_text(SKEL, q[:0], root[:0], 0.01)
    for ft in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="frame_time_s"):
            bvh_text(SKEL, q, root, ft)
    with pytest.raises(ValueError, match="order"):
        bvh_text(SKEL, q, root, 0.01, order="XYX")
    with pytest.raises(ValueError, match="units"):
        bvh_text(SKEL, q, root, 0.01, units="mm")
