"""The torso as the natural arm solver sees it, in the avatar frame, and its surface. Pure.

The arm solver keeps the elbow out of an elliptic capsule rigid in the vt1 frame
(:func:`avatar_server.solvers.natural_arms.torso_shape`: the spine from vt4 down to vl5
moved forward, semi-axes from the shoulder width, widened by a margin for the arm's
flesh). :func:`rest_torso` is that capsule in the avatar frame at rest, by default
without the margin: the torso's own surface. The body mesh cuts its surface into one
section per vertebra (:func:`torso_sections`), so the torso bends with the spine and,
at rest, is exactly the solver's capsule; the penetration counter tests points against
the same capsule.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..skeleton import Skeleton
from ..solvers.arms import ArmGeometry
from ..solvers.natural_arms import NaturalArmParams, Torso, torso_depth, torso_shape
from .shapes import Part, tube

SPINE = ("vl5", "vl4", "vl3", "vl2", "vl1") + tuple(f"vt{i}" for i in range(12, 0, -1))
"""The joints carrying a torso section, bottom up; vt1's section holds the capsule's top."""


def rest_torso(skeleton: Skeleton, margin_m: float = 0.0, params: NaturalArmParams | None = None) -> Torso:
    """The arm solver's torso capsule (its polyline and semi-axes, metres) in the avatar
    frame at rest; ``margin_m`` replaces the solver's flesh margin (0: the torso itself)."""
    p = replace(params or NaturalArmParams(), torso_margin_m=margin_m)
    t = torso_shape(ArmGeometry(skeleton, "l"), p)  # left space = the real frame on the symmetric spine
    vt1 = skeleton.rest_positions_m[skeleton.index("vt1")]
    return Torso(t.points + vt1, t.half_width, t.half_depth)


def _axis_at(torso: Torso, y: np.ndarray) -> np.ndarray:
    """(H, 3) the capsule's axis at heights y (the polyline; vertical beyond its ends)."""
    pts = torso.points[::-1]  # bottom up; the polyline rises monotonically
    return np.stack([np.interp(y, pts[:, 1], pts[:, 0]), y, np.interp(y, pts[:, 1], pts[:, 2])], axis=-1)


def _surface_radius(torso: Torso, centres: np.ndarray, dirs: np.ndarray, iters: int = 40) -> np.ndarray:
    """(H, N) distance from each centre (H, 3) along each unit direction (N, 3) to the
    capsule's surface (bisection on the solver's own depth function)."""
    shape = (len(centres), len(dirs))
    lo = np.zeros(shape)
    hi = np.full(shape, 2.0 * max(torso.half_width, torso.half_depth))
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        x = (centres[:, None, :] + mid[..., None] * dirs[None]).reshape(-1, 3)
        inside = torso_depth(torso, x)[0].reshape(shape) > 0
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    return 0.5 * (lo + hi)


def torso_sections(skeleton: Skeleton, n_around: int = 24, step_m: float = 0.02, n_cap: int = 5,
                   torso: Torso | None = None) -> dict[str, Part]:
    """The torso surface cut at each spine joint's rest height into one closed part per
    joint of :data:`SPINE` (avatar frame, rest pose, metres); every vertex lies on the
    capsule's surface (to 1e-9 m) except the flat caps where neighbouring sections meet."""
    torso = torso or rest_torso(skeleton)
    hw = torso.half_width
    y_top, y_bot = torso.points[0, 1], torso.points[-1, 1]
    lo_pole, hi_pole = y_bot - hw, y_top + hw
    rest = skeleton.rest_positions_m
    cuts = [rest[skeleton.index(n), 1] for n in SPINE[1:]]
    phi = np.linspace(0.0, np.pi / 2, n_cap + 1)[1:]
    heights = np.concatenate([
        y_bot - hw * np.cos(phi), y_top + hw * np.cos(phi[::-1]),
        np.linspace(y_bot, y_top, max(2, int(np.ceil((y_top - y_bot) / step_m)) + 1)), cuts])
    heights = np.unique(np.clip(heights, lo_pole, hi_pole))
    theta = 2 * np.pi * np.arange(n_around) / n_around
    dirs = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1)  # counter-clockwise seen from +Y
    bounds = [lo_pole] + [float(np.clip(c, lo_pole, hi_pole)) for c in cuts] + [hi_pole]
    out = {}
    for name, y0, y1 in zip(SPINE, bounds[:-1], bounds[1:], strict=True):
        ys = heights[(heights >= y0) & (heights <= y1)]
        inner = ys[(ys > lo_pole) & (ys < hi_pole)]
        if len(inner) < 1 or y1 - y0 < 1e-6:
            continue
        centres = _axis_at(torso, inner)
        rings = centres[:, None, :] + _surface_radius(torso, centres, dirs)[..., None] * dirs[None]
        bottom = _axis_at(torso, np.array([lo_pole]))[0] if y0 <= lo_pole else None
        top = _axis_at(torso, np.array([hi_pole]))[0] if y1 >= hi_pole else None
        if len(inner) == 1 and bottom is None and top is None:
            continue
        out[name] = tube(rings, bottom, top)
    return out
