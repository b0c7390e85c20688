"""Shared device code: frame conversion, Euler angles, the magnetic filter (hemisphere flips,
impossible jumps), record -> sample, and that the protocol modules stay pure."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_architecture import violations

from avatar_server.devices import common
from avatar_server.devices.common import (
    DeviceFrame,
    MagneticFilter,
    Record,
    SampleFilter,
    quat_wxyz_from_azelroll_deg,
    transmitter_frame,
)
from avatar_server.errors import UsageError
from avatar_server.sensors import Role, SensorSample
from avatar_server.transforms import (
    matrix_from_euler,
    matrix_from_quat,
    quat_angle,
    quat_from_matrix,
    quat_multiply,
)

PURE_DEVICE_MODULES = ["avatar_server.devices", "avatar_server.devices.common", "avatar_server.devices.fastrak",
                       "avatar_server.devices.flock", "avatar_server.devices.liberty", "avatar_server.devices.hydra"]


@pytest.mark.parametrize("module", PURE_DEVICE_MODULES)
def test_protocol_modules_are_pure(module):
    assert not violations(module)


def test_euler_convention_is_rz_ry_rx_and_round_trips():
    rng = np.random.default_rng(1)
    for az, el, roll in rng.uniform([-180, -89, -180], [180, 89, 180], (200, 3)):
        q = quat_wxyz_from_azelroll_deg(az, el, roll)
        m = matrix_from_euler(np.radians([az, el, roll]), "ZYX")
        np.testing.assert_allclose(matrix_from_quat(np.array(q)), m, atol=1e-12)
        np.testing.assert_allclose(common.azelroll_deg_from_quat_wxyz(q), (az, el, roll), atol=1e-7)
    # first column = (cos az cos el, sin az cos el, -sin el)
    m = matrix_from_quat(np.array(quat_wxyz_from_azelroll_deg(30, 20, 0)))
    a, e = math.radians(30), math.radians(20)
    np.testing.assert_allclose(m[:, 0], [math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), -math.sin(e)])


def test_default_frame_maps_device_axes_to_ours():
    f = transmitter_frame(unit="cm")
    np.testing.assert_allclose(f.position_m((100, 0, 0)), [0, 0, 1])  # forward -> +Z
    np.testing.assert_allclose(f.position_m((0, 100, 0)), [-1, 0, 0])  # right -> -X
    np.testing.assert_allclose(f.position_m((0, 0, 100)), [0, -1, 0])  # down -> -Y
    assert np.linalg.det(common.OURS_FROM_XFWD_YRIGHT_ZDOWN) == pytest.approx(1.0)
    np.testing.assert_allclose(f.orientation_wxyz((1, 0, 0, 0)), [1, 0, 0, 0])
    # azimuth (clockwise seen from above, about device +Z = down) is a turn to the right:
    # about our +Y by minus the angle
    q = f.orientation_wxyz(quat_wxyz_from_azelroll_deg(90, 0, 0))
    np.testing.assert_allclose(matrix_from_quat(q) @ [0, 0, 1], [-1, 0, 0], atol=1e-12)


def test_frame_inverse_round_trips():
    rng = np.random.default_rng(2)
    f = transmitter_frame(origin_m=(0.3, 2.0, -0.5), unit="in", turned_deg=37)
    for _ in range(50):
        p = rng.normal(size=3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(f.position_m(f.native_position(p)), p, atol=1e-12)
        assert quat_angle(f.orientation_wxyz(f.native_orientation(q)), q) < 1e-7
    with pytest.raises(UsageError):
        DeviceFrame(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(UsageError):
        DeviceFrame(unit="furlong")


def test_orientation_is_the_quaternion_product_world_from_device_q_receiver_from_sensor():
    # the frame applies qw * q * qs as one 4x4 matrix: check it against the product itself
    rng = np.random.default_rng(3)
    relabel = matrix_from_quat(np.array([0.5, 0.5, -0.5, 0.5]))
    for turned in (0.0, 37.0, -120.0):
        base = transmitter_frame(turned_deg=turned)
        f = DeviceFrame(base.world_from_device, base.origin_m, relabel, "cm")
        qw = quat_from_matrix(f.world_from_device)
        qs = quat_from_matrix(f.receiver_from_sensor)
        for _ in range(50):
            q = rng.normal(size=4) * rng.uniform(0.5, 2.0)  # not unit: the result is normalised
            want = quat_multiply(quat_multiply(qw, q), qs)
            want = want / np.linalg.norm(want) * (1 if want[0] >= 0 else -1)
            got = f.orientation_wxyz(tuple(q))
            assert isinstance(got, np.ndarray) and got.shape == (4,) and got[0] >= 0
            np.testing.assert_allclose(got, want, atol=1e-12)


def test_record_to_sample():
    r = Record(3, 1.5, np.array([1.0, 2, 3]), np.array([1.0, 0, 0, 0]))
    s = r.to_sample(Role.LEFT_HAND)
    assert s.role == Role.LEFT_HAND and s.sensor_id == 3 and s.t_s == 1.5 and s.valid
    assert common.samples_from_records([r, Record(9, 0.0, r.position_m, r.orientation_wxyz)],
                                       {3: Role.HEAD})[0].role == Role.HEAD


def _walk(n=60, dt=1 / 120):
    t = np.arange(n) * dt
    p = np.stack([0.5 + 0.3 * np.sin(t * 3), 0.2 + 0.1 * t, 0.4 * np.ones(n)], -1)
    return t, p


def test_hemisphere_flip_is_detected_and_corrected():
    t, p = _walk()
    raw = p.copy()
    raw[20:40] *= -1  # crossed the boundary and back
    f = MagneticFilter()
    out = [f.apply(ti, pi) for ti, pi in zip(t, raw, strict=True)]
    np.testing.assert_allclose([o[0] for o in out], p, atol=1e-12)
    assert all(ok for _, ok in out)
    assert f.counters.flips == 2 and f.counters.jumps == 0


def test_hemisphere_side_hint_and_centre():
    centre = np.array([0, 2.2, 0])
    f = MagneticFilter(center_m=centre, side=(0, -1, 0))  # transmitter overhead: sensors below it
    p, ok = f.apply(0.0, centre + [0.1, 1.0, 0.2])  # reported above: mirrored
    np.testing.assert_allclose(p, centre + [-0.1, -1.0, -0.2])
    assert ok and f.counters.flips == 1


def test_a_jump_is_flagged_not_trusted_and_reacquired_when_it_persists():
    t, p = _walk(40)
    raw = p.copy()
    raw[10] += [0.0, 0.6, 0.0]  # one wild sample (60 cm in 8 ms)
    raw[25:] += [0.0, 0.0, 0.8]  # the sensor really is somewhere else from now on
    f = MagneticFilter()
    flags = [f.apply(ti, pi)[1] for ti, pi in zip(t, raw, strict=True)]
    assert flags[10] is False and all(flags[:10]) and all(flags[11:25])
    assert flags[25:27] == [False, False] and all(flags[27:])
    assert f.counters.reacquired == 1


def test_sample_filter_keys_by_sensor():
    sf = SampleFilter()
    q = np.array([1.0, 0, 0, 0])
    a = [SensorSample(Role.HEAD, np.array([0.5, 0.5, 0.5]), q, 0.0, sensor_id=0),
         SensorSample(Role.PELVIS, np.array([-0.5, 0.1, 0.5]), q, 0.0, sensor_id=1),
         SensorSample(Role.HEAD, np.array([-0.5, -0.5, -0.5]), q, 0.01, sensor_id=0),
         SensorSample(Role.PELVIS, np.array([-0.5, 0.1, 0.51]), q, 0.01, sensor_id=1),
         SensorSample(Role.HEAD, np.array([9.0, 9, 9]), q, 0.02, sensor_id=0)]
    out = sf.apply_all(a)
    np.testing.assert_allclose(out[2].position_m, [0.5, 0.5, 0.5])
    np.testing.assert_allclose(out[3].position_m, [-0.5, 0.1, 0.51])
    assert [s.valid for s in out] == [True, True, True, True, False]
    r = Record(1, 0.0, np.array([0.1, 0, 0]), q)
    assert SampleFilter()(r).valid
