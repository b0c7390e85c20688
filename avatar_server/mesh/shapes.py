"""Closed triangle meshes of simple shapes as numpy arrays. Pure (numpy only).

A :class:`Part` is vertices (V, 3) metres and faces (F, 3) vertex indices, wound
counter-clockwise seen from outside (outward normals). Lathes and tubes are closed
(every edge shared by two faces); boxes have four vertices of their own per side,
for flat shading. Shapes: lathes around an axis (tapered capsules, ellipsoids),
tubes through rings of points, boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import normalize


@dataclass(frozen=True)
class Part:
    """One closed surface: vertices (V, 3) in metres, faces (F, 3) int32, outward winding."""

    vertices: np.ndarray
    faces: np.ndarray

    def moved(self, offset: np.ndarray) -> Part:
        return Part(self.vertices + np.asarray(offset, dtype=float), self.faces)


def vertex_normals(part: Part) -> np.ndarray:
    """(V, 3) unit vertex normals: the area-weighted mean of the faces' normals around each vertex."""
    v = part.vertices[part.faces]
    face_n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # length = twice the area
    out = np.zeros_like(part.vertices)
    for k in range(3):
        np.add.at(out, part.faces[:, k], face_n)
    return normalize(out)


def concatenate(parts: list[Part]) -> Part:
    """The parts as one vertex and face list (their surfaces stay separate)."""
    verts, faces, n = [], [], 0
    for p in parts:
        verts.append(p.vertices)
        faces.append(p.faces + n)
        n += len(p.vertices)
    return Part(np.concatenate(verts), np.concatenate(faces).astype(np.int32))


def tube(rings: np.ndarray, bottom: np.ndarray | None = None, top: np.ndarray | None = None) -> Part:
    """A closed surface through rings (R, N, 3) of N points each, listed from the bottom
    up, each going counter-clockwise seen from the top. ``bottom`` / ``top`` (3,): a pole
    vertex the end ring fans to; None: a flat cap on the end ring (its own vertices, so
    the rim keeps a sharp normal)."""
    rings = np.asarray(rings, dtype=float)
    n_rings, n = rings.shape[:2]
    k = np.arange(n)
    k1 = (k + 1) % n
    verts = [rings.reshape(-1, 3)]
    faces = []
    for i in range(n_rings - 1):
        a, b = i * n + k, i * n + k1
        c, d = b + n, a + n
        faces += [np.stack([a, b, c], axis=1), np.stack([a, c, d], axis=1)]
    count = n_rings * n
    for is_top, end in ((False, bottom), (True, top)):
        ring = rings[-1] if is_top else rings[0]
        if end is None:  # flat cap: the ring again, plus its centre
            verts += [ring, ring.mean(axis=0, keepdims=True)]
            first, pole = count, count + n
            count += n + 1
        else:
            verts.append(np.asarray(end, dtype=float)[None])
            first, pole = (n_rings - 1) * n if is_top else 0, count
            count += 1
        # the top fan faces up (ring order), the bottom one down (reversed)
        fan = (first + k, first + k1) if is_top else (first + k1, first + k)
        faces.append(np.stack([np.full(n, pole), *fan], axis=1))
    return Part(np.concatenate(verts), np.concatenate(faces).astype(np.int32))


def lathe(profile_z: np.ndarray, profile_r: np.ndarray, n_around: int,
          scale_u: np.ndarray | None = None, scale_v: np.ndarray | None = None) -> Part:
    """A surface of revolution about +Z, closed by one pole vertex at each end.

    profile_z, profile_r: (P,) the profile from the bottom pole to the top pole (the
    first and last radii are the poles' and are ignored). scale_u, scale_v: optional
    (P,) factors on the ring's x and y (elliptic cross-sections).
    """
    z = np.asarray(profile_z, dtype=float)
    r = np.asarray(profile_r, dtype=float)
    su = np.ones_like(z) if scale_u is None else np.asarray(scale_u, dtype=float)
    sv = np.ones_like(z) if scale_v is None else np.asarray(scale_v, dtype=float)
    theta = 2 * np.pi * np.arange(n_around) / n_around
    x = (r * su)[1:-1, None] * np.cos(theta)
    y = (r * sv)[1:-1, None] * np.sin(theta)
    rings = np.stack([x, y, np.broadcast_to(z[1:-1, None], x.shape)], axis=-1)
    return tube(rings, np.array([0.0, 0.0, z[0]]), np.array([0.0, 0.0, z[-1]]))


def _axis_frame(direction: np.ndarray, u_hint: np.ndarray) -> np.ndarray:
    """Rotation whose z column is ``direction`` and x column ``u_hint`` made perpendicular."""
    d = normalize(np.asarray(direction, dtype=float))
    hint = np.asarray(u_hint, dtype=float)
    u = hint - (hint @ d) * d
    if np.linalg.norm(u) < 1e-6:  # the hint is along the axis: any perpendicular
        u = np.cross(d, [1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.cross(d, [0.0, 1.0, 0.0])
    u = normalize(u)
    return np.stack([u, np.cross(d, u), d], axis=1)


def tapered_capsule(a: np.ndarray, b: np.ndarray, r_a: float, r_b: float, *, n_around: int = 16,
                    n_cap: int = 4, u_hint: np.ndarray = (1.0, 0.0, 0.0),
                    scale_u: tuple[float, float] = (1.0, 1.0), scale_v: tuple[float, float] = (1.0, 1.0)) -> Part:
    """The convex hull of a sphere of radius r_a at a and one of r_b at b (m): two caps
    joined by the cone tangent to both. scale_u / scale_v (at a, at b, interpolated along
    the axis) squash the cross-section along u (``u_hint`` made perpendicular to the
    axis) and v = axis x u, for elliptic limbs; the caps' length along the axis keeps r."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    length = float(np.linalg.norm(b - a))
    if length < 1e-9:
        return ellipsoid(a, np.full(3, max(r_a, r_b)), n_around=n_around, n_rings=2 * n_cap)
    alpha = np.arcsin(np.clip((r_a - r_b) / length, -0.99, 0.99))
    lo = np.linspace(-np.pi / 2, alpha, n_cap + 1)
    hi = np.linspace(alpha, np.pi / 2, n_cap + 1)[1:]
    z = np.concatenate([r_a * np.sin(lo), length + r_b * np.sin(hi)])
    r = np.concatenate([r_a * np.cos(lo), r_b * np.cos(hi)])
    t = np.clip(z / length, 0.0, 1.0)
    su = scale_u[0] + (scale_u[1] - scale_u[0]) * t
    sv = scale_v[0] + (scale_v[1] - scale_v[0]) * t
    part = lathe(z, r, n_around, su, sv)
    rot = _axis_frame(b - a, np.asarray(u_hint, dtype=float))
    return Part(part.vertices @ rot.T + a, part.faces)


def ellipsoid(centre: np.ndarray, semi_axes: np.ndarray, *, n_around: int = 20, n_rings: int = 12) -> Part:
    """An axis-aligned ellipsoid (m), poles on +-Y."""
    phi = np.linspace(-np.pi / 2, np.pi / 2, n_rings + 1)
    part = lathe(np.sin(phi), np.cos(phi), n_around)
    v = part.vertices[:, [0, 2, 1]] * np.array([1.0, 1.0, -1.0])  # lathe's +Z -> +Y (a proper rotation)
    return Part(v * np.asarray(semi_axes, dtype=float) + np.asarray(centre, dtype=float), part.faces)


def box(lo: np.ndarray, hi: np.ndarray) -> Part:
    """An axis-aligned box between corners lo and hi (m), four vertices per face (flat normals)."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    pts = lo + corners * (hi - lo)
    # each face: four corner indices (bits x y z), counter-clockwise seen from outside
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    verts = np.concatenate([pts[list(q)] for q in quads])
    faces = np.array([[4 * i, 4 * i + 1, 4 * i + 2] for i in range(6)] +
                     [[4 * i, 4 * i + 2, 4 * i + 3] for i in range(6)], dtype=np.int32)
    return Part(verts, faces)
