"""Calibration from the rest pose: synthetic sensors worn on a known skeleton.

The user stands in the H-Anim rest pose facing 30 degrees off +Z, away from the
origin, on a floor that is not at y = 0. Each sensor is strapped to its segment
at an offset and turned by an arbitrary rotation (never aligned with the bone).
Calibration must find mounts that map the sensors back onto the segments' joint
frames, and measure the height.
"""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.calibration import (
    SEGMENT_JOINT,
    TYPICAL_SENSOR_IN_SEGMENT_M,
    Mount,
    calibrate_from_pose,
    segment_frames,
    typical_mounts,
)
from avatar_server.sensors import Role, SensorFrames
from avatar_server.skeleton import BodyDimensions, build_skeleton
from avatar_server.transforms import (
    axis_rotation,
    matrix_from_quat,
    quat_angle,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_multiply,
    quat_normalize,
)

HEADING_RAD = np.radians(30.0)
FLOOR_Y_M = 0.25
STANDING_AT_M = np.array([0.7, 0.0, -1.2])  # horizontal position of the avatar origin

# Sensor placement on each segment (segment frame, metres) and its turn segment_from_sensor.
# The head and hand offsets are near the typical ones (calibration assumes the typical HMD
# rise and hand drop, and the typical pelvis offset), the turns are arbitrary.
PLACEMENT = {
    Role.HEAD: (np.array([0.012, 0.08, 0.115]), quat_normalize(np.array([0.9, 0.2, -0.3, 0.1]))),
    Role.PELVIS: (TYPICAL_SENSOR_IN_SEGMENT_M[Role.PELVIS], quat_normalize(np.array([0.1, 0.3, 0.9, -0.2]))),
    Role.LEFT_HAND: (np.array([0.03, -0.06, 0.01]), quat_normalize(np.array([0.5, -0.5, 0.5, 0.3]))),
    Role.RIGHT_HAND: (np.array([-0.03, -0.06, 0.01]), quat_normalize(np.array([0.2, 0.7, -0.1, 0.6]))),
}


def world_from_avatar(heading_rad: float = HEADING_RAD) -> np.ndarray:
    return axis_rotation("y", heading_rad)


def rest_segments(skel, heading_rad=HEADING_RAD, floor_y_m=FLOOR_Y_M, at=STANDING_AT_M):
    """World joint position (4, 3) and rotation (4, 3, 3) of each role's segment in the rest pose."""
    r = world_from_avatar(heading_rad)
    origin = at + np.array([0.0, floor_y_m, 0.0])
    pos = np.stack([origin + r @ skel.rest_positions_m[skel.index(SEGMENT_JOINT[role])] for role in Role])
    return pos, np.broadcast_to(r, (4, 3, 3))


def sensor_frames(seg_pos, seg_rot, n: int = 50, pos_noise_m: float = 0.0, rot_noise_deg: float = 0.0,
                  seed: int = 0) -> SensorFrames:
    """n samples of the four sensors worn as PLACEMENT says on segments at (seg_pos, seg_rot)."""
    rng = np.random.default_rng(seed)
    pos = np.empty((n, 4, 3))
    quat = np.empty((n, 4, 4))
    for role in Role:
        offset, seg_from_sensor = PLACEMENT[role]
        p = seg_pos[role] + seg_rot[role] @ offset
        q = quat_from_matrix(seg_rot[role] @ matrix_from_quat(seg_from_sensor))
        pos[:, role] = p + rng.normal(scale=pos_noise_m, size=(n, 3))
        turn = quat_from_axis_angle(rng.normal(size=(n, 3)), np.radians(rng.normal(scale=rot_noise_deg, size=n)))
        qs = quat_multiply(turn, q)
        qs[1::2] *= -1.0  # devices flip the sign freely: q and -q are the same orientation
        quat[:, role] = qs
    return SensorFrames(np.arange(n) / 90.0, pos, quat, np.ones((n, 4), dtype=bool))


def angle_deg(rot_a, rot_b) -> np.ndarray:
    return np.degrees(quat_angle(quat_from_matrix(rot_a), quat_from_matrix(rot_b)))


@pytest.fixture(scope="module")
def user():
    return build_skeleton(BodyDimensions(height=1.83))


def test_noisy_calibration_recovers_the_mounts_and_the_height(user):
    seg_pos, seg_rot = rest_segments(user)
    noisy = sensor_frames(seg_pos, seg_rot, n=50, pos_noise_m=0.003, rot_noise_deg=0.5)
    cal = calibrate_from_pose(noisy, floor_y_m=FLOOR_Y_M)
    assert cal.skeleton.dims.height == pytest.approx(user.dims.height, abs=0.03)
    assert np.degrees(cal.heading_rad) == pytest.approx(30.0, abs=1.0)

    # the calibration samples themselves, without their noise, map onto the rest pose
    clean = sensor_frames(seg_pos, seg_rot, n=2)
    rot, pos = segment_frames(clean, cal.mounts)
    for role in (Role.HEAD, Role.LEFT_HAND, Role.RIGHT_HAND):
        assert np.linalg.norm(pos[:, role] - seg_pos[role], axis=-1).max() < 0.01, role.name
    for role in Role:
        assert angle_deg(rot[:, role], seg_rot[role]).max() < 1.0, role.name
    # the noisy samples do too, on average
    rot, pos = segment_frames(noisy, cal.mounts)
    for role in (Role.HEAD, Role.LEFT_HAND, Role.RIGHT_HAND):
        assert np.linalg.norm(pos[:, role] - seg_pos[role], axis=-1).mean() < 0.01, role.name
        assert angle_deg(rot[:, role], seg_rot[role]).mean() < 1.0, role.name


def test_calibrated_mounts_equal_the_true_ones(user):
    seg_pos, seg_rot = rest_segments(user)
    cal = calibrate_from_pose(sensor_frames(seg_pos, seg_rot, n=5), floor_y_m=FLOOR_Y_M)
    for role in Role:
        offset, seg_from_sensor = PLACEMENT[role]
        sensor_from_segment = matrix_from_quat(seg_from_sensor).T
        got = matrix_from_quat(cal.mounts[role].sensor_from_segment_wxyz)
        assert angle_deg(got, sensor_from_segment) < 1e-6, role.name
        np.testing.assert_allclose(cal.mounts[role].segment_in_sensor_m, -sensor_from_segment @ offset,
                                   atol=1e-3, err_msg=role.name)


def test_noise_free_calibration_is_exact_to_a_millimetre(user):
    # catches biases the noise tolerance would hide (e.g. the rest arm is not quite vertical)
    seg_pos, seg_rot = rest_segments(user)
    cal = calibrate_from_pose(sensor_frames(seg_pos, seg_rot, n=1), floor_y_m=FLOOR_Y_M)
    rot, pos = segment_frames(sensor_frames(seg_pos, seg_rot, n=1), cal.mounts)
    assert cal.skeleton.dims.height == pytest.approx(user.dims.height, abs=1e-3)
    for role in Role:
        assert np.linalg.norm(pos[0, role] - seg_pos[role]) < 1e-3, role.name
    arm = cal.skeleton.dims.upper_arm + cal.skeleton.dims.forearm
    assert arm == pytest.approx(user.dims.upper_arm + user.dims.forearm, abs=2e-3)


def test_the_mounts_move_with_the_body(user):
    """After calibration the body turns and walks: the segments follow their sensors."""
    seg_pos, seg_rot = rest_segments(user)
    cal = calibrate_from_pose(sensor_frames(seg_pos, seg_rot, n=5), floor_y_m=FLOOR_Y_M)
    turn = axis_rotation("y", np.radians(-75.0)) @ axis_rotation("x", np.radians(10.0))
    shift = np.array([1.5, 0.02, 0.4])
    moved_pos = np.einsum("ij,rj->ri", turn, seg_pos) + shift
    moved_rot = turn @ seg_rot
    rot, pos = segment_frames(sensor_frames(moved_pos, moved_rot, n=1), cal.mounts)
    for role in (Role.HEAD, Role.LEFT_HAND, Role.RIGHT_HAND):
        assert np.linalg.norm(pos[0, role] - moved_pos[role]) < 0.01, role.name
    for role in Role:
        assert angle_deg(rot[0, role], moved_rot[role]) < 1e-6, role.name


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, -120.0, 180.0])
def test_heading_is_measured_from_the_hands(user, heading_deg):
    seg_pos, seg_rot = rest_segments(user, heading_rad=np.radians(heading_deg), floor_y_m=0.0)
    cal = calibrate_from_pose(sensor_frames(seg_pos, seg_rot, n=3))
    diff = (np.degrees(cal.heading_rad) - heading_deg + 180.0) % 360.0 - 180.0
    assert abs(diff) < 0.5


@pytest.mark.parametrize("height_m", [1.55, 1.70, 1.95])
def test_height_is_measured_for_other_users(height_m):
    skel = build_skeleton(BodyDimensions(height=height_m))
    seg_pos, seg_rot = rest_segments(skel)
    cal = calibrate_from_pose(sensor_frames(seg_pos, seg_rot, n=20, pos_noise_m=0.002, seed=3),
                              floor_y_m=FLOOR_Y_M)
    assert cal.skeleton.dims.height == pytest.approx(skel.dims.height, abs=0.03)


@pytest.mark.parametrize(
    "known", [{"thigh": 0.50, "shank": 0.48}, {"pelvis_to_neck": 0.52}, {"neck": 0.15}], ids=str
)
def test_known_lengths_still_put_the_head_where_its_sensor_is(known):
    """Given lengths do not scale with the height, so the measured height must be solved for."""
    true = build_skeleton(BodyDimensions(height=1.85, **known))
    seg_pos, seg_rot = rest_segments(true)
    cal = calibrate_from_pose(sensor_frames(seg_pos, seg_rot, n=1), BodyDimensions(**known), FLOOR_Y_M)
    _, pos = segment_frames(sensor_frames(seg_pos, seg_rot, n=1), cal.mounts)
    assert np.linalg.norm(pos[0, Role.HEAD] - seg_pos[Role.HEAD]) < 0.01
    assert cal.skeleton.dims.height == pytest.approx(true.dims.height, abs=0.01)
    for name, value in known.items():
        assert getattr(cal.skeleton.dims, name) == pytest.approx(value, abs=1e-3)


def test_given_height_and_arms_are_kept(user):
    seg_pos, seg_rot = rest_segments(user)
    dims = BodyDimensions(height=1.70, upper_arm=0.31, forearm=0.27)
    cal = calibrate_from_pose(sensor_frames(seg_pos, seg_rot, n=3), dims, FLOOR_Y_M)
    assert cal.skeleton.dims.height == pytest.approx(1.70, abs=1e-3)
    assert cal.skeleton.dims.upper_arm == pytest.approx(0.31, abs=1e-6)
    assert cal.skeleton.dims.forearm == pytest.approx(0.27, abs=1e-6)


def test_invalid_samples_raise_valueerror(user):
    seg_pos, seg_rot = rest_segments(user)
    frames = sensor_frames(seg_pos, seg_rot, n=10)
    frames.valid[4, Role.LEFT_HAND] = False
    with pytest.raises(ValueError, match="valid samples of all four sensors"):
        calibrate_from_pose(frames)
    empty = frames.frame(slice(0, 0))
    with pytest.raises(ValueError, match="valid samples"):
        calibrate_from_pose(empty)


# --- mounts ------------------------------------------------------------------------------------------


def test_segment_frames_with_identity_mounts_are_the_sensor_frames():
    rng = np.random.default_rng(4)
    n = 6
    q = quat_normalize(rng.normal(size=(n, 4, 4)))
    frames = SensorFrames(np.arange(n) * 0.01, rng.normal(size=(n, 4, 3)), q, np.ones((n, 4), bool))
    rot, pos = segment_frames(frames, {r: Mount.identity() for r in Role})
    assert rot.shape == (n, 4, 3, 3) and pos.shape == (n, 4, 3)
    np.testing.assert_allclose(rot, matrix_from_quat(q), atol=1e-12)
    np.testing.assert_allclose(pos, frames.position_m, atol=0)


def test_typical_mounts_put_the_segment_joint_at_minus_the_sensor_offset():
    mounts = typical_mounts()
    for role in Role:
        np.testing.assert_allclose(mounts[role].segment_in_sensor_m, -TYPICAL_SENSOR_IN_SEGMENT_M[role])
        np.testing.assert_allclose(mounts[role].sensor_from_segment_wxyz, [1.0, 0, 0, 0])


def test_mount_dict_round_trip_and_rejection():
    m = Mount(np.array([0.01, -0.02, 0.03]), quat_normalize(np.array([0.3, -0.1, 0.8, 0.2])))
    back = Mount.from_dict(m.to_dict())
    np.testing.assert_allclose(back.segment_in_sensor_m, m.segment_in_sensor_m)
    np.testing.assert_allclose(back.sensor_from_segment_wxyz, m.sensor_from_segment_wxyz)
    for bad in (
        {"segment_in_sensor_m": [0, 0], "sensor_from_segment_wxyz": [1, 0, 0, 0]},
        {"segment_in_sensor_m": [0, 0, 0], "sensor_from_segment_wxyz": [1, 0, 0, float("nan")]},
    ):
        with pytest.raises(ValueError, match="mount"):
            Mount.from_dict(bad)
