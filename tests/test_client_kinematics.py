"""The client's own FK (clients/python/avatar_client/kinematics.py) against the server's.

The client may not import the server's skeleton code, so the same rules (SPEC 1) are
written twice; here they must agree to rounding on the real 87-joint skeleton, on
seeded random poses, batched, and on the quaternion basics.
"""

from __future__ import annotations

import numpy as np
import pytest
from avatar_client import Rig, forward_kinematics, quat_multiply, quat_rotate

from avatar_server.skeleton import BodyDimensions, build_skeleton
from avatar_server.skeleton import forward_kinematics as server_fk
from avatar_server.transforms import matrix_from_quat
from avatar_server.wire import AvatarInfo


def random_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@pytest.mark.parametrize("height", [1.55, 1.75, 1.95])
def test_world_positions_and_rotations_equal_the_servers_fk(height):
    skel = build_skeleton(BodyDimensions(height=height))
    rig = Rig.from_info(AvatarInfo.from_skeleton(3, "x", skel))
    rng = np.random.default_rng(7)
    q = random_quats(rng, (6, skel.n_joints))
    root = rng.normal(size=(6, 3))
    wq, wp = rig.forward(q, root)
    want_rot, want_pos = server_fk(skel, q, root)
    assert wq.shape == (6, skel.n_joints, 4) and wp.shape == (6, skel.n_joints, 3)
    np.testing.assert_allclose(wp, want_pos, atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(wq), want_rot, atol=1e-12)
    # one frame at a time gives the same as the batch
    for b in range(6):
        np.testing.assert_allclose(rig.forward(q[b], root[b])[1], wp[b], atol=1e-15)


def test_rest_pose_puts_joints_at_their_summed_offsets():
    skel = build_skeleton()
    info = AvatarInfo.from_skeleton(0, "x", skel)
    ident = np.tile([1.0, 0, 0, 0], (skel.n_joints, 1))
    _, p = forward_kinematics(info.parents, info.offsets_m, ident, [0.0, 1.0, 0.0])
    off = np.array(info.offsets_m)
    want = np.zeros((skel.n_joints, 3))
    want[0] = [0.0, 1.0, 0.0]
    for j in range(1, skel.n_joints):
        want[j] = want[info.parents[j]] + off[j]
    np.testing.assert_allclose(p, want, atol=1e-12)
    assert Rig.from_info(info).index("humanoid_root") == 0


def test_quaternion_product_and_rotation_follow_wxyz_and_column_vectors():
    rng = np.random.default_rng(1)
    a, b = random_quats(rng, (50,)), random_quats(rng, (50,))
    np.testing.assert_allclose(matrix_from_quat(quat_multiply(a, b)), matrix_from_quat(a) @ matrix_from_quat(b),
                               atol=1e-12)
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(quat_rotate(a, v), np.einsum("nij,nj->ni", matrix_from_quat(a), v), atol=1e-12)
    np.testing.assert_allclose(quat_rotate(-a, v), quat_rotate(a, v), atol=1e-12)  # q and -q: one rotation
    # 90 degrees about +Y takes +Z (forward) to +X (the figure's left)
    qy = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    np.testing.assert_allclose(quat_rotate(qy, [0, 0, 1]), [1, 0, 0], atol=1e-12)


@pytest.mark.parametrize("parents, offsets, why", [
    ([0, 0], [[0, 0, 0]] * 2, "root"),
    ([-1, 1], [[0, 0, 0]] * 2, "smaller index"),
    ([-1, -1], [[0, 0, 0]] * 2, "smaller index"),
    ([-1, 0], [[0, 0, 0]], r"\(2, 3\)"),
])
def test_a_bad_skeleton_is_refused(parents, offsets, why):
    with pytest.raises(ValueError, match=why):
        Rig(np.array(parents), np.array(offsets, dtype=float))


def test_a_pose_of_the_wrong_size_is_refused():
    rig = Rig(np.array([-1, 0]), np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, 4\)"):
        rig.forward(np.zeros((3, 4)), np.zeros(3))
