"""Sensor input hygiene (avatar_server/solvers/inputs.py) and matrix_from_quat's two forms."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.sensors import SensorFrames
from avatar_server.solvers.inputs import HeldSamples
from avatar_server.transforms import _matrix_from_quat_entries, _matrix_from_quat_products


def frames(rng: np.random.Generator, b: int) -> SensorFrames:
    return SensorFrames(np.zeros(b), rng.normal(size=(b, 4, 3)), rng.normal(size=(b, 4, 4)),
                        rng.random((b, 4)) > 0.2, rng.uniform(0, 1, (b, 2)))


def test_held_samples_hold_each_avatars_own_last_good_sample():
    """A bad sample (flagged invalid, NaN, or a zero quaternion flagged valid) of one avatar
    takes that avatar's own last good sample of the sensor, never a neighbour's; NaN grips
    keep the last grip."""
    rng = np.random.default_rng(1)
    first = frames(rng, 5)
    first.valid[:] = True
    held = HeldSamples()
    held.update(first)
    nxt = frames(rng, 5)
    nxt.valid[:] = True
    nxt.valid[0, 3] = False
    nxt.position_m[1, 2, 0] = np.nan
    nxt.orientation_wxyz[2, 1] = 1e-9
    nxt.grip[4, 0] = np.nan
    got = held.update(nxt)
    bad = [(0, 3), (1, 2), (2, 1)]
    for b in range(5):
        for r in range(4):
            src = first if (b, r) in bad else nxt
            np.testing.assert_array_equal(got.position_m[b, r], src.position_m[b, r])
            np.testing.assert_array_equal(got.orientation_wxyz[b, r], src.orientation_wxyz[b, r])
            assert got.valid[b, r] == ((b, r) not in bad)
    assert got.grip[4, 0] == first.grip[4, 0] and got.grip[3, 0] == nxt.grip[3, 0]


def test_held_samples_need_one_good_sample_of_every_sensor_first():
    rng = np.random.default_rng(3)
    f = frames(rng, 3)
    f.valid[:] = True
    f.valid[2, 1] = False
    with pytest.raises(ValueError, match="avatar 2 .* pelvis sensor has no valid sample yet"):
        HeldSamples().update(f)


def test_matrix_from_quat_from_products_is_its_entrywise_form_bit_for_bit_and_c_ordered():
    for n in (7, 300):  # matrix_from_quat takes the products form for few, the entrywise one for many
        q = np.random.default_rng(2).normal(size=(n, 4, 4))
        q[0, 0] = 0.0
        r = _matrix_from_quat_products(q)
        assert np.array_equal(r, _matrix_from_quat_entries(q)) and r.flags.c_contiguous
