"""The natural spine's fast paths give bit for bit what the paths they stand in for give
(the solver's finite differences turn a last-bit change into 1e-11 differences)."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.skeleton import BodyDimensions, build_skeleton
from avatar_server.solvers import natural_spine as ns
from avatar_server.solvers.batch import SkeletonBatch
from avatar_server.transforms import matrix_from_rotvec, norm, quat_from_matrix, quat_multiply


@pytest.fixture(scope="module")
def models():
    one = ns.SpineModel(build_skeleton(BodyDimensions(height=1.7)))
    batch = ns.SpineModel(SkeletonBatch([build_skeleton(BodyDimensions(height=h)) for h in (1.5, 1.7, 1.95)]))
    return one, batch


@pytest.mark.parametrize("scale", [0.0, 1e-9, 0.05, 0.4])
def test_the_unrolled_phasor_products_equal_cumprod(models, scale, monkeypatch):
    """Many points run the phasor products joint by joint (joint first for one skeleton);
    fewer take np.cumprod: the same sums, bit for bit, for one skeleton and a batch."""
    rng = np.random.default_rng(7)
    for m in models:
        r = rng.normal(size=(3, 3, 400, 3)) * scale  # xyz, chain, 400 candidates x 3 avatars
        r = np.ascontiguousarray(r)
        assert r.shape[2] * r.shape[3] >= ns._UNROLLED_MIN
        unrolled = ns._chain_sums(m, r, True)
        monkeypatch.setattr(ns, "_UNROLLED_MIN", 10**9)
        cumprod = ns._chain_sums(m, r, True)
        monkeypatch.undo()
        np.testing.assert_array_equal(unrolled, cumprod)


@pytest.mark.parametrize("b", [1, 8, 40, 200])
def test_the_last_step_point_alone_gets_what_it_gets_with_its_probes(models, b):
    """The last Gauss-Newton step evaluates its point without the four probes, on the
    paths five points would take: the same chain, bit for bit."""
    rng = np.random.default_rng(b)
    m = models[0]
    trunk = rng.normal(size=(5, b, 2, 3)) * 0.1
    head_q = quat_from_matrix(matrix_from_rotvec(rng.normal(size=(b, 3))))
    factors = ns._conj_product_factors(head_q, (5, b))
    few = 4 * 2 * 5 * b <= ns._SMALL
    phasors = 5 * b * 9 >= 3 * ns._PHASOR_MIN
    five = ns._chain_points(m, trunk, head_q, factors, few, phasors)
    one = ns._chain_points(m, trunk[:1], head_q, None if factors is None else factors[:, :, :1], few, phasors)
    for a, c in zip(five, one, strict=True):
        np.testing.assert_array_equal(a[:, :1], c)


def test_lengths_round_as_transforms_norm():
    """_norm3 adds the squares as transforms.norm's einsum does: in order for the strided
    quaternions transforms.quat_multiply gives for few, (x^2 + z^2) + y^2 for contiguous ones."""
    rng = np.random.default_rng(3)
    v = rng.normal(size=(5, 300, 3))
    np.testing.assert_array_equal(ns._norm3(np.moveaxis(v, -1, 0), False), norm(v))
    q = quat_multiply(rng.normal(size=(5, 1, 4)), rng.normal(size=(1, 4)))  # few: the gathered form
    assert not q.flags.c_contiguous
    u = q[..., 1:] * np.copysign(1.0, q[..., :1])
    np.testing.assert_array_equal(ns._norm3(np.moveaxis(u, -1, 0), True), norm(u))
