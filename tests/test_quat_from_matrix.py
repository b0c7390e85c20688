"""quat_from_matrix against Shepperd's method written out plainly (all four rows, one argmax),
to the last bit or two (the sums of squares may add in another order where numpy's einsum
does on another machine): rows where w is the largest component and rows where another one is, ties, and
matrices that are not rotations."""

from __future__ import annotations

import numpy as np

from avatar_server.transforms import EPS, matrix_from_quat, quat_from_matrix


def _plain(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=float)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    d = [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22]
    a, b, c = m21 - m12, m02 - m20, m10 - m01
    e, f, g = m01 + m10, m02 + m20, m12 + m21
    rows = np.stack([np.stack(r, -1) for r in ([d[0], a, b, c], [a, d[1], e, f], [b, e, d[2], g], [c, f, g, d[3]])], -2)
    k = np.argmax(np.stack(d, -1), axis=-1)
    q = np.take_along_axis(rows, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.maximum(np.sqrt(np.einsum("...i,...i->...", q, q))[..., None], EPS)
    return np.where(q[..., :1] < 0, -q, q)


def test_every_largest_component_and_ties_match_the_plain_method():
    rng = np.random.default_rng(7)
    q = rng.normal(size=(3000, 4))
    q[:1000, 0] *= 0.1  # x, y or z the largest for many
    m = matrix_from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).reshape(30, 100, 3, 3)
    edge = np.array([np.eye(3), -np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]),
                     np.zeros((3, 3)), [[0, 1, 0], [1, 0, 0], [0, 0, -1.0]], [[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]])
    for x in (m, m[3, 7], edge, rng.normal(size=(500, 3, 3)), m.transpose(1, 0, 2, 3)):
        got, want = quat_from_matrix(x), _plain(x)
        assert got.shape == want.shape and got.flags.c_contiguous
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    k = np.argmax(np.abs(quat_from_matrix(m)), axis=-1)
    assert set(np.unique(k).tolist()) == {0, 1, 2, 3}


def test_nan_rows_stay_as_the_plain_method_gives_them():
    m = np.array([np.full((3, 3), np.nan), np.diag([np.nan, 1.0, 1.0]), [[0, np.nan, 0], [0, 1, 0], [0, 0, 1.0]],
                  np.eye(3)])
    with np.errstate(invalid="ignore"):
        got, want = quat_from_matrix(m), _plain(m)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15, equal_nan=True)
