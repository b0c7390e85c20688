"""The natural leg solver: planted feet that step when the pelvis moves or turns
away from them, crouching, and the medical and firing kneels chosen by context,
with blended state changes. The legs have no sensors: only the pelvis segment frame,
the floor height, the timestamps and the context go in.

The rules (parameters: :class:`NaturalLegParams`; what each bought: docs/solvers.md):

- **Root**: the root stays where the pelvis sensor puts it, always. Legs reach down to
  the feet by two-bone IK; a leg that cannot reach is as straight as it gets and points
  at its foot (a jump).
- **Least knee bend**: a leg extends to at most the hip-ankle distance of a knee bent by
  ``knee_bend_min_deg`` (0: thigh and shank in line, straighter than the rest skeleton,
  whose knees are bent by about 18 degrees) when the pelvis is still, rising linearly with
  the pelvis speed (the smoothed velocity's speed smoothed once more, ``gait_ramp_tau_s``,
  so the wobble within a step does not reach the knees; the knees' heading below follows
  the same) to ``gait_knee_bend_deg`` at ``gait_speed_m_s`` (people walk and run on
  bent knees), plus ``swing_knee_bend_deg`` x :func:`swing_arc` (swing progress) times that ramp on
  a swinging leg. A planted foot the leg cannot reach flat lifts its heel about the ball
  (toe-off) rather than the knee bending more: standing tall the legs are straight.
- **Planted feet**: each foot has a planted ball-of-foot position on the floor and a
  heading. While planted it does not move at all (no skating).
- **Neutral place** of a foot: under its hip at the rest stance (plus
  ``stance_forward_m``, ``stance_width_m``), turned with the body's heading (toes out by
  ``foot_out_deg``), shifted by the pelvis's smoothed horizontal velocity (time constant
  ``velocity_tau_s``) times ``land_lookahead_s``, at most ``land_ahead_max_m``.
- **Stepping** (standing only: hips above ``step_min_height`` of their standing height and
  not going down faster than ``step_max_drop_m_s``; or a leg overstretched beyond
  ``overstretch`` of the straight leg): above ``gait_speed_m_s`` a foot lifts only while
  the pelvis's sideways sway (fast minus slow velocity, ``sway_fast_tau_s``,
  ``sway_slow_tau_s``) moves away from it, which makes the feet alternate with the gait.
  A step starts when a planted ball is more than ``step_trigger_m`` from its neutral
  place (taken without look-ahead), or its heading is more than ``step_turn_deg`` off.
  One foot at a time: the one furthest off. The swing lasts
  ``swing_s`` minus ``swing_s_per_m_s`` per m/s of pelvis speed (at least
  ``swing_min_s``), follows a smooth arc (:func:`swing_arc`) ``lift_m`` + ``lift_per_m_s`` x speed high, and
  lands on the neutral place predicted for the landing time (re-predicted every tick),
  predicted with the smoothed velocity less ``1 - land_sway_weight`` of the sideways sway
  (the sway reverses every step: extrapolated whole it throws the landing outwards).
- **Gait phase** (above ``gait_speed_m_s``): the hips' vertical bob is tracked; a minimum
  counts once the hips rise ``bob_hyst_m`` above it after a descent from a maximum. The
  step period is a running estimate (gain ``period_gain``, start ``period_s``) of the
  intervals between minima within [``period_min_s``, ``period_max_s``]. At a minimum the
  foot the pelvis sways towards (sway beyond ``gait_sway_m_s``, else the feet alternate)
  is the landing foot (walking) or the stance foot (running, above ``run_speed_m_s``).
  Walking: the landing foot, if still swinging, lands within ``swing_catch_s``; the
  other swings to land ``walk_land_early_s`` before the next predicted minimum (the heel
  strikes before the hips are lowest, in double support), ``gait_land_frac`` periods of
  velocity ahead of neutral. Running: the stance foot lifts to land ``run_land_early_s``
  before the minimum after next, the other lands that long before the next one, both
  ``run_land_frac`` periods ahead. The steps of the next predicted minimum are taken
  ``beat_lead_s`` after it (the detection comes later; a detection that agrees changes
  nothing, one that disagrees re-times the swings from where the feet are, their lift and
  knee bend carried on from where they were and ``retime_velocity_keep`` of the foot's
  velocity kept). In gait only
  these steps and an overstretched leg (``gait_overstretch``) step; without a minimum for
  ``gait_hold_periods`` periods the trigger rules above take over again.
- **Crouch**: the feet stay planted and the knees bend by IK towards the feet's
  direction, ``knee_out_deg`` outwards when the pelvis is still, ``gait_knee_out_deg`` at
  ``gait_speed_m_s`` and above (linear in the speed in between); the feet stay flat until
  the ankle's dorsiflexion reaches ``dorsi_max_deg``, then the heel rises about the ball
  (also when the leg cannot reach the flat foot: toe-off), at most ``heel_pitch_max_deg``.
- **Knee down** (a leg's kneel weight 1): the knee rests on the floor
  (``knee_contact_m``) a thigh's length from the hip, the shank lies back along the
  floor, toes tucked (``kneel_toe_pitch_deg``). Entered when the hips are low enough for
  a knee to reach the floor (within ``kneel_margin_m``) and either the context asks for
  a kneel, or the pelvis is tilted beyond ``lie_tilt_deg`` (lying, crawling), or the
  crouch IK would put a knee into the floor with the hip at least ``kneel_hip_ahead_m``
  in front of that ankle (a squat or a sit has the hips behind the feet). Left when the hips rise more than
  ``rise_exit_m`` above their lowest since the pelvis came upright (below
  ``lie_exit_tilt_deg``), or get too high for the knees to reach the floor.
- **Kneel style**: the context's (MEDICAL: both knees; FIRING: one knee, the rear
  foot's, right when level, the other foot stepping to ``firing_front`` thigh lengths
  in front of its hip). Without context: the geometry's (lying and crawling: both;
  one knee forced into the floor: that knee, FIRING, the other foot stays planted;
  both: MEDICAL).
- **Blending**: the kneel weight of each leg moves between 0 and 1 in ``blend_s``
  (smoothstep); targets (ankle, knee direction, foot angles) are blended, not rotations,
  so the IK legs stay whole and continuous. Steps are continuous by construction.

Posture reported: KNEE_ON_GROUND while a knee is down, KNEE_BENDING while the hips
are below ``crouch_height`` of their standing height, STANDING otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .legs import LegGeometry, LegSolution
from .natural_legs_ik import LegDims, LegTargets, body_yaw, hips_world, solve_targets
from .pose import KneelStyle, Posture

NO_CONTEXT = -1
_STANDING, _KNEE_BENDING, _KNEE_ON_GROUND = (int(Posture.STANDING), int(Posture.KNEE_BENDING),
                                             int(Posture.KNEE_ON_GROUND))


@dataclass(frozen=True)
class NaturalLegParams:
    """Named parameters of the natural leg rules (documented in docs/solvers.md)."""

    # stance and neutral foot place
    stance_forward_m: float = 0.05  # ball forward of its rest place under the hip, heading frame (m)
    stance_width_m: float = 0.0  # ball outward of its rest place (m)
    foot_out_deg: float = 5.0  # toes turned out from the body's heading (deg)
    knee_out_deg: float = 20.0  # knees point this much outward of the foot's heading, standing still (deg)
    gait_knee_out_deg: float = 0.0  # ... at gait speed and above (deg; in between: by speed)
    knee_bend_min_deg: float = 0.0  # least knee bend standing still: 0 lets the leg go straight (deg)
    gait_knee_bend_deg: float = 24.0  # least knee bend at gait speed and above (deg; by speed in between)
    swing_knee_bend_deg: float = 30.0  # extra least bend at mid-swing (deg, times the same speed ramp)
    # velocity prediction
    velocity_tau_s: float = 0.10  # time constant of the smoothed pelvis velocity (s)
    gait_ramp_tau_s: float = 0.10  # ... and of its speed smoothed once more, which sets the speed-dependent posture (s)
    land_lookahead_s: float = 0.15  # a step lands where the pelvis velocity carries neutral this long ahead (s)
    land_ahead_max_m: float = 0.35  # at most this far ahead (m)
    land_sway_weight: float = 0.5  # weight of the sideways sway (fast - slow velocity) in the landing velocity
    # gait phase from the pelvis's sideways sway
    gait_speed_m_s: float = 0.6  # above this pelvis speed the feet step with the gait (bob and sway)
    sway_fast_tau_s: float = 0.05  # time constant of the fast pelvis velocity (s)
    sway_slow_tau_s: float = 0.50  # ... and of the slow one; sway velocity = fast - slow
    # stepping
    step_trigger_m: float = 0.20  # planted ball this far from neutral starts a step (m)
    step_turn_deg: float = 30.0  # planted heading this far off the body's starts a step (deg)
    overstretch: float = 1.05  # hip to flat-foot ankle beyond this fraction of the straight leg starts a step
    step_min_height: float = 0.70  # no new steps with the hips below this fraction of standing height
    step_max_drop_m_s: float = 0.25  # ... nor while the hips go down faster than this (sitting, crouching) (m/s)
    swing_s: float = 0.35  # swing duration when slow (s)
    swing_s_per_m_s: float = 0.06  # swing shortens by this per m/s of pelvis speed (s per m/s)
    swing_min_s: float = 0.20  # shortest swing (s)
    lift_m: float = 0.04  # swing arc height when slow (m)
    lift_per_m_s: float = 0.03  # extra arc height per m/s (m per m/s)
    # gait phase from the pelvis's vertical bob
    bob_hyst_m: float = 0.003  # a bob minimum is taken once the hips rise this much above their low (m)
    period_s: float = 0.55  # step period (one foot's landing to the other's) before any is measured (s)
    period_min_s: float = 0.25  # measured step periods outside these bounds are ignored (s)
    period_max_s: float = 1.0
    period_gain: float = 0.5  # weight of a newly measured period in the running estimate
    gait_sway_m_s: float = 0.03  # sideways sway at the bob minimum weaker than this: the feet just alternate (m/s)
    gait_land_frac: float = 0.5  # a gait step lands this many step periods of velocity ahead of neutral
    run_speed_m_s: float = 1.6  # above this speed the minimum is mid-stance (running): that foot lifts next
    run_land_frac: float = 0.15  # running: the step lands this many periods of velocity ahead of neutral
    run_land_early_s: float = 0.18  # running: the swinging foot lands this long before the next minimum (s)
    walk_land_early_s: float = 0.05  # walking: the swinging foot lands this long before the next minimum (s)
    gait_hold_periods: float = 1.5  # without a bob minimum for this many periods, stepping falls back to triggers
    swing_catch_s: float = 0.08  # a gait foot still swinging when it should have landed lands within this (s)
    retime_velocity_keep: float = 0.5  # a re-timed swing starts with this fraction of the foot's velocity
    beat_lead_s: float = 0.0  # the steps of a predicted minimum are taken this long after it (s)
    gait_overstretch: float = 1.05  # while in gait, only a leg overstretched beyond this fraction steps off-beat
    # crouch
    crouch_height: float = 0.80  # hips below this fraction of standing height report KNEE_BENDING
    dorsi_max_deg: float = 25.0  # ankle dorsiflexion beyond rest before the heel rises (deg)
    heel_pitch_max_deg: float = 60.0  # highest heel lift (deg of foot pitch)
    # kneeling
    knee_contact_m: float = 0.05  # knee joint centre height when the knee is on the floor (m)
    kneel_margin_m: float = 0.05  # a knee can go down when the hips are within thigh + contact + this (m)
    kneel_hip_ahead_m: float = 0.10  # no context: a knee is forced down only with its hip this far before the ankle (m)
    rise_exit_m: float = 0.06  # hips rising this much above their kneeling low leave the kneel (m)
    lie_tilt_deg: float = 60.0  # pelvis tilted beyond this with low hips: lying or crawling (deg)
    lie_exit_tilt_deg: float = 40.0  # tilt below which the hips count as upright again (deg)
    kneel_toe_pitch_deg: float = 70.0  # foot pitch with the toes tucked under, knee down (deg)
    kneel_knee_forward: float = 0.3  # weight of the body's forward in the kneeling knee's direction
    stagger_m: float = 0.12  # feet staggered more than this (along the heading): the rear knee goes down
    firing_front: float = 0.9  # firing kneel: the front ball this many thigh lengths ahead of its hip
    # blending
    blend_s: float = 0.20  # time to blend between foot-down and knee-down (s)


@dataclass(slots=True)
class _Foot:
    x: float = 0.0
    z: float = 0.0
    yaw: float = 0.0
    swing: bool = False
    t0: float = 0.0
    dur: float = 0.4
    sx: float = 0.0
    sz: float = 0.0
    syaw: float = 0.0
    height: float = 0.0
    fixed: tuple[float, float, float] | None = None  # fixed swing target (x, z, yaw), else neutral
    ahead: float = 0.0  # landing look-ahead (s of velocity) beyond the landing time
    slift: float = 0.0  # lift at the swing's start (a re-timed swing)
    sbend: float = 0.0  # extra knee-bend factor (0..1, of swing_knee_bend_deg) at the swing's start (re-timed)
    vx0: float = 0.0  # horizontal velocity kept at the swing's start (a re-timed swing; m/s)
    vz0: float = 0.0
    down: bool = False  # knee-down state
    w: float = 0.0  # kneel weight (linear ramp; smoothstep applied on output)


@dataclass(slots=True)
class _Avatar:
    started: bool = False
    t: float = 0.0
    px: float = 0.0
    pz: float = 0.0
    vx: float = 0.0
    vz: float = 0.0
    vy: float = 0.0  # smoothed vertical velocity of the hips
    hy: float = 0.0
    fx: float = 0.0  # fast velocity
    fz: float = 0.0
    sx: float = 0.0  # slow velocity
    sz: float = 0.0
    feet: tuple[_Foot, _Foot] = field(default_factory=lambda: (_Foot(), _Foot()))
    style: int = int(KneelStyle.MEDICAL)
    low_h: float = 0.0
    lying: bool = False
    # vertical bob tracker
    bob_desc: bool = True
    bob_low: float = 0.0
    bob_t_low: float = 0.0
    bob_sway_low: float = 0.0
    bob_high: float = 0.0
    last_min_t: float = -1e9
    period: float = 0.0
    last_stance: int = -1
    beat_t: float = 0.0  # predicted time of the next bob minimum
    beat_done: bool = True  # its steps were taken already
    gait_v: float = 0.0  # the pelvis speed smoothed once more (gait_ramp_tau_s; m/s)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def swing_arc(s: float) -> float:
    """The swing's lift and extra knee bend over its progress s (0 at lift-off, 1 at
    landing): sin^2(pi s), 1 at mid-swing. Its slope is 0 at both ends, so a foot leaves
    and meets the floor without a jolt (sin(pi s) rose at pi per swing: knees and ankles
    jerked 4 % more over the dev clips)."""
    a = math.sin(math.pi * min(max(s, 0.0), 1.0))
    return a * a


class _Rules:
    """The per-avatar state machine of one skeleton: pure Python scalars, one tick at a time."""

    def __init__(self, geom: LegGeometry, p: NaturalLegParams) -> None:
        if geom.batched:
            raise ValueError("_Rules holds one skeleton's constants: build one per skeleton of a batch")
        self.p = p
        dims = LegDims(geom)
        self.dims = dims
        self.u = [float(x) for x in dims.thigh_len]
        self.lo = [float(x) for x in dims.shank_len]
        self.leg_len = [float(x) / 0.995 for x in dims.reach]  # rest-shape hip-ankle distance
        h2b = dims.hip_to_ball_rest
        side = (1.0, -1.0)
        self.stance = [(float(h2b[k, 0]) + side[k] * p.stance_width_m, float(h2b[k, 2]) + p.stance_forward_m)
                       for k in range(2)]
        self.a2b = [tuple(float(c) for c in geom.ankle_to_ball[k]) for k in range(2)]
        self.out = [math.radians(p.foot_out_deg) * side[k] for k in range(2)]
        self.kout = [math.radians(p.knee_out_deg) * side[k] for k in range(2)]
        self.kout_gait = [math.radians(p.gait_knee_out_deg) * side[k] for k in range(2)]
        self.stand_h = geom.standing_hip_height
        self.kneel_h = min(self.u) + p.knee_contact_m + p.kneel_margin_m
        self.lie_cos = math.cos(math.radians(p.lie_tilt_deg))
        self.lie_exit_cos = math.cos(math.radians(p.lie_exit_tilt_deg))
        self.turn = math.radians(p.step_turn_deg)
        self.bend0 = math.radians(p.knee_bend_min_deg)
        self.bend1 = math.radians(p.gait_knee_bend_deg)
        self.bend_swing = math.radians(p.swing_knee_bend_deg)
        # per-tick constants, each the expression the tick used to evaluate
        self.tau_v, self.tau_fast, self.tau_slow = (max(p.velocity_tau_s, 1e-6), max(p.sway_fast_tau_s, 1e-6),
                                                    max(p.sway_slow_tau_s, 1e-6))
        self.tau_ramp = max(p.gait_ramp_tau_s, 1e-6)
        self.blend = max(p.blend_s, 1e-6)
        self.gait_div = max(p.gait_speed_m_s, 1e-6)
        self.sway_off = 1.0 - p.land_sway_weight
        self.bend_d = self.bend1 - self.bend0
        self.kout_d = [self.kout_gait[k] - self.kout[k] for k in range(2)]
        self.exit_h = self.kneel_h + p.rise_exit_m
        self.crouch_h = p.crouch_height * self.stand_h
        self.step_h = p.step_min_height * self.stand_h
        self.turn_div = max(self.turn, 1e-6)
        self._dt_alphas = (None, 0.0, 0.0, 0.0, 0.0)  # (dt, velocity, fast, slow, ramp weights) of the last dt

    # -- geometry helpers (scalar)
    def _neutral(self, k: int, hip, yaw: float, vx: float, vz: float, ahead_s: float) -> tuple[float, float, float]:
        c, s = math.cos(yaw), math.sin(yaw)
        lx, lz = self.stance[k]
        x = hip[0] + c * lx + s * lz
        z = hip[2] - s * lx + c * lz
        dx, dz = vx * ahead_s, vz * ahead_s
        d = math.hypot(dx, dz)
        cap = self.p.land_ahead_max_m
        if d > cap:
            dx, dz = dx * cap / d, dz * cap / d
        return x + dx, z + dz, _wrap(yaw + self.out[k])

    def _ankle(self, k: int, f: _Foot, floor_y: float) -> tuple[float, float, float]:
        ax, ay, az = self.a2b[k]
        c, s = math.cos(f.yaw), math.sin(f.yaw)
        return f.x - (c * ax + s * az), floor_y + self.dims.ball_height - ay, f.z - (-s * ax + c * az)

    def _knee_height(self, k: int, hip, f: _Foot, floor_y: float) -> float:
        """Height of the crouch-IK knee (flat foot) for a planted foot."""
        ax, ay, az = self._ankle(k, f, floor_y)
        ex, ey, ez = ax - hip[0], ay - hip[1], az - hip[2]
        d0 = math.sqrt(ex * ex + ey * ey + ez * ez)
        u, lo = self.u[k], self.lo[k]
        d = min(max(d0, abs(u - lo) + 1e-6), u + lo - 1e-6)
        if d0 < 1e-9:
            return hip[1]
        ex, ey, ez = ex / d0, ey / d0, ez / d0
        a = (u * u - lo * lo + d * d) / (2 * d)
        h = math.sqrt(max(u * u - a * a, 0.0))
        ky = f.yaw + self.kout[k]
        px, pz = math.sin(ky), math.cos(ky)
        dot = px * ex + pz * ez
        nx, ny, nz = px - dot * ex, -dot * ey, pz - dot * ez
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-9:
            return hip[1] + a * ey
        return hip[1] + a * ey + h * ny / nn

    def _hip_ahead(self, k: int, hip, f: _Foot, floor_y: float) -> float:
        """How far the hip is ahead of the planted ankle along the foot's heading (m)."""
        ax, _, az = self._ankle(k, f, floor_y)
        return (hip[0] - ax) * math.sin(f.yaw) + (hip[2] - az) * math.cos(f.yaw)

    def _plant_neutral(self, k: int, f: _Foot, hip, yaw: float) -> None:
        f.x, f.z, f.yaw = self._neutral(k, hip, yaw, 0.0, 0.0, 0.0)
        f.swing = False
        f.fixed = None

    def _swing_target(self, k: int, f: _Foot, st: _Avatar, t: float, hips, yaw: float):
        """Where a swinging foot lands, as predicted at time t: (bx, bz, yaw)."""
        if f.fixed is not None:
            return f.fixed
        w = self.sway_off * self._sway(st, yaw)  # the sway reverses before the landing: not extrapolated
        return self._neutral(k, hips[k], yaw, st.vx - w * math.cos(yaw), st.vz + w * math.sin(yaw),
                             max(f.dur - (t - f.t0), 0.0) + f.ahead)

    def _swing_pose(self, k: int, f: _Foot, st: _Avatar, t: float, hips, yaw: float, target=None):
        """Where a swinging foot is at time t: (bx, bz, yaw, lift, progress); ``target``: its
        landing place as :meth:`_swing_target` predicts it at t, if the caller has it."""
        s = (t - f.t0) / f.dur
        tx, tz, tyaw = self._swing_target(k, f, st, t, hips, yaw) if target is None else target
        if s >= 1.0:
            return tx, tz, tyaw, 0.0, s
        e = _smooth(s)
        lift = f.slift * (1.0 - e) + f.height * swing_arc(s)
        x, z = f.sx + (tx - f.sx) * e, f.sz + (tz - f.sz) * e
        if f.vx0 or f.vz0:  # the kept velocity: the cubic Hermite basis s (1 - s)^2, slope 1 at 0, gone at 1
            h = f.dur * s * (1.0 - s) * (1.0 - s)
            x, z = x + f.vx0 * h, z + f.vz0 * h
        return x, z, f.syaw + _wrap(tyaw - f.syaw) * e, lift, s

    @staticmethod
    def _swing_bend(f: _Foot, s: float) -> float:
        """The swing's extra knee-bend factor (0..1, of swing_knee_bend_deg) at progress s < 1: the
        arc's, plus a re-timed swing's bend at its start fading as the foot goes (a swing re-timed
        to land at once has no new arc, see _gait_swing)."""
        arc = swing_arc(s) if f.height > 0.0 else 0.0
        if f.sbend:
            return min(f.sbend * (1.0 - _smooth(s)) + arc, 1.0)
        return arc

    def _swing_velocity(self, k: int, f: _Foot, st: _Avatar, t: float, hips, yaw: float,
                        target=None) -> tuple[float, float]:
        """A swinging foot's horizontal velocity (m/s) along its path at time t (progress in (0, 1)),
        with its landing place as predicted now (``target``, if the caller has it)."""
        s = (t - f.t0) / f.dur
        tx, tz, _ = self._swing_target(k, f, st, t, hips, yaw) if target is None else target
        de = 6.0 * s * (1.0 - s) / f.dur  # d smoothstep / dt
        dh = (1.0 - s) * (1.0 - 3.0 * s)  # d (dur s (1 - s)^2) / dt
        return (tx - f.sx) * de + f.vx0 * dh, (tz - f.sz) * de + f.vz0 * dh

    def _gait_swing(self, k: int, f: _Foot, st: _Avatar, t: float, hips, yaw: float, speed: float,
                    land: float) -> None:
        """Swing (or re-time a swinging) foot to land at time ``land`` on the gait's landing place."""
        p = self.p
        slift = sbend = vx = vz = 0.0
        if f.swing:
            # re-timed: from where the foot is, its lift and knee bend carried on (the new swing's
            # start fades them out; restarted from zero the knee snapped straight mid-air) and
            # part of its velocity kept (the old velocity aims at the old landing place)
            target = self._swing_target(k, f, st, t, hips, yaw)
            bx, bz, fy, lift, s = self._swing_pose(k, f, st, t, hips, yaw, target)
            if s >= 1.0:
                return
            if s > 0.0:
                sbend = self._swing_bend(f, s)
                vx, vz = self._swing_velocity(k, f, st, t, hips, yaw, target)
            f.x, f.z, f.yaw = bx, bz, fy
            slift = lift
        frac = p.run_land_frac if speed > p.run_speed_m_s else p.gait_land_frac
        self._start_swing(f, t, speed, dur=max(land - t, p.swing_catch_s),
                          ahead=max(frac * st.period - (t - st.last_min_t), 0.0) if land <= t else frac * st.period)
        f.slift = slift
        f.sbend = sbend
        f.vx0, f.vz0 = vx * p.retime_velocity_keep, vz * p.retime_velocity_keep
        if slift > 0.0:
            f.height = 0.0 if land - t < 0.5 * p.swing_min_s else f.height

    def _start_swing(self, f: _Foot, t: float, speed: float, fixed=None, dur: float | None = None,
                     ahead: float | None = None) -> None:
        p = self.p
        f.swing = True
        f.t0 = t
        f.dur = max(p.swing_min_s, p.swing_s - p.swing_s_per_m_s * speed) if dur is None else dur
        f.ahead = p.land_lookahead_s if ahead is None else ahead
        f.slift = f.sbend = f.vx0 = f.vz0 = 0.0
        f.sx, f.sz, f.syaw = f.x, f.z, f.yaw
        f.height = p.lift_m + p.lift_per_m_s * speed
        f.fixed = fixed

    # -- one tick
    def tick(self, st: _Avatar, t: float, root_x: float, root_z: float, hips, yaw: float, up_cos: float,
             floor_y: float, ctx: int) -> tuple[list[float], int, int]:
        """Advance one avatar to time t; returns (targets: bx, bz, lift, yaw, knee_yaw, kneel,
        least knee bend for each leg (14 floats), posture, kneel style)."""
        p = self.p
        hip_h = 0.5 * (hips[0][1] + hips[1][1]) - floor_y
        if not st.started:
            st.started = True
            st.t, st.px, st.pz, st.vx, st.vz, st.gait_v = t, root_x, root_z, 0.0, 0.0, 0.0
            st.low_h = st.hy = hip_h
            st.bob_low = st.bob_high = hip_h  # a minimum counts only after a descent from a maximum
            st.bob_desc = False
            st.bob_t_low = t
            st.period = p.period_s
            for k, f in enumerate(st.feet):
                self._plant_neutral(k, f, hips[k], yaw)
            dt = 0.0
            first = True
        else:
            dt = t - st.t
            first = False
            if not (dt > 0.0) or not math.isfinite(dt):
                dt = 0.0
            else:
                last, a, a_fast, a_slow, a_ramp = self._dt_alphas  # avatars and ticks mostly share their dt
                if dt != last:
                    a = 1.0 - math.exp(-dt / self.tau_v)
                    a_fast = 1.0 - math.exp(-dt / self.tau_fast)
                    a_slow = 1.0 - math.exp(-dt / self.tau_slow)
                    a_ramp = 1.0 - math.exp(-dt / self.tau_ramp)
                    self._dt_alphas = (dt, a, a_fast, a_slow, a_ramp)
                ux, uz = (root_x - st.px) / dt, (root_z - st.pz) / dt
                st.vx += a * (ux - st.vx)
                st.vz += a * (uz - st.vz)
                st.vy += a * ((hip_h - st.hy) / dt - st.vy)
                st.hy = hip_h
                st.fx += a_fast * (ux - st.fx)
                st.fz += a_fast * (uz - st.fz)
                st.sx += a_slow * (ux - st.sx)
                st.sz += a_slow * (uz - st.sz)
                st.t, st.px, st.pz = t, root_x, root_z
                st.gait_v += a_ramp * (math.hypot(st.vx, st.vz) - st.gait_v)
        speed = math.hypot(st.vx, st.vz)
        feet = st.feet
        event = None if first or dt <= 0.0 else self._bob(st, t, hip_h, yaw)

        # --- kneeling: enter / leave
        can_kneel = hip_h < self.kneel_h
        lying = up_cos < self.lie_cos
        upright = up_cos > self.lie_exit_cos
        any_down = feet[0].down or feet[1].down
        if any_down:
            if not upright:
                st.low_h = hip_h
            else:
                st.low_h = min(st.low_h, hip_h)
            if hip_h > self.exit_h or (upright and hip_h > st.low_h + p.rise_exit_m):
                for k, f in enumerate(feet):
                    if f.down:
                        f.down = False
                        self._plant_neutral(k, f, hips[k], yaw)
                any_down = False
            elif ctx >= 0 and ctx != st.style and not lying:
                self._set_style(st, ctx, hips, yaw, t, floor_y)
            elif lying and not (feet[0].down and feet[1].down):
                for f in feet:
                    f.down, f.swing = True, False
                st.style = int(KneelStyle.MEDICAL)
        if not any_down and can_kneel:
            if lying:
                for f in feet:
                    f.down, f.swing = True, False
                st.style = int(KneelStyle.MEDICAL)
                st.low_h = hip_h
            elif ctx >= 0:
                st.low_h = hip_h
                self._set_style(st, ctx, hips, yaw, t, floor_y)
        if not lying and ctx < 0 and can_kneel:
            # the crouch would put a knee into the floor: that knee goes down
            hit = [not f.down and not f.swing and self._hip_ahead(k, hips[k], f, floor_y) > p.kneel_hip_ahead_m
                   and self._knee_height(k, hips[k], f, floor_y) - floor_y < p.knee_contact_m
                   for k, f in enumerate(feet)]
            if hit[0] or hit[1]:
                if not (feet[0].down or feet[1].down):
                    st.low_h = hip_h
                for k, f in enumerate(feet):
                    if hit[k]:
                        f.down = True
                st.style = int(KneelStyle.MEDICAL if feet[0].down and feet[1].down else KneelStyle.FIRING)
        any_down = feet[0].down or feet[1].down

        # --- stepping
        self._step(st, t, hips, yaw, hip_h, speed, floor_y, any_down, event)

        # --- outputs
        out: list[float] = []
        # the posture's share of gait: the speed smoothed once more (within a step the pelvis
        # speeds up and slows down; followed directly, the knees' bend and heading jerked)
        ramp = min(st.gait_v / self.gait_div, 1.0)
        bend = self.bend0 + self.bend_d * ramp
        for k, f in enumerate(feet):
            target = 1.0 if f.down else 0.0
            if first:
                f.w = target
            elif dt > 0.0 and f.w != target:
                rate = dt / self.blend
                f.w = min(f.w + rate, target) if target > f.w else max(f.w - rate, target)
            if f.swing:
                bx, bz, fy, lift, s = self._swing_pose(k, f, st, t, hips, yaw)
                if s >= 1.0:
                    f.x, f.z, f.yaw, f.swing, f.fixed = bx, bz, fy, False, None
                    b = bend
                else:
                    b = bend + self.bend_swing * ramp * self._swing_bend(f, s)
            else:
                bx, bz, fy, lift = f.x, f.z, f.yaw, 0.0
                b = bend
            w = f.w
            out += [bx, bz, lift, fy, fy + (self.kout[k] + self.kout_d[k] * ramp),
                    w if w == 0.0 or w == 1.0 else _smooth(w), b]
        if any_down:
            posture = _KNEE_ON_GROUND
        elif hip_h < self.crouch_h:
            posture = _KNEE_BENDING
        else:
            posture = _STANDING
        return out, posture, st.style

    def _set_style(self, st: _Avatar, style: int, hips, yaw: float, t: float, floor_y: float) -> None:
        """Kneel in the given style: both knees, or the rear foot's knee with the front
        foot stepping forward."""
        feet = st.feet
        st.style = int(style)
        if style == KneelStyle.MEDICAL:
            for f in feet:
                f.down, f.swing = True, False
            return
        fx, fz = math.sin(yaw), math.cos(yaw)
        along = [f.x * fx + f.z * fz for f in feet]
        rear = 1 if abs(along[0] - along[1]) <= self.p.stagger_m or along[1] < along[0] else 0
        front = 1 - rear
        feet[rear].down, feet[rear].swing = True, False
        ff = feet[front]
        if ff.down:
            ff.down = False
            self._plant_neutral(front, ff, hips[front], yaw)
        ahead = (ff.x - hips[front][0]) * fx + (ff.z - hips[front][2]) * fz
        want = self.p.firing_front * self.u[front]
        if ahead < 0.5 * want and not ff.swing:
            nx, nz, nyaw = self._neutral(front, hips[front], yaw, 0.0, 0.0, 0.0)
            self._start_swing(ff, t, 0.0, (nx + fx * want, nz + fz * want, nyaw))

    def _sway(self, st: _Avatar, yaw: float) -> float:
        """Sideways sway velocity of the pelvis (left of the heading > 0), fast minus slow."""
        return (st.fx - st.sx) * math.cos(yaw) - (st.fz - st.sz) * math.sin(yaw)

    def _bob(self, st: _Avatar, t: float, hip_h: float, yaw: float) -> tuple[float, float] | None:
        """Track the hips' vertical bob; returns (time, sideways sway) of a minimum once the
        hips have risen ``bob_hyst_m`` above it, else None. Updates the step period."""
        p = self.p
        if st.bob_desc:
            if hip_h < st.bob_low:
                st.bob_low, st.bob_t_low, st.bob_sway_low = hip_h, t, self._sway(st, yaw)
            elif hip_h > st.bob_low + p.bob_hyst_m:
                st.bob_desc, st.bob_high = False, hip_h
                interval = st.bob_t_low - st.last_min_t
                if p.period_min_s <= interval <= p.period_max_s:
                    st.period += p.period_gain * (interval - st.period)
                st.last_min_t = st.bob_t_low
                return st.bob_t_low, st.bob_sway_low
        elif hip_h > st.bob_high:
            st.bob_high = hip_h
        elif hip_h < st.bob_high - p.bob_hyst_m:
            st.bob_desc, st.bob_low, st.bob_t_low, st.bob_sway_low = True, hip_h, t, self._sway(st, yaw)
        return None

    def _step(self, st: _Avatar, t: float, hips, yaw: float, hip_h: float, speed: float, floor_y: float,
              any_down: bool, event: tuple[float, float] | None) -> None:
        p = self.p
        feet = st.feet
        if any_down:
            return
        standing = hip_h >= self.step_h and st.vy > -p.step_max_drop_m_s
        gait = speed > p.gait_speed_m_s
        if event is not None and standing and gait:
            # a bob minimum: walking, the foot the pelvis sways towards has landed and the other
            # lifts, landing at the next minimum; running, that foot is mid-stance and lifts next
            t_low, sway_low = event
            predicted = st.beat_done and abs(t_low - st.beat_t) < 0.5 * st.period  # acted on already
            if abs(sway_low) >= p.gait_sway_m_s or st.last_stance < 0:
                x = 0 if sway_low > 0.0 else 1
            else:
                x = st.last_stance if predicted else 1 - st.last_stance
            same = predicted and x == st.last_stance
            st.last_stance = x
            st.beat_t, st.beat_done = t_low + st.period, False
            if not same:
                self._gait_beat(st, t, hips, yaw, speed, x, t_low)
            return
        in_gait = gait and t - st.last_min_t < p.gait_hold_periods * st.period
        if in_gait and standing and not st.beat_done and st.last_stance >= 0 and t >= st.beat_t + p.beat_lead_s:
            # the predicted next minimum: act on it now, the detection comes a little later
            st.beat_done = True
            st.last_stance = 1 - st.last_stance
            self._gait_beat(st, t, hips, yaw, speed, st.last_stance, st.beat_t)
            return
        if feet[0].swing or feet[1].swing:
            return
        best, best_score = -1, 1.0
        # sideways sway of the pelvis (left of the heading > 0): the weight moves towards that side
        sway = self._sway(st, yaw) if gait else 0.0
        for k, f in enumerate(feet):
            score = 0.0
            if standing and not in_gait and not (gait and sway * (1.0 if k == 0 else -1.0) > 0.0):
                nx, nz, nyaw = self._neutral(k, hips[k], yaw, st.vx, st.vz, 0.0)
                score = max(math.hypot(f.x - nx, f.z - nz) / p.step_trigger_m,
                            abs(_wrap(f.yaw - nyaw)) / self.turn_div)
            ax, ay, az = self._ankle(k, f, floor_y)
            reach = math.dist((ax, ay, az), hips[k]) / ((p.gait_overstretch if in_gait else p.overstretch)
                                                        * self.leg_len[k])
            if reach > 1.0:
                score = max(score, 1.0 + reach)
            if score > best_score:
                best, best_score = k, score
        if best >= 0:
            self._start_swing(feet[best], t, speed)

    def _gait_beat(self, st: _Avatar, t: float, hips, yaw: float, speed: float, x: int, t_low: float) -> None:
        """The steps of a bob minimum at t_low with foot x the landing (walking) or stance (running) one."""
        p = self.p
        feet = st.feet
        y = 1 - x
        if speed > p.run_speed_m_s:
            self._gait_swing(x, feet[x], st, t, hips, yaw, speed, t_low + 2.0 * st.period - p.run_land_early_s)
            self._gait_swing(y, feet[y], st, t, hips, yaw, speed, t_low + st.period - p.run_land_early_s)
        else:
            if feet[x].swing:
                self._gait_swing(x, feet[x], st, t, hips, yaw, speed, t)
            self._gait_swing(y, feet[y], st, t, hips, yaw, speed, t_low + st.period - p.walk_land_early_s)


@dataclass
class NaturalLegs:
    """Per-avatar leg state and solver (B avatars).

    On the geometry of one skeleton every avatar has that skeleton; on the geometry of a
    :class:`~avatar_server.solvers.batch.SkeletonBatch` avatar i has skeleton i (B = the
    batch's length), each with its own state machine constants, the geometry vectorized
    over the batch. From ``crowd_min`` avatars on the state machine runs vectorized over
    the avatars (:mod:`~avatar_server.solvers.natural_legs_crowd`, the same results): a few
    avatars tick faster one by one on Python scalars, a crowd as arrays."""

    geom: LegGeometry
    params: NaturalLegParams = field(default_factory=NaturalLegParams)
    crowd_min: int = 64  # from this many avatars on the state machine runs vectorized (natural_legs_crowd)

    def __post_init__(self) -> None:
        if self.geom.batched:
            # one skeleton's rules per avatar, shared by avatars of equal skeletons (fewer objects
            # to read each tick); the IK's constants are (B, 2, ...) rows
            made: dict[bytes, _Rules] = {}
            self._rules_each: list[_Rules] | None = []
            for g in self.geom.each():
                key = g.skeleton.offsets_m.tobytes() + g.skeleton.rest_positions_m.tobytes()
                if key not in made:
                    made[key] = _Rules(g, self.params)
                self._rules_each.append(made[key])
            self._rules = self._rules_each[0]
            self._dims = LegDims(self.geom)
        else:
            self._rules_each = None
            self._rules = _Rules(self.geom, self.params)
            self._dims = self._rules.dims
        self._state: list[_Avatar] = []
        self._crowd = None

    def reset(self, n: int) -> None:
        """Fresh state for n avatars: a crowd's as arrays (the same rules vectorized)."""
        if n >= self.crowd_min:
            from .natural_legs_crowd import CrowdLegs  # it builds on this module's rules

            self._state, self._crowd = [], CrowdLegs(self._rules_each or self._rules, n)
        else:
            self._state, self._crowd = [_Avatar() for _ in range(n)], None

    def _inputs(self, root_rot: np.ndarray, root_pos: np.ndarray):
        """The tick's inputs: hips (N, 2, 3) and body yaw (N,) for the geometry, and as
        Python lists for the state machine (hips, yaw, pelvis up cosine, root x and z)."""
        hips = hips_world(self.geom, root_rot, root_pos)
        yaw = body_yaw(root_rot)
        return hips, yaw, (hips.tolist(), yaw.tolist(), root_rot[:, 1, 1].tolist(),
                           root_pos[:, 0].tolist(), root_pos[:, 2].tolist())

    def _run(self, states: list[_Avatar], lists, floor_y: float, t_s: np.ndarray, kneel_style: np.ndarray):
        """The state machine over the rows of ``lists`` (avatar i with states[i], or all rows
        with the one state; a skeleton batch's avatar i with skeleton i's rules):
        (targets (N, 14), posture (N,), kneel style (N,))."""
        hips, yaw, upc, rx, rz = lists
        t_l = np.asarray(t_s, dtype=float).tolist()
        ctx = np.asarray(kneel_style).tolist()
        if len(states) == 1:
            states = states * len(t_l)
        if self._rules_each is None:
            tick = self._rules.tick
            res = [tick(st, t, x, z, h, y, u, floor_y, int(c))
                   for st, t, x, z, h, y, u, c in zip(states, t_l, rx, rz, hips, yaw, upc, ctx, strict=True)]
        else:
            res = [r.tick(st, t, x, z, h, y, u, floor_y, int(c))
                   for r, st, t, x, z, h, y, u, c in zip(self._rules_each, states, t_l, rx, rz, hips, yaw, upc,
                                                          ctx, strict=True)]
        rows, posture, style = zip(*res, strict=True)
        return np.array(rows, dtype=float), np.array(posture, dtype=np.int64), np.array(style, dtype=np.int64)

    @staticmethod
    def _targets(rows: np.ndarray) -> LegTargets:
        r = rows.reshape(-1, 2, 7)
        return LegTargets(r[..., :2], r[..., 2], r[..., 3], r[..., 4], r[..., 5], r[..., 6])

    def solve(self, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float, t_s: np.ndarray,
              kneel_style: np.ndarray) -> tuple[LegSolution, np.ndarray, np.ndarray]:
        """One tick for B avatars. root_rot (B, 3, 3), root_pos (B, 3): the pelvis segment
        from its sensor; t_s (B,) sample times (s); kneel_style (B,) the KneelStyle the
        context asks for (-1: none given). Returns (solution, posture (B,), kneel style (B,)).
        On a skeleton batch's geometry B must be the batch's length."""
        b = len(root_pos)
        if self._rules_each is not None and b != len(self._rules_each):
            raise ValueError(f"{b} avatars for legs of a batch of {len(self._rules_each)} skeletons")
        if (self._crowd.n if self._crowd is not None else len(self._state)) != b:
            self.reset(b)
        if self._crowd is not None:
            hips = hips_world(self.geom, root_rot, root_pos)
            yaw = body_yaw(root_rot)
            rows, posture, style = self._crowd.tick(np.asarray(t_s, dtype=float), root_pos[:, 0], root_pos[:, 2],
                                                    hips, yaw, root_rot[:, 1, 1], floor_y, np.asarray(kneel_style))
        else:
            hips, yaw, lists = self._inputs(root_rot, root_pos)
            rows, posture, style = self._run(self._state, lists, floor_y, t_s, kneel_style)
        sol = solve_targets(self._dims, root_rot, root_pos, floor_y, self._targets(rows), self.params,
                            hip=hips, yaw=yaw)
        return sol, posture, style

    def solve_sequence(self, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float, t_s: np.ndarray,
                       kneel_style: np.ndarray) -> tuple[LegSolution, np.ndarray, np.ndarray]:
        """F consecutive frames of one avatar from a fresh state: the same result as F calls
        of :meth:`solve`. The state machine runs frame by frame on Python scalars; the
        geometry runs once over all frames. One skeleton only (not a batch's geometry)."""
        if self._rules_each is not None:
            raise ValueError("solve_sequence solves one avatar: build NaturalLegs on one skeleton's LegGeometry")
        self._state, self._crowd = [_Avatar()], None
        hips, yaw, lists = self._inputs(root_rot, root_pos)
        rows, posture, style = self._run(self._state, lists, floor_y, t_s, kneel_style)
        sol = solve_targets(self._rules.dims, root_rot, root_pos, floor_y, self._targets(rows.reshape(-1, 14)),
                            self.params, hip=hips, yaw=yaw)
        return sol, posture, style
