"""The natural legs on a skeleton batch: avatars of different bodies in one call give each
exactly what solving it alone with its own skeleton gives."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.calibration import segment_frames
from avatar_server.offline import bundled_recordings_dir, solver_inputs
from avatar_server.recording.format import read_recording
from avatar_server.sensors import Role
from avatar_server.skeleton import BodyDimensions, build_skeleton
from avatar_server.solvers.batch import SkeletonBatch
from avatar_server.solvers.legs import LegGeometry
from avatar_server.solvers.natural_legs import NaturalLegs
from avatar_server.solvers.natural_legs_ik import LegDims
from avatar_server.solvers.pose import KneelStyle, Posture

FIELDS = ("local", "root_pos", "ball", "knee", "thigh_rot", "lower_rot", "hip")
TOL = 1e-12


def _pelvis(name: str):
    """A bundled recording's pelvis segment frames: (rot (F, 3, 3), pos (F, 3), t (F,)),
    its skeleton and floor height."""
    rec = read_recording(bundled_recordings_dir() / name)
    fr = rec.frames()
    skel, mounts = solver_inputs(rec.header)
    rot, pos = segment_frames(fr, mounts)
    return rot[:, Role.PELVIS], pos[:, Role.PELVIS], fr.t_s, skel, rec.header.floor_y_m


@pytest.fixture(scope="module")
def walk_kneel():
    return _pelvis("cmu_131_01_walk_kneel.avrec")


def _bodies(skel):
    """Four skeletons of one topology: the recording's scaled by 0.9 and 1.1, and two of
    other proportions."""
    return [skel.with_offsets(skel.offsets_m * 0.9), build_skeleton(BodyDimensions(height=1.62)),
            skel.with_offsets(skel.offsets_m * 1.1), build_skeleton(BodyDimensions(height=1.88))]


def _paths(rec, skels, ticks):
    """Per avatar, the recording's pelvis path from a staggered start, scaled about the
    floor to that avatar's standing hip height: (rot, pos, t) each (ticks, B, ...)."""
    rot, pos, t, skel, floor = rec
    n = len(t)
    base = LegGeometry(skel).standing_hip_height
    rots, poss, ts = [], [], []
    for i, s in enumerate(skels):
        idx = (120 * i + np.arange(ticks)) % n
        scale = LegGeometry(s).standing_hip_height / base
        p = pos[idx].copy()
        p[:, 1] = floor + (p[:, 1] - floor) * scale
        p[:, [0, 2]] *= scale
        rots.append(rot[idx])
        poss.append(p)
        ts.append(t[idx] - t[idx[0]] + 0.25 * i)  # each avatar's clock from its start
    return np.stack(rots, 1), np.stack(poss, 1), np.stack(ts, 1)


def _context(ticks, b):
    """(ticks, B) kneel styles asked for: none for avatar 0, switched on and off for the others."""
    ctx = np.full((ticks, b), -1)
    for i in range(1, b):
        phase = (np.arange(ticks) + 90 * i) // 150 % 3
        ctx[:, i] = np.where(phase == 1, int(KneelStyle.MEDICAL), np.where(phase == 2, int(KneelStyle.FIRING), -1))
    return ctx


def _assert_same(a, b, what):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, (what, f, x.shape, y.shape)
        d = float(np.max(np.abs(x - y)))
        assert d <= TOL, (what, f, d)


def test_batch_of_bodies_equals_each_alone(walk_kneel):
    skels = _bodies(walk_kneel[3])
    skels.append(skels[0])  # two avatars of one body (sharing its rules) on different paths
    floor = walk_kneel[4]
    b, ticks = len(skels), 600
    rot, pos, t = _paths(walk_kneel, skels, ticks)
    ctx = _context(ticks, b)
    batch = NaturalLegs(LegGeometry(SkeletonBatch(skels)))
    alone = [NaturalLegs(LegGeometry(s)) for s in skels]
    postures, swings, ball_moved = set(), 0, np.zeros(b, dtype=bool)
    prev_ball = None
    for i in range(ticks):
        sol, posture, style = batch.solve(rot[i], pos[i], floor, t[i], ctx[i])
        assert sol.local.shape == (b, 2, 6, 3, 3)
        for k, legs in enumerate(alone):
            s1, p1, st1 = legs.solve(rot[i, k:k + 1], pos[i, k:k + 1], floor, t[i, k:k + 1], ctx[i, k:k + 1])
            _assert_same(_row(sol, k), s1, (i, k))
            assert posture[k] == p1[0] and style[k] == st1[0], (i, k)
        postures.update(int(p) for p in posture)
        swings += sum(f.swing for st in batch._state for f in st.feet)
        if prev_ball is not None:
            ball_moved |= np.abs(sol.ball - prev_ball).max(axis=(1, 2)) > 1e-6
        prev_ball = sol.ball
    # the run covers stepping and kneeling for every body
    assert postures >= {int(Posture.STANDING), int(Posture.KNEE_ON_GROUND)}
    assert swings > 0 and ball_moved.all()


def _row(sol, k):
    return type(sol)(**{f: getattr(sol, f)[k:k + 1] for f in FIELDS})


def test_batch_of_one_body_equals_the_skeletons_geometry(walk_kneel):
    """A batch of B copies of one skeleton gives what that skeleton's geometry gives B avatars."""
    skel, floor = walk_kneel[3], walk_kneel[4]
    b, ticks = 3, 200
    rot, pos, t = _paths(walk_kneel, [skel] * b, ticks)
    ctx = _context(ticks, b)
    batch, plain = NaturalLegs(LegGeometry(SkeletonBatch([skel] * b))), NaturalLegs(LegGeometry(skel))
    for i in range(ticks):
        a = batch.solve(rot[i], pos[i], floor, t[i], ctx[i])
        c = plain.solve(rot[i], pos[i], floor, t[i], ctx[i])
        _assert_same(a[0], c[0], i)
        assert np.array_equal(a[1], c[1]) and np.array_equal(a[2], c[2])


def test_batch_geometry_rows_are_each_skeletons(walk_kneel):
    skels = _bodies(walk_kneel[3])
    g = LegGeometry(SkeletonBatch(skels))
    d = LegDims(g)
    for k, s in enumerate(skels):
        g1 = LegGeometry(s)
        d1 = LegDims(g1)
        for name in ("hip_in_root", "thigh", "shank", "ankle_to_ball", "hip_to_ankle_rest", "knee_to_ball_rest",
                     "hip_to_knee_rest"):
            assert np.array_equal(getattr(g, name)[k], getattr(g1, name)), name
        for name in ("ankle_height", "standing_hip_height"):
            assert getattr(g, name)[k] == getattr(g1, name), name
        for name in ("thigh_len", "shank_len", "hip_to_ball_rest", "reach", "shank_lean_rest"):
            assert np.array_equal(getattr(d, name)[k], getattr(d1, name)), name
        assert d.ball_height[k] == d1.ball_height
        assert np.array_equal(d.span(np.full((len(skels), 2), 0.3))[k], d1.span(np.full(2, 0.3)))


def test_batch_rejects_other_sizes_and_sequences(walk_kneel):
    skels = _bodies(walk_kneel[3])
    legs = NaturalLegs(LegGeometry(SkeletonBatch(skels)))
    rot, pos, t = _paths(walk_kneel, skels, 2)
    with pytest.raises(ValueError, match="batch of 4"):
        legs.solve(rot[0, :2], pos[0, :2], 0.0, t[0, :2], np.full(2, -1))
    with pytest.raises(ValueError, match="one avatar"):
        legs.solve_sequence(rot[:, 0], pos[:, 0], 0.0, t[:, 0], np.full(2, -1))
