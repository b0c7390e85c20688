"""The lattice, its error bound, and the bit packers (avatar_server.wire.quantize)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.wire.codec import _delta_blob_fast, delta_changes, pack_delta_blob, pack_key_blob
from avatar_server.wire.quantize import (
    BitReader,
    BitWriter,
    Quantization,
    lattice_point,
    pack_fields,
    quat_from_lattice,
    quat_from_point,
    signed_width,
)


def _angle(a, b) -> float:
    return 2 * math.acos(min(1.0, abs(float(np.dot(a, b)))))


def _random_quats(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_lattice_error_stays_under_the_documented_bound_for_random_and_special_rotations():
    q_ = Quantization()
    special = [(1, 0, 0, 0), (0, 1, 0, 0), (0.5, 0.5, 0.5, 0.5), (0.5, -0.5, 0.5, -0.5),
               (math.sqrt(0.5), math.sqrt(0.5), 0, 0), (-1, 0, 0, 0)]
    qs = np.vstack([_random_quats(20000, 1), np.array(special, dtype=float)])
    worst = 0.0
    for q in qs:
        p = lattice_point(tuple(q), q_)
        worst = max(worst, _angle(q, quat_from_point(p, q_)))
    assert worst <= q_.max_rotation_error_rad
    assert worst > 0.2 * q_.max_rotation_error_rad  # the bound is not absurdly loose


def test_identity_is_exact_and_hysteresis_keeps_a_valid_index():
    q_ = Quantization()
    assert lattice_point((1.0, 0.0, 0.0, 0.0), q_) == (0, 0, 0, 0)
    assert quat_from_point((0, 0, 0, 0), q_) == (1.0, 0.0, 0.0, 0.0)
    q = (0.6, 0.64, 0.3, 0.374)  # x is largest, but w is still >= 1/2
    q = tuple(np.array(q) / np.linalg.norm(q))
    assert lattice_point(q, q_)[0] == 1
    kept = lattice_point(q, q_, prev_index=0)
    assert kept[0] == 0 and _angle(q, quat_from_point(kept, q_)) <= q_.max_rotation_error_rad


def test_scalar_and_vectorized_decoding_agree():
    q_ = Quantization()
    pts = np.array([lattice_point(tuple(q), q_) for q in _random_quats(500, 2)])
    vec = quat_from_lattice(pts, q_)
    for p, v in zip(pts.tolist(), vec, strict=True):
        assert np.allclose(quat_from_point(tuple(p), q_), v, atol=1e-15)


@given(st.lists(st.tuples(st.integers(0, 2**40), st.integers(1, 48)), max_size=60))
def test_bit_writer_reader_and_vectorized_packer_agree(fields):
    bw = BitWriter()
    for v, w in fields:
        bw.write(v, w)
    data = bw.getvalue()
    assert len(data) == (sum(w for _, w in fields) + 7) // 8
    if fields:
        assert pack_fields(np.array([v for v, _ in fields]), np.array([w for _, w in fields])) == data
    br = BitReader(data, "test")
    for v, w in fields:
        assert br.read(w) == v & ((1 << w) - 1)


@given(st.lists(st.integers(-(2**20), 2**20), min_size=1, max_size=3))
def test_signed_width_is_the_fewest_bits(values):
    w = signed_width(*values)
    assert all(-(1 << (w - 1)) <= v < (1 << (w - 1)) for v in values)
    assert w == 1 or not all(-(1 << (w - 2)) <= v < (1 << (w - 2)) for v in values)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 120), st.integers(0, 2**32 - 1), st.floats(0, 1), st.integers(0, 14))
def test_fast_delta_blob_equals_the_reference_packer(n, seed, p_change, log_step):
    q_ = Quantization()
    rng = np.random.default_rng(seed)
    base = np.column_stack([rng.integers(0, 4, n), rng.integers(-q_.v_max, q_.v_max + 1, (n, 3))])
    new = base.copy()
    m = rng.random(n) < p_change
    step = 1 << log_step
    new[m, 1:] = np.clip(new[m, 1:] + rng.integers(-step, step + 1, (int(m.sum()), 3)), -q_.v_max, q_.v_max)
    flip = rng.random(n) < 0.05
    new[flip, 0] = rng.integers(0, 4, int(flip.sum()))
    assert _delta_blob_fast(base, new, q_) == pack_delta_blob(n, delta_changes(base, new), q_)
    assert len(pack_key_blob(new, q_)) == (n * (2 + 3 * q_.rot_bits) + 7) // 8
