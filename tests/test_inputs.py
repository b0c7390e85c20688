"""Sensor input hygiene (avatar_server/solvers/inputs.py) and the segment frames' rotations."""

from __future__ import annotations

import numpy as np

from avatar_server.calibration import _rotations
from avatar_server.sensors import SensorFrames
from avatar_server.solvers.inputs import HeldSamples, _merge_valid, hold_invalid
from avatar_server.transforms import matrix_from_quat


def frames(rng: np.random.Generator, b: int) -> SensorFrames:
    return SensorFrames(np.zeros(b), rng.normal(size=(b, 4, 3)), rng.normal(size=(b, 4, 4)),
                        rng.random((b, 4)) > 0.2, rng.uniform(0, 1, (b, 2)))


def test_held_samples_skip_hold_invalid_only_when_it_would_change_nothing():
    """A tick after the first takes the merge alone unless a merged quaternion is (near)
    zero; both ways it equals hold_invalid of the merge."""
    rng = np.random.default_rng(1)
    first = frames(rng, 5)
    first.valid[:] = True
    for zero in (False, True):
        held = HeldSamples()
        held.update(first)
        nxt = frames(rng, 5)
        nxt.grip[1, 0] = np.nan
        if zero:
            nxt.orientation_wxyz[2, 1] = 1e-9
            nxt.valid[2, 1] = True
        want = hold_invalid(_merge_valid(nxt, held.last))
        got = held.update(nxt)
        for name in ("position_m", "orientation_wxyz", "valid", "grip"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))


def test_segment_rotations_are_matrix_from_quat_bit_for_bit_and_c_ordered():
    for n in (7, 300):  # the gather of few, matrix_from_quat itself for many
        q = np.random.default_rng(2).normal(size=(n, 4, 4))
        q[0, 0] = 0.0
        r = _rotations(q)
        assert np.array_equal(r, matrix_from_quat(q)) and r.flags.c_contiguous
