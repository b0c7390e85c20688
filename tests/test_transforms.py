"""Rotation math: quaternions (w, x, y, z), matrices, Euler angles, and their singular cases.

Seeded random loops and hypothesis cover the general case; a grid of singular
inputs (half turns, parallel and opposite vectors, the gimbal pole, zeros) covers
the edges. Two quaternions are compared with :func:`assert_quat_close`, which
accepts q or -q (the same rotation).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.transforms import (
    axis_rotation,
    euler_from_matrix,
    frame_from_axes,
    matrix_from_euler,
    matrix_from_quat,
    matrix_from_rotvec,
    normalize,
    orthonormalize,
    quat_angle,
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_identity,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_slerp,
    rotation_between,
    rotvec_from_matrix,
    rotvec_from_quat,
    swing_twist,
    yaw_of,
)

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]
X, Y, Z = np.eye(3)


def assert_quat_close(a, b, atol: float = 1e-9) -> None:
    """a and b (..., 4) are the same rotations: each pair equal up to sign (q and -q)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    d = np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))
    assert np.all(d <= atol), f"quaternions differ (up to sign) by {d.max():.3g} > {atol}"


def assert_rotation(m, atol: float = 1e-9) -> None:
    """m (..., 3, 3) are proper rotations: orthonormal with determinant +1."""
    m = np.asarray(m, dtype=float)
    eye = np.broadcast_to(np.eye(3), m.shape)
    np.testing.assert_allclose(np.swapaxes(m, -1, -2) @ m, eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=atol)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    return quat_normalize(rng.normal(size=(n, 4)))


unit_quats = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 1e-3)
    .map(lambda q: q / np.linalg.norm(q))
)
vectors = (
    st.tuples(*[st.floats(-10.0, 10.0, allow_nan=False)] * 3)
    .map(np.array)
    .filter(lambda v: np.linalg.norm(v) > 1e-3)
)


def test_quat_equality_helper_accepts_either_sign_and_nothing_else():
    q = np.array([0.5, 0.5, -0.5, 0.5])
    assert_quat_close(q, -q)
    with pytest.raises(AssertionError):
        assert_quat_close(q, q * np.array([1, 1, 1, -1]))


# --- quaternions <-> matrices ---------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(unit_quats)
def test_quat_matrix_round_trip(q):
    m = matrix_from_quat(q)
    assert_rotation(m)
    back = quat_from_matrix(m)
    assert back[0] >= 0.0
    assert_quat_close(back, q, atol=1e-9)
    np.testing.assert_allclose(matrix_from_quat(back), m, atol=1e-12)


def test_quat_matrix_round_trip_batched():
    rng = np.random.default_rng(0)
    q = random_quats(rng, 2000).reshape(20, 100, 4)
    m = matrix_from_quat(q)
    assert m.shape == (20, 100, 3, 3)
    assert_rotation(m)
    assert_quat_close(quat_from_matrix(m), q, atol=1e-9)


def test_matrix_from_quat_matches_axis_rotations():
    for axis, v in (("x", X), ("y", Y), ("z", Z)):
        for angle in (-2.0, 0.3, np.pi / 2, np.pi):
            np.testing.assert_allclose(
                matrix_from_quat(quat_from_axis_angle(v, angle)), axis_rotation(axis, angle), atol=1e-12
            )


def test_rotations_are_right_handed_and_act_on_column_vectors():
    # 90 deg about +Z takes +X to +Y; about +Y takes +Z to +X; about +X takes +Y to +Z
    np.testing.assert_allclose(axis_rotation("z", np.pi / 2) @ X, Y, atol=1e-15)
    np.testing.assert_allclose(axis_rotation("y", np.pi / 2) @ Z, X, atol=1e-15)
    np.testing.assert_allclose(axis_rotation("x", np.pi / 2) @ Y, Z, atol=1e-15)
    q = quat_from_axis_angle(Z, np.pi / 2)
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-15)  # (w, x, y, z)
    np.testing.assert_allclose(quat_rotate(q, X), Y, atol=1e-15)


def test_axis_rotation_rejects_an_unknown_axis():
    with pytest.raises(ValueError, match="axis"):
        axis_rotation("w", 0.1)


# --- Hamilton product ------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(unit_quats, unit_quats)
def test_hamilton_product_matches_matrix_product_order(a, b):
    # a * b rotates by b first, then by a: the same as R(a) @ R(b) on column vectors
    np.testing.assert_allclose(
        matrix_from_quat(quat_multiply(a, b)), matrix_from_quat(a) @ matrix_from_quat(b), atol=1e-12
    )


def test_hamilton_units():
    one, i, j, k = np.eye(4)
    np.testing.assert_array_equal(quat_multiply(i, j), k)
    np.testing.assert_array_equal(quat_multiply(j, k), i)
    np.testing.assert_array_equal(quat_multiply(k, i), j)
    np.testing.assert_array_equal(quat_multiply(j, i), -k)
    for u in (i, j, k):
        np.testing.assert_array_equal(quat_multiply(u, u), -one)


def test_conjugate_inverts_and_identity_is_neutral():
    rng = np.random.default_rng(1)
    q = random_quats(rng, 500)
    assert_quat_close(quat_multiply(q, quat_conjugate(q)), quat_identity((500,)), atol=1e-12)
    assert_quat_close(quat_multiply(quat_identity(), q), q, atol=1e-15)
    assert quat_identity((2, 3)).shape == (2, 3, 4)


def test_quat_multiply_broadcasts():
    rng = np.random.default_rng(2)
    a = random_quats(rng, 7)
    b = random_quats(rng, 1)[0]
    out = quat_multiply(a, b)
    assert out.shape == (7, 4)
    np.testing.assert_allclose(out[3], quat_multiply(a[3], b), atol=1e-15)


# --- rotating vectors --------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(unit_quats, vectors)
def test_quat_rotate_matches_the_matrix_and_the_sandwich_product(q, v):
    expected = matrix_from_quat(q) @ v
    np.testing.assert_allclose(quat_rotate(q, v), expected, atol=1e-12)
    pure = np.concatenate([[0.0], v])
    sandwich = quat_multiply(quat_multiply(q, pure), quat_conjugate(q))
    np.testing.assert_allclose(sandwich[1:], expected, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(quat_rotate(q, v)), np.linalg.norm(v), rtol=1e-12)


def test_quat_rotate_batched():
    rng = np.random.default_rng(3)
    q = random_quats(rng, 60).reshape(3, 20, 4)
    v = rng.normal(size=(3, 20, 3))
    out = quat_rotate(q, v)
    assert out.shape == (3, 20, 3)
    np.testing.assert_allclose(out[1, 4], matrix_from_quat(q[1, 4]) @ v[1, 4], atol=1e-12)


# --- slerp -------------------------------------------------------------------------------------


def test_slerp_endpoints_and_midpoint():
    rng = np.random.default_rng(4)
    a = random_quats(rng, 300)
    b = random_quats(rng, 300)
    assert_quat_close(quat_slerp(a, b, 0.0), a, atol=1e-9)
    assert_quat_close(quat_slerp(a, b, 1.0), b, atol=1e-9)
    mid = quat_slerp(a, b, 0.5)
    total = quat_angle(a, b)
    np.testing.assert_allclose(quat_angle(a, mid), total / 2, atol=1e-9)
    np.testing.assert_allclose(quat_angle(mid, b), total / 2, atol=1e-9)
    # the shorter arc: never more than a half turn away from either end
    assert np.all(total <= np.pi + 1e-12)


def test_slerp_is_constant_speed_about_one_axis():
    a = quat_from_axis_angle(Y, 0.2)
    b = quat_from_axis_angle(Y, 1.4)
    t = np.linspace(0, 1, 7)
    out = quat_slerp(np.broadcast_to(a, (7, 4)), np.broadcast_to(b, (7, 4)), t)
    assert_quat_close(out, quat_from_axis_angle(np.broadcast_to(Y, (7, 3)), 0.2 + 1.2 * t), atol=1e-12)


def test_slerp_takes_the_short_way_when_signs_differ():
    a = quat_from_axis_angle(X, 0.3)
    b = -quat_from_axis_angle(X, 0.7)  # the same rotation as +q
    assert_quat_close(quat_slerp(a, b, 0.5), quat_from_axis_angle(X, 0.5), atol=1e-12)


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ([1, 0, 0, 0], [1, 0, 0, 0]),  # identical
        ([1, 0, 0, 0], [-1, 0, 0, 0]),  # q and -q
        ([1, 0, 0, 0], [1, 1e-9, 0, 0]),  # almost identical
        ([1, 0, 0, 0], [0, 1, 0, 0]),  # a half turn apart
        ([0, 0, 0, 0], [0, 0, 1, 0]),  # zero quaternion
    ],
)
def test_slerp_singular_cases_are_finite_unit_quaternions(a, b):
    for t in (0.0, 0.25, 0.5, 1.0):
        out = quat_slerp(np.array(a, float), np.array(b, float), t)
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(np.linalg.norm(out), 1.0, atol=1e-12)


# --- rotation_between --------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(vectors, vectors)
def test_rotation_between_takes_a_to_b_by_the_smallest_angle(a, b):
    r = rotation_between(a, b)
    assert_rotation(r)
    np.testing.assert_allclose(r @ normalize(a), normalize(b), atol=1e-9)
    angle = np.linalg.norm(rotvec_from_matrix(r))
    expected = np.arccos(np.clip(np.dot(normalize(a), normalize(b)), -1, 1))
    np.testing.assert_allclose(angle, expected, atol=1e-6)


SINGULAR_DIRECTIONS = [X, Y, Z, -X, -Y, -Z, normalize(np.array([1.0, 1.0, 1.0])),
                       normalize(np.array([1.0, 1e-8, 0.0])), normalize(np.array([0.0, -1.0, 1e-10]))]


@pytest.mark.parametrize("a", SINGULAR_DIRECTIONS, ids=lambda v: np.array2string(v, precision=2))
def test_rotation_between_parallel_and_antiparallel(a):
    for scale_b in (1.0, 3.0):
        same = rotation_between(a, scale_b * a)
        assert np.all(np.isfinite(same))
        np.testing.assert_allclose(same, np.eye(3), atol=1e-9)
        opposite = rotation_between(a, -scale_b * a)
        assert np.all(np.isfinite(opposite))
        assert_rotation(opposite)
        np.testing.assert_allclose(opposite @ a, -a, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(rotvec_from_matrix(opposite)), np.pi, atol=1e-6)


def test_rotation_between_batched_with_mixed_singular_rows():
    a = np.array([X, X, Y, Z, [0.0, 0.0, 0.0]])
    b = np.array([X, -X, Z, -Z, Y])
    r = rotation_between(a, b)
    assert r.shape == (5, 3, 3)
    assert np.all(np.isfinite(r))
    assert_rotation(r)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r[:4], a[:4]), b[:4], atol=1e-9)


def test_rotation_between_zero_vectors_is_identity_not_nan():
    zero = np.zeros(3)
    for a, b in ((zero, X), (Y, zero), (zero, zero)):
        r = rotation_between(a, b)
        assert np.all(np.isfinite(r))
        np.testing.assert_allclose(r, np.eye(3), atol=1e-12)


# --- Euler angles, every Tait-Bryan order -----------------------------------------------------------


@pytest.mark.parametrize("order", ORDERS)
def test_matrix_from_euler_composes_in_channel_order(order):
    rng = np.random.default_rng(5)
    ang = rng.uniform(-np.pi, np.pi, size=(50, 3))
    expected = (
        axis_rotation(order[0].lower(), ang[:, 0])
        @ axis_rotation(order[1].lower(), ang[:, 1])
        @ axis_rotation(order[2].lower(), ang[:, 2])
    )
    np.testing.assert_allclose(matrix_from_euler(ang, order), expected, atol=1e-15)
    np.testing.assert_allclose(matrix_from_euler(ang, order.lower()), expected, atol=1e-15)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip_of_random_rotations(order):
    rng = np.random.default_rng(6)
    m = matrix_from_quat(random_quats(rng, 5000))
    ang = euler_from_matrix(m, order)
    assert ang.shape == (5000, 3)
    assert np.all(np.abs(ang[:, 1]) <= np.pi / 2) and np.all(np.abs(ang) <= np.pi)
    np.testing.assert_allclose(matrix_from_euler(ang, order), m, atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_recovers_the_angles_away_from_the_pole(order):
    rng = np.random.default_rng(7)
    ang = rng.uniform(-np.pi, np.pi, size=(1000, 3))
    ang[:, 1] = rng.uniform(-1.5, 1.5, size=1000)
    np.testing.assert_allclose(euler_from_matrix(matrix_from_euler(ang, order), order), ang, atol=1e-9)


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("away_rad", [0.0, 1e-15, 1e-12, 1e-9, 1e-7, 1e-5, 3.5e-5, 4.5e-5, 1e-4, 1e-3])
@pytest.mark.parametrize("pole", [1.0, -1.0])
def test_euler_is_exact_at_and_near_gimbal(order, away_rad, pole):
    # the old threshold (|sin b| > 1 - 1e-9) took the gimbal branch up to 4.5e-5 rad
    # from the pole and lost rotation there; no distance from the pole may lose any
    rng = np.random.default_rng(8)
    ang = rng.uniform(-np.pi, np.pi, size=(300, 3))
    ang[:, 1] = pole * (np.pi / 2 - away_rad)
    m = matrix_from_euler(ang, order)
    back = euler_from_matrix(m, order)
    assert np.all(np.isfinite(back))
    assert np.all(np.abs(back[:, 1]) <= np.pi / 2)
    np.testing.assert_allclose(matrix_from_euler(back, order), m, atol=1e-12)
    np.testing.assert_allclose(back[:, 1], ang[:, 1], atol=1e-7)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_exactly_at_the_pole_puts_the_rotation_in_the_third_angle(order):
    for b in (np.pi / 2, -np.pi / 2):
        m = matrix_from_euler(np.array([0.7, b, -0.4]), order)
        a_, b_, c_ = euler_from_matrix(m, order)
        assert a_ == 0.0
        np.testing.assert_allclose(b_, b, atol=1e-7)
        np.testing.assert_allclose(matrix_from_euler(np.array([a_, b_, c_]), order), m, atol=1e-12)


def test_euler_joint_position_near_the_pole_is_exact():
    # the reviewer's case: a 0.5 m bone behind a joint at 89.998 deg
    bone = np.array([0.0, 0.0, 0.5])
    for order in ORDERS:
        ang = np.array([0.9, np.radians(89.998), -2.1])
        m = matrix_from_euler(ang, order)
        back = matrix_from_euler(euler_from_matrix(m, order), order)
        assert np.linalg.norm(back @ bone - m @ bone) < 1e-12


def test_euler_identity_and_half_turns_grid():
    for order in ORDERS:
        for axis, angle in itertools.product("xyz", (0.0, np.pi / 2, -np.pi / 2, np.pi)):
            m = axis_rotation(axis, angle)
            np.testing.assert_allclose(matrix_from_euler(euler_from_matrix(m, order), order), m, atol=1e-12)


def test_euler_rejects_orders_that_are_not_tait_bryan():
    for bad in ("ZXZ", "XX", "ABC", "XYZW", ""):
        with pytest.raises(ValueError, match="Tait-Bryan"):
            euler_from_matrix(np.eye(3), bad)


def test_euler_keeps_batch_shapes():
    rng = np.random.default_rng(9)
    m = matrix_from_quat(random_quats(rng, 24)).reshape(2, 3, 4, 3, 3)
    assert euler_from_matrix(m, "ZXY").shape == (2, 3, 4, 3)


# --- rotation vectors -------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 0.5, np.pi / 2, np.pi - 1e-6, np.pi])
def test_rotvec_round_trip_including_zero_and_half_turn(angle):
    rng = np.random.default_rng(10)
    axis = normalize(rng.normal(size=(50, 3)))
    r = axis * angle
    m = matrix_from_rotvec(r)
    assert_rotation(m)
    back = rotvec_from_matrix(m)
    assert np.all(np.isfinite(back))
    np.testing.assert_allclose(matrix_from_rotvec(back), m, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), angle, atol=1e-7)
    assert_quat_close(quat_from_matrix(matrix_from_rotvec(rotvec_from_quat(quat_from_matrix(m)))),
                      quat_from_matrix(m), atol=1e-9)


# --- swing / twist, yaw, frames ------------------------------------------------------------------


@pytest.mark.parametrize("axis", [Y, X, normalize(np.array([0.3, -1.0, 0.2]))], ids=["y", "x", "oblique"])
def test_swing_twist_recomposes_and_the_swing_has_no_twist(axis):
    rng = np.random.default_rng(11)
    r = matrix_from_quat(random_quats(rng, 1000))
    swing, twist = swing_twist(r, axis)
    assert np.all((twist > -np.pi - 1e-12) & (twist <= np.pi + 1e-12))
    np.testing.assert_allclose(swing @ matrix_from_rotvec(axis * twist[:, None]), r, atol=1e-12)
    assert_rotation(swing)
    # the swing turns about an axis perpendicular to the twist axis
    np.testing.assert_allclose(rotvec_from_matrix(swing) @ axis, 0.0, atol=1e-9)


def test_swing_twist_of_a_pure_twist_and_a_pure_swing():
    swing, twist = swing_twist(axis_rotation("y", 0.8), Y)
    np.testing.assert_allclose(twist, 0.8, atol=1e-12)
    np.testing.assert_allclose(swing, np.eye(3), atol=1e-12)
    swing, twist = swing_twist(axis_rotation("x", 0.8), Y)
    np.testing.assert_allclose(twist, 0.0, atol=1e-12)
    np.testing.assert_allclose(swing, axis_rotation("x", 0.8), atol=1e-12)
    # a half-turn swing (w = 0, no component along the axis) is finite
    swing, twist = swing_twist(axis_rotation("x", np.pi), Y)
    assert np.isfinite(twist) and np.all(np.isfinite(swing))
    np.testing.assert_allclose(swing @ matrix_from_rotvec(Y * twist), axis_rotation("x", np.pi), atol=1e-12)


def test_yaw_of_is_the_heading_of_the_forward_axis():
    for heading in (0.0, 0.5, -2.0, np.pi / 2, 3.0):
        np.testing.assert_allclose(yaw_of(axis_rotation("y", heading)), heading, atol=1e-12)
        for pitch in (-1.2, 0.4):
            r = axis_rotation("y", heading) @ axis_rotation("x", pitch)  # nodding leaves the heading
            np.testing.assert_allclose(yaw_of(r), heading, atol=1e-12)
    # facing +X (the figure's left when at rest) is +90 degrees
    np.testing.assert_allclose(yaw_of(rotation_between(Z, X)), np.pi / 2, atol=1e-12)
    rng = np.random.default_rng(12)
    assert yaw_of(matrix_from_quat(random_quats(rng, 10)).reshape(2, 5, 3, 3)).shape == (2, 5)


@settings(max_examples=200, deadline=None)
@given(vectors, vectors)
def test_frame_from_axes_is_a_proper_rotation(x_hint, y):
    n = np.linalg.norm(np.cross(normalize(x_hint), normalize(y)))
    if n < 1e-3:
        return  # a hint (anti)parallel to y leaves x undetermined; see the singular test
    m = frame_from_axes(x_hint, y)
    assert_rotation(m, atol=1e-9)
    np.testing.assert_allclose(m[:, 1], normalize(y), atol=1e-12)
    assert np.dot(m[:, 0], x_hint) > 0  # x keeps the hint's side
    np.testing.assert_allclose(m[:, 2], np.cross(m[:, 0], m[:, 1]), atol=1e-12)


def test_frame_from_axes_with_a_parallel_hint_or_zeros_gives_no_nan():
    for x_hint, y in ((Y, Y), (-2 * Y, Y), (np.zeros(3), Y), (X, np.zeros(3))):
        assert np.all(np.isfinite(frame_from_axes(x_hint, y)))


def test_orthonormalize_returns_the_nearest_proper_rotation():
    rng = np.random.default_rng(13)
    r = matrix_from_quat(random_quats(rng, 100))
    noisy = r + rng.normal(scale=1e-3, size=r.shape)
    out = orthonormalize(noisy)
    assert_rotation(out, atol=1e-12)
    assert np.abs(out - r).max() < 1e-2
    np.testing.assert_allclose(orthonormalize(r), r, atol=1e-12)
    # a reflection is turned into a proper rotation, not kept
    assert_rotation(orthonormalize(np.diag([1.0, 1.0, -1.0])[None]))


# --- zero vectors and quaternions -------------------------------------------------------------------


def test_zero_inputs_give_no_nan():
    zero_q = np.zeros(4)
    zero_v = np.zeros(3)
    np.testing.assert_array_equal(quat_normalize(zero_q), [1.0, 0, 0, 0])
    np.testing.assert_array_equal(quat_normalize(np.zeros((3, 4)))[:, 0], 1.0)
    np.testing.assert_allclose(matrix_from_quat(zero_q), np.eye(3))
    np.testing.assert_array_equal(normalize(zero_v), zero_v)
    outputs = [
        quat_rotate(zero_q, X),
        quat_angle(zero_q, zero_q),
        quat_from_axis_angle(zero_v, 1.0),
        matrix_from_rotvec(zero_v),
        rotvec_from_quat(zero_q),
        rotvec_from_matrix(np.eye(3)),
        quat_from_matrix(np.eye(3)),
        quat_from_matrix(np.zeros((3, 3))),
        swing_twist(np.eye(3), Y)[0],
        swing_twist(np.eye(3), zero_v)[0],
        yaw_of(np.eye(3)),
        euler_from_matrix(np.eye(3), "ZXY"),
    ]
    for out in outputs:
        assert np.all(np.isfinite(out))
    np.testing.assert_allclose(quat_rotate(zero_q, X), X)
    np.testing.assert_allclose(matrix_from_rotvec(zero_v), np.eye(3))
    np.testing.assert_allclose(rotvec_from_quat(zero_q), zero_v)


def test_quat_angle_treats_q_and_minus_q_as_equal():
    rng = np.random.default_rng(14)
    q = random_quats(rng, 200)
    np.testing.assert_allclose(quat_angle(q, -q), 0.0, atol=1e-6)
    r = quat_from_axis_angle(normalize(rng.normal(size=(200, 3))), 0.7)
    np.testing.assert_allclose(quat_angle(q, quat_multiply(q, r)), 0.7, atol=1e-9)


@pytest.mark.parametrize("n", [1, 7, 400])
def test_small_and_large_batches_take_the_same_products(n):
    """cross and quat_multiply gather operands differently below and above a size
    threshold; both ways agree with the definitions."""
    from avatar_server.transforms import cross, quat_multiply

    rng = np.random.default_rng(n)
    a, b = rng.normal(size=(2, n, 3))
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), atol=1e-12)
    p, q = rng.normal(size=(2, n, 4))
    pw, pv, qw, qv = p[:, 0], p[:, 1:], q[:, 0], q[:, 1:]
    expected = np.concatenate([(pw * qw - np.sum(pv * qv, axis=1))[:, None],
                               pw[:, None] * qv + qw[:, None] * pv + np.cross(pv, qv)], axis=1)
    np.testing.assert_allclose(quat_multiply(p, q), expected, atol=1e-12)


def test_quat_from_matrix_of_many_rotations_in_chunks_equals_each_alone():
    # more rotations than one pass takes (a crowd's joints), with every one of the four
    # largest-component cases and a NaN among them
    rng = np.random.default_rng(7)
    n = 3 * 8192 + 5
    m = matrix_from_quat(quat_normalize(rng.normal(size=(n, 4))))
    m[100] = np.nan
    many = quat_from_matrix(m)
    alone = np.concatenate([quat_from_matrix(m[i:i + 1000]) for i in range(0, n, 1000)])
    assert many.shape == (n, 4)
    np.testing.assert_array_equal(many, alone)
    assert np.isnan(many[100]).all() and np.isfinite(np.delete(many, 100, axis=0)).all()
