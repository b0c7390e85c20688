"""The natural legs' state machine vectorized over a crowd (natural_legs_crowd) gives
exactly what the per-avatar rules give: targets, posture, kneel style and state."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avatar_server.skeleton import BodyDimensions, build_skeleton
from avatar_server.solvers.batch import SkeletonBatch
from avatar_server.solvers.legs import LegGeometry
from avatar_server.solvers.natural_legs import NaturalLegs, _Avatar, _Foot
from avatar_server.solvers.natural_legs_crowd import CrowdLegs, _avatar, _row
from avatar_server.transforms import axis_rotation
from tests.test_natural_legs_batch import FIELDS, _bodies, _context, _paths, _pelvis

TOL = 1e-12


@pytest.fixture(scope="module")
def walk_kneel():
    return _pelvis("cmu_131_01_walk_kneel.avrec")


def _pair(geom, n):
    """The same legs twice: per-avatar rules, and vectorized from one avatar on."""
    scalar, crowd = NaturalLegs(geom, crowd_min=10**9), NaturalLegs(geom, crowd_min=1)
    scalar.reset(n)
    crowd.reset(n)
    assert scalar._crowd is None and isinstance(crowd._crowd, CrowdLegs)
    return scalar, crowd


def _assert_same_tick(a, b, what):
    (sa, pa, ya), (sb, pb, yb) = a, b
    for f in FIELDS:
        x, y = getattr(sa, f), getattr(sb, f)
        assert np.array_equal(np.isnan(x), np.isnan(y)), (what, f)  # a non-finite input's tick: NaN alike
        d = float(np.nanmax(np.abs(x - y), initial=0.0))
        assert d <= TOL, (what, f, d)
    assert np.array_equal(pa, pb) and np.array_equal(ya, yb), what


def _assert_same_state(scalar, crowd, what):
    rows = np.array([_row(st) for st in scalar._state], dtype=float).T
    assert np.array_equal(rows, crowd._crowd.S, equal_nan=True), what


def _ticks(scalar, crowd, rot, pos, floor, t, ctx, every=50):
    """Both legs through the ticks (ticks, B, ...); the state compared every ``every`` ticks.
    Returns the postures seen."""
    seen = set()
    for i in range(len(t)):
        a = scalar.solve(rot[i], pos[i], floor, t[i], ctx[i])
        b = crowd.solve(rot[i], pos[i], floor, t[i], ctx[i])
        _assert_same_tick(a, b, i)
        seen.update(int(p) for p in a[1])
        if i % every == every - 1:
            _assert_same_state(scalar, crowd, i)
    return seen


@pytest.mark.parametrize("name", ["cmu_131_01_walk_kneel.avrec", "cmu_139_16_get_up.avrec", "cmu_75_17_sit.avrec"])
def test_crowd_equals_per_avatar_rules_on_the_recordings(name):
    rot, pos, t, skel, floor = _pelvis(name)
    b, n = 40, len(t)
    ticks = min(n, 600)
    idx = (np.arange(ticks)[:, None] + (n * np.arange(b)) // b) % n
    tt = t[idx] + (np.arange(ticks)[:, None] + (n * np.arange(b)) // b) // n * (t[-1] - t[0] + t[1] - t[0])
    scalar, crowd = _pair(LegGeometry(skel), b)
    seen = _ticks(scalar, crowd, rot[idx], pos[idx], floor, tt, _context(ticks, b))
    assert len(seen) >= 2


def test_crowd_of_a_skeleton_batch_equals_per_avatar_rules(walk_kneel):
    skels = _bodies(walk_kneel[3]) * 3  # twelve avatars of four bodies on staggered paths
    rot, pos, t = _paths(walk_kneel, skels, 600)
    scalar, crowd = _pair(LegGeometry(SkeletonBatch(skels)), len(skels))
    assert _ticks(scalar, crowd, rot, pos, walk_kneel[4], t, _context(600, len(skels))) >= {0, 2}


@pytest.mark.parametrize("seed", range(3))
def test_crowd_equals_per_avatar_rules_on_random_paths(seed):
    """Random walks, tilts, drops, contexts; repeated and backward times, a non-finite sample."""
    geom = LegGeometry(build_skeleton(BodyDimensions(height=1.75)))
    rng = np.random.default_rng(seed)
    ticks, b = 300, 24
    root0 = geom.skeleton.offsets_m[0]
    pos = np.cumsum(rng.normal(0, 0.02, (ticks, b, 3)), axis=0) + root0
    pos[..., 1] = np.clip(root0[1] + np.cumsum(rng.normal(0, 0.02, (ticks, b)), axis=0), 0.05, 1.3)
    yaw = np.cumsum(rng.normal(0, 0.05, (ticks, b)), axis=0)
    tilt = np.where(rng.random((ticks, b)) < 0.1, 1.4, rng.normal(0, 0.2, (ticks, b)))
    rot = (axis_rotation("y", yaw.ravel()) @ axis_rotation("x", tilt.ravel())).reshape(ticks, b, 3, 3)
    t = np.cumsum(rng.choice([0.0, 1 / 120, 1 / 60, 1 / 30], (ticks, b)), axis=0)
    t[rng.integers(0, ticks, 5), rng.integers(0, b, 5)] -= 0.1  # backwards
    t[100, 3] = np.nan
    asked = rng.integers(-1, 2, b)  # per avatar: none, MEDICAL or FIRING, every other 80 ticks
    ctx = np.where(np.arange(ticks)[:, None] // 80 % 2 == 1, asked, -1)
    scalar, crowd = _pair(geom, b)
    with np.errstate(invalid="ignore"):
        _ticks(scalar, crowd, rot, pos, 0.0, t, ctx, every=25)


def test_a_crowd_from_crowd_min_avatars_on():
    geom = LegGeometry(build_skeleton(BodyDimensions(height=1.75)))
    legs = NaturalLegs(geom, crowd_min=4)
    for n, crowd in ((3, False), (4, True), (1, False)):
        rot, pos = np.broadcast_to(np.eye(3), (n, 3, 3)), np.tile(geom.skeleton.offsets_m[0], (n, 1))
        sol, posture, _ = legs.solve(rot, pos, 0.0, np.zeros(n), np.full(n, -1))
        assert (legs._crowd is not None) == crowd and sol.local.shape[0] == n and len(posture) == n


def test_state_columns_round_trip():
    st = _Avatar(started=True, t=1.5, vx=0.25, style=0, last_stance=1, beat_done=False, bob_desc=False,
                 feet=(_Foot(x=0.1, yaw=0.3, swing=True, fixed=(1.0, 2.0, -0.5), down=False, w=0.25),
                       _Foot(z=-0.2, down=True, w=1.0)))
    back = _avatar([float(v) for v in _row(st)])
    assert back == st
    assert back.feet[0].fixed == (1.0, 2.0, -0.5) and back.feet[1].fixed is None
    assert type(back.style) is int and type(back.last_stance) is int and back.started is True


def test_the_exactness_assumptions():
    """math.dist is math.hypot of the differences; numpy's float % is Python's."""
    rng = np.random.default_rng(0)
    p, q = rng.normal(0, 1, (2, 2000, 3)).tolist()
    assert all(math.dist(a, b) == math.hypot(*(x - y for x, y in zip(a, b, strict=True)))
               for a, b in zip(p, q, strict=True))
    x = np.concatenate([rng.normal(0, 20, 5000), [-math.pi, math.pi, 0.0, -0.0, 3 * math.pi]])
    y = (x + math.pi) % (2 * math.pi) - math.pi
    assert y.tolist() == [(v + math.pi) % (2 * math.pi) - math.pi for v in x.tolist()]


@pytest.mark.parametrize("distinct", [1, 3, 400])
def test_filter_weights_per_distinct_dt_are_the_scalar_rules(distinct):
    """One dt for all, a few, or many distinct: each avatar's weights are 1 - exp(-dt / tau)."""
    legs = NaturalLegs(LegGeometry(build_skeleton(BodyDimensions(height=1.75))), crowd_min=1)
    legs.reset(400)
    rng = np.random.default_rng(distinct)
    dt = rng.choice(rng.uniform(0.001, 0.05, distinct), 400)
    r = legs._rules
    got = legs._crowd._alphas(dt)
    for a, tau in zip(got, (r.tau_v, r.tau_fast, r.tau_slow, r.tau_ramp), strict=True):
        assert np.broadcast_to(a, (400,)).tolist() == [1.0 - math.exp(-d / tau) for d in dt.tolist()]
