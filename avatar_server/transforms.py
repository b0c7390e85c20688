"""Rotation and rigid-transform math, vectorized over any leading batch axes.

Conventions (see docs/conventions.md):
- Quaternions are stored **(w, x, y, z)**, shape (..., 4), unit length, Hamilton product.
- Rotation matrices have shape (..., 3, 3) and act on column vectors: v' = R @ v.
- ``a_from_b`` maps coordinates in frame b to frame a; composing
  ``a_from_c = a_from_b @ b_from_c``.
- Angles are radians.

Everything here is pure numpy: no state, no I/O.
"""

from __future__ import annotations

import numpy as np

EPS = 1e-12
_EYE3 = np.eye(3)
# matrix_from_rotvec: products t k_i k_j (i < j), the s k entries beside them, and where
# each of [diagonal (3), product + s k (3), product - s k (3)] goes in the row-major matrix
_ROT_I, _ROT_J, _ROT_S = np.array([0, 0, 1]), np.array([1, 2, 2]), np.array([2, 1, 0])
_ROT_PERM = np.array([0, 6, 4, 3, 1, 8, 7, 5, 2])
# Small arrays (a live tick's few avatars) pay per numpy call, large ones (crowds, whole
# clips) per byte moved: below this many elements the products gather their operands
# with index arrays (few calls, more copying), above it they work on strided views.
_SMALL = 768
_CROSS_A, _CROSS_B = np.array([1, 2, 0]), np.array([2, 0, 1])
# Hamilton product as out[k] = sum_m sign[k, m] a[ia[k, m]] b[ib[k, m]]
_QM_A = np.array([[0, 1, 2, 3], [0, 1, 2, 3], [0, 2, 3, 1], [0, 3, 1, 2]])
_QM_B = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 0, 1, 3], [3, 0, 2, 1]])
_QM_SIGN = np.array([[1, -1, -1, -1], [1, 1, 1, -1], [1, 1, 1, -1], [1, 1, 1, -1]], dtype=float)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for (..., 3) arrays (broadcasting); a leaner np.cross for the hot path."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.size + b.size <= _SMALL:
        return a[..., _CROSS_A] * b[..., _CROSS_B] - a[..., _CROSS_B] * b[..., _CROSS_A]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def norm(v: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Euclidean length over the last axis."""
    v = np.asarray(v, dtype=float)
    return np.sqrt(np.einsum("...i,...i->...", v, v))[..., None] if keepdims else np.sqrt(
        np.einsum("...i,...i->...", v, v))


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; zero vectors stay zero (no NaN)."""
    v = np.asarray(v, dtype=float)
    if axis in (-1, v.ndim - 1):
        n = norm(v, keepdims=True)
    else:
        n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, EPS)


# --- quaternions (w, x, y, z) -------------------------------------------------


def quat_identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions (w, x, y, z) of the given batch shape."""
    q = np.zeros(shape + (4,))
    q[..., 0] = 1.0
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z); a zero quaternion becomes identity."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    out = q / np.maximum(n, EPS)
    bad = n[..., 0] < EPS
    if np.any(bad):
        out = out.copy()
        out[bad] = (1.0, 0.0, 0.0, 0.0)
    return out


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions: rotate by b, then by a."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.size + b.size <= _SMALL:
        return (a[..., _QM_A] * b[..., _QM_B] * _QM_SIGN).sum(axis=-1)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4) in (w, x, y, z)."""
    return np.einsum("...ij,...j->...i", matrix_from_quat(q), np.asarray(v, dtype=float))


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4) in (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    if q.size <= _QMAT_PRODUCTS_MAX:
        return _matrix_from_quat_products(q)
    return _matrix_from_quat_entries(q)


def _matrix_from_quat_entries(q: np.ndarray) -> np.ndarray:
    """:func:`matrix_from_quat` entry by entry: few calls per entry, for many quaternions."""
    q = quat_normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (yy + zz)
    m[..., 0, 1] = 2 * (xy - wz)
    m[..., 0, 2] = 2 * (xz + wy)
    m[..., 1, 0] = 2 * (xy + wz)
    m[..., 1, 1] = 1 - 2 * (xx + zz)
    m[..., 1, 2] = 2 * (yz - wx)
    m[..., 2, 0] = 2 * (xz - wy)
    m[..., 2, 1] = 2 * (yz + wx)
    m[..., 2, 2] = 1 - 2 * (xx + yy)
    return m


# matrix_from_quat's entries 1 - 2 (yy + zz), 2 (xy - wz), ... as 1 or 0 plus twice a signed
# sum of two of the 16 products q_i q_j (row-major (w, x, y, z) x (w, x, y, z)): the same
# arithmetic, bit for bit, in a few whole-array calls (a live tick's few quaternions)
_QMAT_PRODUCTS_MAX = 1024  # quaternion components (64 avatars' four sensors)
_QMAT_DIAG = np.eye(3).ravel()
_QMAT_A = np.array([10, 6, 7, 6, 5, 11, 7, 11, 5])  # yy xy xz | xy xx yz | xz yz xx
_QMAT_B = np.array([15, 3, 2, 3, 15, 1, 2, 1, 10])  # zz wz wy | wz zz wx | wy wx yy
_QMAT_SIGN_B = np.array([-1.0, -1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 1.0, -1.0])
_QMAT_SIGN_A = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0, -1.0])


def _matrix_from_quat_products(q: np.ndarray) -> np.ndarray:
    """:func:`matrix_from_quat` from the 16 products at once: few calls in all, for few
    quaternions (for many the gathers cost more than the calls they save)."""
    n = np.sqrt(np.add.reduce(q * q, axis=-1, keepdims=True))
    if (n < EPS).any():
        q = quat_normalize(q)
    else:
        q = q / n
    prod = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    # into a C-ordered array: the gathers' results are laid out index-axis first, and the
    # products downstream (einsum) sum in another order on other layouts
    flat = np.empty(q.shape[:-1] + (9,))
    np.add(_QMAT_DIAG, 2.0 * (prod[..., _QMAT_A] * _QMAT_SIGN_A + prod[..., _QMAT_B] * _QMAT_SIGN_B), out=flat)
    return flat.reshape(q.shape[:-1] + (3, 3))


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) with w >= 0 from rotation matrices (..., 3, 3).

    Shepperd's method: of the four ways to recover the quaternion, use the one
    built on its largest component. The ten sums the four ways share are computed
    once; w is the largest for nearly every joint rotation, so those rows are taken as
    they are and only the others choose their way (by argmax, the first largest).
    """
    m = np.asarray(m, dtype=float)
    flat = m.reshape(-1, 9)
    out = np.empty((len(flat), 4))
    if len(flat) <= _QFM_CHUNK:
        _quat_from_matrix_rows(flat, out)
    else:
        # in chunks that keep the temporaries in cache: for a crowd's 87,000 joints that is
        # faster than one pass, with the same results (each row is on its own)
        for i in range(0, len(flat), _QFM_CHUNK):
            _quat_from_matrix_rows(flat[i:i + _QFM_CHUNK], out[i:i + _QFM_CHUNK])
    return out.reshape(m.shape[:-2] + (4,))


_QFM_CHUNK = 8192
"""quat_from_matrix: rotations per pass (its ~14 temporaries of this many floats fit in L2)."""


def _quat_from_matrix_rows(flat: np.ndarray, out: np.ndarray) -> None:
    """:func:`quat_from_matrix` of (n, 9) row-major matrices into out (n, 4)."""
    n = len(flat)
    # one transposed copy: the sums below then run over contiguous rows
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = flat.T.copy()
    # 4 q_i q_j of the four candidate rows (largest of w, x, y, z): rows of v, w's row first
    v = np.empty((10, n))
    d0, a, b, c, d1, d2, d3, e, f, g = v
    t, u = np.add(1.0, m00), np.subtract(1.0, m00)
    np.add(np.add(t, m11, out=d0), m22, out=d0)  # 4 w^2, with w's row (d0, a, b, c) = 4 w q
    np.subtract(np.subtract(t, m11, out=d1), m22, out=d1)  # 4 x^2
    np.subtract(np.add(u, m11, out=d2), m22, out=d2)  # 4 y^2
    np.add(np.subtract(u, m11, out=d3), m22, out=d3)  # 4 z^2
    np.subtract(m21, m12, out=a)
    np.subtract(m02, m20, out=b)
    np.subtract(m10, m01, out=c)
    np.add(m01, m10, out=e)
    np.add(m02, m20, out=f)
    np.add(m12, m21, out=g)
    w_first = d0 >= d1
    w_first &= d0 >= d2
    w_first &= d0 >= d3
    q = v[:4]  # (4, n): w's rows in place
    other = np.flatnonzero(~w_first)  # also NaN sums, which argmax resolves as before
    if len(other):
        k = v[_QFM_DIAG[:, None], other].argmax(axis=0)
        q[:, other] = v[_QFM_ROWS[k].T, other]
    sq = q * q
    s = np.add(sq[0], sq[2], out=sq[0])  # the squares summed in the order np.einsum adds them
    s += np.add(sq[1], sq[3], out=sq[1])
    np.sqrt(s, out=s)
    np.copyto(s, EPS, where=s < EPS)  # max(norm, EPS), NaN staying NaN
    np.negative(s, out=s, where=q[0] < 0)  # w >= 0: q / -norm is exactly -(q / norm)
    np.divide(q, s, out=out.T)


_QFM_DIAG = np.array([0, 4, 5, 6])
"""quat_from_matrix: the rows of 4 w^2, 4 x^2, 4 y^2, 4 z^2 among its ten sums."""
_QFM_ROWS = np.array([[0, 1, 2, 3], [1, 4, 7, 8], [2, 7, 5, 9], [3, 8, 9, 6]])
"""quat_from_matrix: for the largest component k, the rows of its four values 4 q_k (w, x, y, z)."""


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation between unit quaternions a and b; q and -q are equal."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) rotating by ``angle`` (rad) about unit ``axis`` (..., 3).

    ``axis`` (..., 3) and ``angle`` (...) broadcast against each other.
    """
    axis = normalize(axis)
    half = 0.5 * np.asarray(angle, dtype=float)[..., None]
    xyz = np.sin(half) * axis
    w = np.broadcast_to(np.cos(half), xyz.shape[:-1] + (1,))
    return np.concatenate([w, xyz], axis=-1)


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from a (t=0) to b (t=1) along the shorter arc, (w, x, y, z)."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    t = np.asarray(t, dtype=float)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-6
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(small, 1.0, s))
    wb = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, s))
    return quat_normalize(wa * a + wb * b)


# --- rotation matrices ------------------------------------------------------


def matrix_from_rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors (axis * angle in rad), shape (..., 3).

    Rodrigues' formula, entry by entry as R = c I + t k k^T + s [k]x (t = 1 - c), in a
    few whole-array operations (the hot path calls this on small batches, where each
    numpy call costs more than its arithmetic); the same arithmetic as nine separate
    entries, bit for bit."""
    r = np.asarray(r, dtype=float)
    theta = norm(r)
    k = r / np.maximum(theta, EPS)[..., None]
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    tk = (1.0 - c) * k
    sk = s * k
    prod = tk[..., _ROT_I] * k[..., _ROT_J]  # t kx ky, t kx kz, t ky kz
    skew = sk[..., _ROT_S]  # s kz, s ky, s kx
    flat = np.concatenate([c + tk * k, prod + skew, prod - skew], axis=-1)
    return flat[..., _ROT_PERM].reshape(r.shape[:-1] + (3, 3))


def rotvec_from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, rad, angle in [0, pi]) from rotation matrices."""
    q = quat_from_matrix(m)
    return rotvec_from_quat(q)


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, angle in [0, pi]) from (w, x, y, z) quaternions."""
    q = quat_normalize(q)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s > 1e-9, angle / np.maximum(s, EPS), 2.0)
    return v * scale[..., None]


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """Matrices (..., 3, 3) of a rotation by ``angle`` (rad) about the x, y or z axis."""
    angle = np.asarray(angle, dtype=float)
    if axis not in ("x", "y", "z"):
        raise ValueError(f"axis must be 'x', 'y' or 'z', not {axis!r}")
    one, cos, sin = _AXIS_TEMPLATES["xyz".index(axis)]
    # one + c cos + s sin, entry by entry (every product is by 0 or +-1: exact)
    return one + np.cos(angle)[..., None, None] * cos + np.sin(angle)[..., None, None] * sin


def _axis_templates(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    j, k = (i + 1) % 3, (i + 2) % 3
    one, cos, sin = np.zeros((3, 3, 3))
    one[i, i] = 1.0
    cos[j, j] = cos[k, k] = 1.0
    sin[j, k], sin[k, j] = -1.0, 1.0
    return one, cos, sin


_AXIS_TEMPLATES = [_axis_templates(i) for i in range(3)]


def matrix_from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Matrices from intrinsic Euler angles as BVH writes them.

    ``order`` names the axes in channel order, e.g. "ZXY" for channels
    Zrotation Xrotation Yrotation; the result is Rz @ Rx @ Ry (the first
    channel is the outermost rotation). ``angles`` has shape (..., 3), rad.
    """
    angles = np.asarray(angles, dtype=float)
    m = axis_rotation(order[0].lower(), angles[..., 0])
    for i in (1, 2):
        m = m @ axis_rotation(order[i].lower(), angles[..., i])
    return m


def euler_from_matrix(m: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`matrix_from_euler`: intrinsic angles (..., 3), rad, in ``order``.

    ``order`` is a Tait-Bryan order such as "ZXY" (any case); for
    ``R = Ri(a) @ Rj(b) @ Rk(c)`` it returns (a, b, c) with a and c in [-pi, pi]
    and the middle angle b in [-pi/2, pi/2]. b comes from atan2 (accurate up to
    the pole), a from the third column, and c from the matrix with a removed, so
    the angles reproduce ``m`` to rounding error at any pose, with no threshold
    near the gimbal pole (b = +-pi/2). At the pole itself a is 0 and c carries
    the rotation. Raises ValueError for any other order.
    """
    m = np.asarray(m, dtype=float)
    axes = order.lower()
    if sorted(axes) != ["x", "y", "z"]:
        raise ValueError(f"only Tait-Bryan orders (a permutation of 'XYZ') are supported, not {order!r}")
    i, j, k = ("xyz".index(c) for c in axes)
    # +1 when (i, j, k) is cyclic (xyz, yzx, zxy), -1 otherwise.
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    # R[i, :] = (cos b cos c, -s cos b sin c, s sin b) at columns (i, j, k);
    # R[j, k] = -s sin(a) cos(b), R[k, k] = cos(a) cos(b).
    y_a, x_a = -s * m[..., j, k], m[..., k, k]
    a = np.where(np.hypot(x_a, y_a) > 1e-12, np.arctan2(y_a, x_a), 0.0)
    b = np.arctan2(s * m[..., i, k], np.hypot(m[..., i, i], m[..., i, j]))
    # Row j of Ri(a)^T R = Rj(b) Rk(c) is row j of Rk(c): s sin c at column i, cos c at column j.
    ca, sa = np.cos(a), np.sin(a)
    row_i = ca * m[..., j, i] + s * sa * m[..., k, i]
    row_j = ca * m[..., j, j] + s * sa * m[..., k, j]
    c = np.arctan2(s * row_i, row_j)
    return np.stack([a, b, c], axis=-1)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation matrices taking direction a to direction b (..., 3).

    For opposite vectors the axis is chosen perpendicular to a (a half turn).
    """
    a = normalize(a)
    b = normalize(b)
    v = cross(a, b)
    c = np.sum(a * b, axis=-1)
    s = norm(v)
    angle = np.arctan2(s, c)
    # axis for (anti)parallel inputs: any perpendicular of a
    alt = cross(a, np.array([1.0, 0.0, 0.0]))
    alt2 = cross(a, np.array([0.0, 1.0, 0.0]))
    alt = np.where(norm(alt, keepdims=True) < 1e-6, alt2, alt)
    axis = np.where((s < 1e-9)[..., None], alt, v)
    return matrix_from_rotvec(normalize(axis) * angle[..., None])


def orthonormalize(m: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices to (..., 3, 3) by SVD (removes drift and scale)."""
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    det = np.linalg.det(r)
    if np.any(det < 0):
        u = u.copy()
        u[det < 0, :, -1] *= -1
        r = u @ vt
    return r


def frame_from_axes(x_hint: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Rotation matrices whose y column is ``y`` and whose x column is ``x_hint``
    made perpendicular to it; z = x cross y. Shapes (..., 3)."""
    y = normalize(y)
    x = x_hint - np.sum(x_hint * y, axis=-1, keepdims=True) * y
    x = normalize(x)
    z = cross(x, y)
    out = np.empty(z.shape + (3,))
    out[..., 0], out[..., 1], out[..., 2] = x, y, z
    return out


def yaw_of(r: np.ndarray) -> np.ndarray:
    """Heading (rad) about +Y of rotation matrices: the angle of their +Z axis
    projected on the ground, measured from world +Z towards world +X."""
    fwd = r[..., :, 2]
    return np.arctan2(fwd[..., 0], fwd[..., 2])


def swing_twist(r: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split rotation matrices into R = swing @ twist, twist about ``axis`` (unit, (3,)).

    Returns (swing matrices, twist angles in rad, in (-pi, pi]).
    """
    q = quat_from_matrix(r)
    axis = normalize(np.asarray(axis, dtype=float))
    proj = np.sum(q[..., 1:] * axis, axis=-1)
    twist_angle = 2.0 * np.arctan2(proj, q[..., 0])
    twist_angle = (twist_angle + np.pi) % (2 * np.pi) - np.pi
    twist = matrix_from_rotvec(axis * twist_angle[..., None])
    swing = r @ np.swapaxes(twist, -1, -2)
    return swing, twist_angle
