"""The natural legs: planted feet that step, crouching, context kneels, blended changes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatar_server.skeleton import BodyDimensions, build_skeleton
from avatar_server.solvers.legs import LegGeometry
from avatar_server.solvers.natural_legs import NaturalLegParams, NaturalLegs, _Avatar, _Rules
from avatar_server.solvers.pose import KneelStyle, Posture
from avatar_server.transforms import axis_rotation
from tests.solver_helpers import rotation_steps_deg

DT = 1 / 60
FLOOR = 0.0


@pytest.fixture(scope="module")
def geom():
    return LegGeometry(build_skeleton(BodyDimensions(height=1.75)))


def _root0(geom):
    return geom.skeleton.offsets_m[0].copy()


def _run(geom, pos, yaw=None, ctx=-1, rot=None):
    n = len(pos)
    if rot is None:
        rot = axis_rotation("y", np.zeros(n) if yaw is None else yaw)
    t = np.arange(n) * DT
    legs = NaturalLegs(geom)
    sol, posture, style = legs.solve_sequence(rot, pos, FLOOR, t, np.full(n, ctx))
    return legs, sol, posture, style, rot, t


def _ankles(geom, sol):
    return sol.knee + np.einsum("nkij,kj->nki", sol.lower_rot, geom.shank)


def _planted(sol, tol=1e-9):
    """(F-1, 2): the ball did not move between frames."""
    return np.linalg.norm(np.diff(sol.ball, axis=0), axis=-1) < tol


def test_standing_still_feet_never_move_and_stay_on_the_floor(geom):
    pos = np.tile(_root0(geom), (240, 1))
    _, sol, posture, _, _, _ = _run(geom, pos)
    assert np.abs(np.diff(sol.ball, axis=0)).max() == 0.0  # skating exactly 0
    assert np.abs(sol.ball[..., 1] - FLOOR).max() < 1e-3
    assert np.all(posture == Posture.STANDING)
    np.testing.assert_allclose(sol.root_pos, pos)  # the root stays on the sensor


def test_small_sway_does_not_step(geom):
    n = 300
    t = np.arange(n) * DT
    pos = np.tile(_root0(geom), (n, 1))
    pos[:, 0] += 0.04 * np.sin(2 * np.pi * 0.5 * t)
    pos[:, 2] += 0.03 * np.sin(2 * np.pi * 0.3 * t)
    _, sol, _, _, _, _ = _run(geom, pos)
    assert np.abs(np.diff(sol.ball, axis=0)).max() < 1e-9  # the IK end of a fixed target (rounding only)


def _walk(geom, n=360, speed=1.2):
    t = np.arange(n) * DT
    pos = np.tile(_root0(geom), (n, 1))
    ramp = np.clip(t / 0.5, 0, 1)
    dist = np.cumsum(speed * ramp) * DT
    pos[:, 2] += dist
    # as people walk: the hips a little below their straight-leg height, bobbing twice per
    # stride with the lowest point at double support, where the sideways sway is fastest
    pos[:, 1] += 0.01 * np.cos(4 * np.pi * t) - 0.04 * geom.standing_hip_height
    pos[:, 0] += 0.02 * np.cos(2 * np.pi * t)
    return pos


def test_walking_forward_alternates_steps_planted_feet_fixed_and_keep_up(geom):
    pos = _walk(geom)
    _, sol, _, _, _, _ = _run(geom, pos)
    ankle = _ankles(geom, sol)
    planted = _planted(sol)
    # swings: runs of moving frames per foot; feet alternate and never swing together for long
    moving = ~planted
    starts = [np.flatnonzero(np.diff(moving[:, k].astype(int)) == 1) for k in range(2)]
    assert len(starts[0]) >= 3 and len(starts[1]) >= 3
    order = sorted([(s, k) for k in range(2) for s in starts[k]])
    alternations = sum(a[1] != b[1] for a, b in zip(order, order[1:], strict=False))
    assert alternations >= len(order) - 2
    # (after the first second, while the gait phase locks on to the pelvis's bob)
    assert np.mean(moving[60:, 0] & moving[60:, 1]) < 0.05
    # a planted foot: its ball lies on the floor, and the foot only rolls about it (toe-off)
    assert np.mean(planted) > 0.4
    assert np.abs(sol.ball[1:][planted][:, 1] - FLOOR).max() < 1e-3
    foot = np.linalg.norm(ankle - sol.ball, axis=-1)
    assert np.ptp(foot) < 1e-9
    # never through the floor
    assert sol.ball[..., 1].min() >= FLOOR - 1e-9
    assert ankle[..., 1].min() >= FLOOR + 0.02
    # the feet keep up with the pelvis
    hip_ankle = np.linalg.norm((sol.hip - ankle)[..., [0, 2]], axis=-1)
    assert hip_ankle[120:].mean() < 0.3
    assert hip_ankle.max() < 0.8


def test_walking_feet_leave_and_meet_the_floor_without_a_jolt(geom):
    """The swing's arc has no slope at lift-off and landing: a frame into or before the end
    of a 0.45 s swing the ball is a few % of the arc's height up (sin(pi s) had it at 12 %)."""
    _, sol, _, _, _, _ = _run(geom, _walk(geom, 480))
    y = sol.ball[..., 1] - FLOOR
    moved = np.r_[np.zeros((1, 2), bool), ~_planted(sol)]  # moved[i]: the ball moved into frame i
    swings = 0
    for k in range(2):
        for s in np.flatnonzero(~moved[:-1, k] & moved[1:, k]) + 1:
            still = np.flatnonzero(~moved[s:, k])
            if not len(still):
                continue  # cut off by the end of the walk
            arc = y[s - 1:s + still[0], k]  # planted before, then each frame of the swing to the landing
            assert arc[1] < 0.05 * arc.max() and arc[-2] < 0.05 * arc.max(), (k, s, arc[1], arc[-2], arc.max())
            swings += 1
    assert swings >= 10


def test_a_swing_re_timed_mid_air_goes_on_from_where_the_foot_was(geom):
    """A gait beat that re-times a swing in flight starts the new swing from the foot's place,
    lift and knee bend, with ``retime_velocity_keep`` of its velocity: the knee's extra bend
    used to restart from zero (a snap of up to 30 degrees mid-air) and the foot to stop dead."""
    p = NaturalLegParams()
    rules = _Rules(geom, p)
    st = _Avatar(started=True, vz=1.2)  # walking along +Z
    hips = [(0.09, 0.9, 0.0), (-0.09, 0.9, 0.0)]
    f = st.feet[0]
    f.x, f.z, f.yaw = 0.1, -0.3, 0.0
    rules._start_swing(f, 0.0, 1.2)
    t = 0.45 * f.dur
    x0, z0, _, lift0, s0 = rules._swing_pose(0, f, st, t, hips, 0.0)
    bend0 = rules._swing_bend(f, s0)
    vx0, vz0 = rules._swing_velocity(0, f, st, t, hips, 0.0)
    assert bend0 > 0.9 and lift0 > 0.03 and vz0 > 1.0
    rules._gait_swing(0, f, st, t, hips, 0.0, 1.2, t + 0.25)
    x1, z1, _, lift1, s1 = rules._swing_pose(0, f, st, t, hips, 0.0)
    assert s1 == 0.0
    assert (x1, z1, lift1) == pytest.approx((x0, z0, lift0), abs=1e-12)
    assert rules._swing_bend(f, s1) == pytest.approx(bend0, abs=1e-12)
    vx1, vz1 = rules._swing_velocity(0, f, st, t + 1e-9, hips, 0.0)
    assert (vx1, vz1) == pytest.approx((p.retime_velocity_keep * vx0, p.retime_velocity_keep * vz0), rel=1e-3, abs=1e-6)
    # and it still lands where the new swing aims, on time
    tx, tz, _ = rules._swing_target(0, f, st, t + 0.25, hips, 0.0)
    assert rules._swing_pose(0, f, st, t + 0.25, hips, 0.0)[:2] == pytest.approx((tx, tz), abs=1e-12)


def test_the_gait_posture_follows_the_walking_speed_not_its_wobble_within_a_step(geom):
    """The knees' heading (out when still, straight ahead at gait speed) and the least knee
    bend follow the pelvis speed; within each step a pelvis speeds up and slows down (here
    0.25-0.55 m/s at 2 Hz), and followed directly that wobble made the knees jerk. The speed
    smoothed once more (``gait_ramp_tau_s`` 0.1 s) takes the wobble of the knees' heading down
    as a first-order filter does at 2 Hz, to 1 / sqrt(1 + (2 pi 2 Hz 0.1 s)^2) = 0.62 of it,
    around the same mean."""
    def knee_heading(tau):
        rules = _Rules(geom, dataclasses.replace(NaturalLegParams(), gait_ramp_tau_s=tau))
        st = _Avatar()
        out = []
        z = 0.0
        for i in range(360):  # 3 s at 120 Hz
            t = i / 120
            z += (0.4 + 0.15 * np.sin(2 * np.pi * 2.0 * t)) / 120
            hips = [(0.09, 0.85, z), (-0.09, 0.85, z)]
            targets, _, _ = rules.tick(st, t, 0.0, z, hips, 0.0, 1.0, FLOOR, -1)
            out.append(targets[4] - targets[3])  # the left knee's heading off its foot's (rad)
        return np.array(out[240:])  # the last second: filters settled
    raw, smooth = knee_heading(0.0), knee_heading(NaturalLegParams().gait_ramp_tau_s)
    assert np.ptp(raw) > np.radians(1.0)
    assert np.ptp(smooth) < 0.7 * np.ptp(raw), (np.degrees(np.ptp(smooth)), np.degrees(np.ptp(raw)))
    assert abs(smooth.mean() - raw.mean()) < np.radians(0.5)


def _landings(geom, pos, after_s, **params):
    """Solve the pelvis path pos (60 Hz, facing +Z) with the given parameters: (solution,
    times, the (frame, foot) of each landing after ``after_s``)."""
    n = len(pos)
    t = np.arange(n) * DT
    legs = NaturalLegs(geom, dataclasses.replace(NaturalLegParams(), **params))
    sol, _, _ = legs.solve_sequence(axis_rotation("y", np.zeros(n)), pos, FLOOR, t, np.full(n, -1))
    moving = ~_planted(sol)
    lands = [(i + 1, k) for k in range(2) for i in range(1, n - 1)
             if moving[i - 1, k] and not moving[i, k] and t[i + 1] > after_s]
    assert len(lands) >= 8
    return sol, t, lands


def _walk_landings(geom, **params):
    """Landings after the first 2 s of a 1.2 m/s walk: (how long before the next bob minimum
    (s), the ball's sideways distance from the pelvis (m)) of each."""
    pos = _walk(geom, 480)
    sol, t, lands = _landings(geom, pos, 2.0, **params)
    before = np.array([(0.25 - t[i]) % 0.5 for i, _ in lands])  # the bob's minima: t = 0.25 + 0.5 j
    before = np.where(before < 0.25, before, before - 0.5)
    side = np.array([abs(sol.ball[i, k, 0] - pos[i, 0]) for i, k in lands])
    return before, side


def test_walking_feet_land_before_the_hips_are_lowest(geom):
    early = NaturalLegParams().walk_land_early_s
    before, _ = _walk_landings(geom)
    late, _ = _walk_landings(geom, walk_land_early_s=0.0)
    assert before.mean() > 0.0  # heel strike, then the hips reach their low in double support
    assert before.mean() - late.mean() > 0.6 * early


def test_walking_landings_do_not_extrapolate_the_sway(geom):
    _, side = _walk_landings(geom)
    _, side_whole = _walk_landings(geom, land_sway_weight=1.0)
    assert side_whole.mean() - side.mean() > 0.005  # the whole sway throws the feet outwards


def _run_landings_ahead(geom, **params):
    """How far ahead of its hip each foot lands after the first 2.5 s of a 2.6 m/s run
    whose hips bob with a 0.36 s step period (m)."""
    n, period = 420, 0.36
    t = np.arange(n) * DT
    pos = np.tile(_root0(geom), (n, 1))
    pos[:, 2] += np.cumsum(2.6 * np.clip(t / 0.6, 0, 1)) * DT
    pos[:, 1] += 0.03 * np.cos(2 * np.pi * t / period) - 0.06 * geom.standing_hip_height
    pos[:, 0] += 0.02 * np.cos(np.pi * t / period)
    sol, _, lands = _landings(geom, pos, 2.5, **params)
    return np.array([sol.ball[i, k, 2] - sol.hip[i, k, 2] for i, k in lands])


def test_running_feet_land_ahead_of_the_hips(geom):
    p = NaturalLegParams()
    ahead = _run_landings_ahead(geom)
    under = _run_landings_ahead(geom, run_land_frac=0.0)
    assert ahead.mean() - under.mean() > 0.5 * p.run_land_frac * 0.36 * 2.6


def _knee_bend_deg(geom, sol):
    """(F, 2) angle between thigh and shank (0: in line, the straight leg)."""
    thigh = sol.knee - sol.hip
    shank = _ankles(geom, sol) - sol.knee
    cos = np.sum(thigh * shank, -1) / np.linalg.norm(thigh, axis=-1) / np.linalg.norm(shank, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_standing_tall_the_legs_go_straight_on_flat_or_lifted_heels(geom):
    # the rest skeleton stands with its knees a little bent; hips as high as the straight
    # leg reaches the flat foot, or a little higher: straight legs (no forward knee bend),
    # balls on the floor, a leg short of the flat foot lifting its heel instead
    legs, sol, _, _, _, _ = _run(geom, np.tile(_root0(geom), (60, 1)))
    assert _knee_bend_deg(geom, sol).min() > 10.0
    dims = legs._rules.dims
    straight = float(dims.thigh_len[0] + dims.shank_len[0])
    tall = straight - float(np.linalg.norm(sol.hip[0, 0] - _ankles(geom, sol)[0, 0]))  # about 1 cm
    heel = []
    for rise in (tall, tall + 0.01, tall + 0.02):
        pos = np.tile(_root0(geom), (60, 1))
        pos[:, 1] += rise
        _, sol, _, _, _, _ = _run(geom, pos)
        assert _knee_bend_deg(geom, sol).max() < 3.0, rise
        assert np.abs(sol.ball[..., 1] - FLOOR).max() < 1e-3
        heel.append(_ankles(geom, sol)[:, :, 1].mean())
    assert heel[0] < heel[1] < heel[2]


def test_walking_knees_keep_their_gait_bend(geom):
    legs, sol, _, _, _, _ = _run(geom, _walk(geom))
    bend = _knee_bend_deg(geom, sol)[120:]  # at walking speed
    p = legs.params
    assert bend.min() > p.gait_knee_bend_deg - 0.5
    assert bend.max() >= p.gait_knee_bend_deg + 0.5 * p.swing_knee_bend_deg  # more while a foot swings


def test_turning_in_place_steps_to_the_new_heading(geom):
    n = 240
    yaw = np.radians(np.clip(np.arange(n) * DT / 1.5, 0, 1) * 90.0)
    pos = np.tile(_root0(geom), (n, 1))
    _, sol, _, _, _, _ = _run(geom, pos, yaw=yaw)
    assert np.any(~_planted(sol))
    # at the end the feet point roughly along the new heading
    foot_fwd = sol.lower_rot[-1] @ sol.local[-1, :, 2] @ np.array([0.0, 0.0, 1.0])
    heading = np.degrees(np.arctan2(foot_fwd[:, 0], foot_fwd[:, 2]))
    assert np.all(np.abs(heading - 90.0) < 30.0)  # step_turn_deg


def test_slow_crouch_keeps_feet_planted_bends_knees_without_pops(geom):
    n = 300
    t = np.arange(n) * DT
    drop = 0.35 * 0.5 * (1 - np.cos(np.pi * np.clip(t / 4.0, 0, 1)))
    pos = np.tile(_root0(geom), (n, 1))
    pos[:, 1] -= drop
    pos[:, 2] -= 0.4 * drop  # hips go back, as in a squat
    _, sol, posture, _, _, _ = _run(geom, pos)
    assert np.abs(np.diff(sol.ball, axis=0)).max() < 1e-9
    flex = np.degrees(np.arccos(np.clip((np.trace(sol.local[:, :, 1], axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    assert flex[-1].min() > 60.0 and flex[0].max() < 10.0
    assert np.all(posture != Posture.KNEE_ON_GROUND)
    assert posture[-1] == Posture.KNEE_BENDING
    steps = rotation_steps_deg(sol.local.reshape(n, 12, 3, 3))
    hip_step = np.abs(np.diff(pos[:, 1]))
    # per-step rotation change scales with the step of the hips (deg per mm, bounded)
    assert np.all(steps.max(axis=1) <= 1.0 + 600.0 * hip_step)
    assert _ankles(geom, sol)[..., 1].min() > FLOOR + 0.02
    assert sol.knee[..., 1].min() > FLOOR + 0.05


def _deep_drop(geom, n=300, depth=0.45):
    t = np.arange(n) * DT
    drop = depth * 0.5 * (1 - np.cos(np.pi * np.clip(t / 2.0, 0, 1)))
    pos = np.tile(_root0(geom), (n, 1))
    pos[:, 1] -= drop
    return pos


def test_deep_drop_medical_context_puts_both_knees_down(geom):
    pos = _deep_drop(geom)
    _, sol, posture, style, _, _ = _run(geom, pos, ctx=int(KneelStyle.MEDICAL))
    assert posture[-1] == Posture.KNEE_ON_GROUND and style[-1] == KneelStyle.MEDICAL
    assert np.all(np.abs(sol.knee[-1, :, 1] - (FLOOR + 0.05)) < 0.02)
    # shanks lie back along the floor behind the knees
    ankle = _ankles(geom, sol)[-1]
    assert np.all(ankle[:, 2] < sol.knee[-1, :, 2] - 0.2)
    assert np.all(ankle[:, 1] < 0.2)
    np.testing.assert_allclose(sol.root_pos, pos)


def test_deep_drop_firing_context_puts_one_knee_down_other_foot_planted(geom):
    pos = _deep_drop(geom)
    _, sol, posture, style, _, _ = _run(geom, pos, ctx=int(KneelStyle.FIRING))
    assert posture[-1] == Posture.KNEE_ON_GROUND and style[-1] == KneelStyle.FIRING
    knee_y = sol.knee[-1, :, 1]
    assert knee_y[1] < FLOOR + 0.07  # the right knee by default
    assert knee_y[0] > FLOOR + 0.25  # the left knee stays up
    assert abs(sol.ball[-1, 0, 1] - FLOOR) < 1e-3  # its foot is on the floor
    assert np.linalg.norm(np.diff(sol.ball[-30:, 0], axis=0), axis=-1).max() < 1e-9  # and planted
    assert sol.ball[-1, 0, 2] > sol.hip[-1, 0, 2] + 0.15  # in front of the hip


def test_kneel_blends_without_pops(geom):
    n = 400
    t = np.arange(n) * DT
    drop = 0.45 * np.clip(np.sin(np.pi * t / (n * DT)) * 1.6, 0, 1)  # down, hold, up
    pos = np.tile(_root0(geom), (n, 1))
    pos[:, 1] -= drop
    for ctx in (KneelStyle.MEDICAL, KneelStyle.FIRING):
        _, sol, posture, _, _, _ = _run(geom, pos, ctx=int(ctx))
        assert np.any(posture == Posture.KNEE_ON_GROUND) and posture[-1] != Posture.KNEE_ON_GROUND
        steps = rotation_steps_deg(sol.local.reshape(n, 12, 3, 3))
        # blended over blend_s = 0.2 s with a smoothstep (peak rate 1.5 / blend_s): a 90 degree
        # change turns at most 90 * 1.5 * DT / 0.2 = 11.25 degrees per 1/60 s tick, no snap
        assert steps.max() < 11.5
        # the ankle swings back behind the knee (about 0.5 m) over blend_s: at most
        # 0.5 * 1.5 * DT / 0.2 = 6.3 cm per tick
        assert np.linalg.norm(np.diff(_ankles(geom, sol), axis=0), axis=-1).max() < 0.07


def test_sequence_equals_tick_by_tick(geom):
    rng = np.random.default_rng(5)
    n = 300
    pos = _walk(geom, n)
    pos[150:, 1] -= np.linspace(0, 0.45, n - 150)
    yaw = np.cumsum(rng.normal(0, 0.01, n))
    rot = axis_rotation("y", yaw)
    ctx = np.where(np.arange(n) > 200, int(KneelStyle.FIRING), -1)
    t = np.arange(n) * DT
    seq = NaturalLegs(geom)
    s_sol, s_post, s_style = seq.solve_sequence(rot, pos, FLOOR, t, ctx)
    tick = NaturalLegs(geom)
    tick.reset(1)
    for i in range(n):
        sol, post, style = tick.solve(rot[i:i + 1], pos[i:i + 1], FLOOR, t[i:i + 1], ctx[i:i + 1])
        np.testing.assert_allclose(sol.local[0], s_sol.local[i], atol=1e-12)
        np.testing.assert_allclose(sol.ball[0], s_sol.ball[i], atol=1e-12)
        assert post[0] == s_post[i] and style[0] == s_style[i]


def test_batch_of_avatars_is_independent(geom):
    n = 120
    a, b = _walk(geom, n), _deep_drop(geom, n)
    t = np.arange(n) * DT
    rot = axis_rotation("y", np.zeros(n))
    both = NaturalLegs(geom)
    both.reset(2)
    ref_a = NaturalLegs(geom).solve_sequence(rot, a, FLOOR, t, np.full(n, -1))[0]
    ref_b = NaturalLegs(geom).solve_sequence(rot, b, FLOOR, t, np.full(n, int(KneelStyle.MEDICAL)))[0]
    for i in range(n):
        sol, _, _ = both.solve(np.stack([rot[i], rot[i]]), np.stack([a[i], b[i]]), FLOOR, np.array([t[i], t[i]]),
                               np.array([-1, int(KneelStyle.MEDICAL)]))
        np.testing.assert_allclose(sol.local[0], ref_a.local[i], atol=1e-12)
        np.testing.assert_allclose(sol.local[1], ref_b.local[i], atol=1e-12)


def test_lying_face_down_lays_the_legs_on_the_floor(geom):
    n = 60
    rot = axis_rotation("x", np.full(n, np.radians(85.0)))  # face down, head towards +Z
    pos = np.tile([0.0, 0.12, 0.0], (n, 1))
    _, sol, posture, _, _, _ = _run(geom, pos, rot=rot)
    assert np.all(posture == Posture.KNEE_ON_GROUND)
    assert np.all(sol.knee[:, :, 1] < 0.1) and np.all(sol.knee[:, :, 1] > -0.01)
    assert np.all(sol.knee[:, :, 2] < -0.25)  # behind the hips


@pytest.mark.parametrize("seed", range(4))
def test_random_pelvis_paths_are_nan_free(geom, seed):
    rng = np.random.default_rng(seed)
    n = 400
    pos = np.cumsum(rng.normal(0, 0.03, (n, 3)), axis=0) + _root0(geom)
    pos[:, 1] = np.clip(pos[:, 1], -0.1, 1.4)
    rot = axis_rotation("y", np.cumsum(rng.normal(0, 0.1, n))) @ axis_rotation("x", rng.normal(0, 0.6, n))
    t = np.cumsum(rng.uniform(0, 2 * DT, n))
    t[rng.integers(0, n, 10)] = t[0]  # repeated / backwards timestamps
    ctx = rng.integers(-1, 2, n)
    legs = NaturalLegs(geom)
    sol, posture, style = legs.solve_sequence(rot, pos, FLOOR, t, ctx)
    for f in ("local", "ball", "knee", "thigh_rot", "lower_rot", "hip"):
        assert np.all(np.isfinite(getattr(sol, f)))
    assert set(np.unique(posture)) <= {0, 1, 2} and set(np.unique(style)) <= {0, 1}
    # rotations stay rotations
    det = np.linalg.det(sol.local)
    assert np.abs(det - 1).max() < 1e-6


def _knee_down_targets(n):
    """Targets of n poses, both legs knee down (kneel weight 1), and the pelvis over them."""
    from avatar_server.solvers.natural_legs_ik import LegTargets

    rng = np.random.default_rng(3)
    yaw = rng.normal(0, 0.3, (n, 2))
    tg = LegTargets(rng.normal(0, 0.2, (n, 2, 2)), np.zeros((n, 2)), yaw, yaw + 0.2, np.ones((n, 2)),
                    np.full((n, 2), 0.1))
    rot = axis_rotation("y", rng.normal(0, 0.3, n)) @ axis_rotation("x", rng.normal(0, 0.2, n))
    pos = np.tile([0.0, 0.45, 0.0], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    return tg, rot, pos


def test_knee_down_poses_alone_or_beside_a_standing_one_solve_the_same(geom):
    # all poses knee down skip the heel pitch; beside a foot-down pose they blend it away
    from dataclasses import fields

    from avatar_server.solvers.natural_legs import NaturalLegParams
    from avatar_server.solvers.natural_legs_ik import LegDims, LegTargets, solve_targets

    dims, p = LegDims(geom), NaturalLegParams()
    tg, rot, pos = _knee_down_targets(5)
    alone = solve_targets(dims, rot, pos, FLOOR, tg, p)
    mixed_tg = LegTargets(*[np.concatenate([getattr(tg, f.name), getattr(tg, f.name)[:1]]) for f in fields(tg)])
    mixed_tg.kneel[-1] = 0.0
    mixed = solve_targets(dims, np.concatenate([rot, rot[:1]]), np.concatenate([pos, pos[:1]]), FLOOR, mixed_tg, p)
    for f in ("local", "ball", "knee", "thigh_rot", "lower_rot", "hip"):
        np.testing.assert_allclose(getattr(mixed, f)[:5], getattr(alone, f), atol=1e-12, err_msg=f)


def test_toes_lie_flat_with_the_foot_heading(geom):
    # the toes' local rotation is taken from the foot's pitch: in the world they only turn about +Y
    pos = _walk(geom, 200)
    pos[100:, 1] -= np.linspace(0, 0.5, 100)  # and a crouch, the heels lifting
    _, sol, _, _, _, _ = _run(geom, pos, ctx=int(KneelStyle.FIRING))
    foot = sol.lower_rot @ sol.local[:, :, 2]
    toes = foot @ sol.local[:, :, 4]
    np.testing.assert_allclose(toes[..., 1, :], np.broadcast_to([0.0, 1.0, 0.0], toes.shape[:-2] + (3,)), atol=1e-12)
    assert np.abs(foot[..., 1, 2]).max() > 0.1  # some foot was pitched


def test_frame_with_the_default_x_hint_is_the_frame_with_x(geom):
    from avatar_server.solvers.natural_legs_ik import _frame

    y = np.random.default_rng(1).normal(size=(3, 7, 2))
    x = np.zeros((3, 1, 1))
    x[0] = 1.0
    np.testing.assert_allclose(_frame(None, y), _frame(x, y), atol=1e-15)
