"""The natural legs' state machine vectorized over a crowd: the rules of
:class:`~avatar_server.solvers.natural_legs._Rules` for N avatars at once, with
exactly the scalar rules' decisions and floats.

Each avatar's state (:class:`~avatar_server.solvers.natural_legs._Avatar` and its two
:class:`~avatar_server.solvers.natural_legs._Foot`) is a column of one (F, N) float
array ``S``: booleans as 0/1, integers as their float, a foot's fixed swing target as a
flag and three floats, each foot field as two rows (left, right; ``S[X:X + 2]`` is
(2, N), flattened a (2N,) array of feet, foot f = k N + i). A tick runs the common
rules as masked numpy over all avatars: the pelvis velocities, the bob tracker, the
kneeling low, the step triggers and the swings they start, swings in flight and their
landings, the kneel weights and the targets. An avatar whose tick takes a rarer rule
(its first tick, a gait beat, a kneel entered, left or restyled, a knee forced down, a
non-finite input, a degenerate leg) is ticked instead by its scalar rules from its state
before the tick, converted to and from the objects.

Exactness: every float is computed by the scalar rule's operations in its order (IEEE
+, -, *, / and sqrt are the same in numpy and Python); Python's ``min``/``max`` are
written as the ``where`` that picks the operand they pick; the transcendental functions
(cos, sin, exp, hypot, dist) are Python's ``math`` functions mapped over the values, as
numpy's may differ in the last bit. Python's float ``%`` and numpy's are the same
algorithm (fmod, then the divisor added to a remainder of the other sign).
"""

from __future__ import annotations

import math
from operator import attrgetter

import numpy as np

from .natural_legs import _KNEE_BENDING, _KNEE_ON_GROUND, _STANDING, _Avatar, _Foot, _Rules

# --- the state's rows: one per avatar field, two (left, right) per foot field
_AVATAR_FIELDS = ("started", "t", "px", "pz", "vx", "vz", "vy", "hy", "fx", "fz", "sx", "sz", "style", "low_h",
                  "bob_desc", "bob_low", "bob_t_low", "bob_sway_low", "bob_high", "last_min_t", "period",
                  "last_stance", "beat_t", "beat_done", "gait_v")
_FOOT_FIELDS = ("x", "z", "yaw", "swing", "t0", "dur", "sx", "sz", "syaw", "height", "fixed", "fix_x", "fix_z",
                "fix_yaw", "ahead", "slift", "sbend", "vx0", "vz0", "down", "w",
                "cos_yaw", "sin_yaw")  # the last two: math.cos/sin of yaw
(STARTED, T, PX, PZ, VX, VZ, VY, HY, FX, FZ, SX, SZ, STYLE, LOW_H, BOB_DESC, BOB_LOW, BOB_T_LOW, BOB_SWAY_LOW,
 BOB_HIGH, LAST_MIN_T, PERIOD, LAST_STANCE, BEAT_T, BEAT_DONE, GAIT_V) = range(len(_AVATAR_FIELDS))
_F0 = len(_AVATAR_FIELDS)
(X, Z, YAW, SWING, T0, DUR, SSX, SSZ, SYAW, HEIGHT, FIXED, FIX_X, FIX_Z, FIX_YAW, AHEAD, SLIFT, SBEND, VX0, VZ0,
 DOWN, W, CYAW, SNYAW) = range(_F0, _F0 + 2 * len(_FOOT_FIELDS), 2)
N_FIELDS = _F0 + 2 * len(_FOOT_FIELDS)
_avatar_values = attrgetter(*_AVATAR_FIELDS)
_foot_values = attrgetter(*_FOOT_FIELDS[:10])


def _foot_row(f: _Foot) -> list:
    fixed = f.fixed
    return [*_foot_values(f), fixed is not None, *(fixed or (0.0, 0.0, 0.0)), f.ahead, f.slift, f.sbend, f.vx0,
            f.vz0, f.down, f.w, math.cos(f.yaw), math.sin(f.yaw)]


def _row(st: _Avatar) -> list:
    """One avatar's state as its column (floats, bools and ints)."""
    r = [*_avatar_values(st), *_foot_row(st.feet[0]), *_foot_row(st.feet[1])]
    r[_F0::2], r[_F0 + 1::2] = r[_F0:_F0 + len(_FOOT_FIELDS)], r[_F0 + len(_FOOT_FIELDS):]  # interleave the feet
    return r


def _foot(v: list[float]) -> _Foot:
    return _Foot(v[0], v[1], v[2], v[3] != 0.0, v[4], v[5], v[6], v[7], v[8], v[9],
                 (v[11], v[12], v[13]) if v[10] != 0.0 else None, *v[14:19], v[19] != 0.0, v[20])


def _avatar(r: list[float]) -> _Avatar:
    """The objects of one avatar's column (the inverse of :func:`_row`), in _Avatar's field
    order: started, t .. sz, feet, style, low_h, lying (never set), bob_desc .. beat_done, gait_v."""
    return _Avatar(r[STARTED] != 0.0, *r[T:SZ + 1], (_foot(r[_F0::2]), _foot(r[_F0 + 1::2])), int(r[STYLE]),
                   r[LOW_H], False, r[BOB_DESC] != 0.0, *r[BOB_LOW:PERIOD + 1], int(r[LAST_STANCE]), r[BEAT_T],
                   r[BEAT_DONE] != 0.0, r[GAIT_V])


def _m(fn, *args: np.ndarray) -> np.ndarray:
    """fn (a ``math`` function) over the elements of equally shaped 1-D arrays."""
    return np.fromiter(map(fn, *(a.tolist() for a in args)), float, len(args[0]))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _smooth(s: np.ndarray) -> np.ndarray:
    s = np.where(0.0 > s, 0.0, s)
    s = np.where(1.0 < s, 1.0, s)
    return s * s * (3.0 - 2.0 * s)


class CrowdLegs:
    """The state of N avatars with their rules vectorized: ``rules`` one :class:`_Rules`
    for all, or a list of N (avatar i with rules[i], as on a skeleton batch). The
    parameters (:class:`NaturalLegParams`) are the same for all."""

    def __init__(self, rules: _Rules | list[_Rules], n: int) -> None:
        self.n = n
        one = not isinstance(rules, list)
        each = [rules] * n if one else rules
        r0 = each[0]
        self.rules_each, self.r0, self.p = each, r0, r0.p

        def per_avatar(get):  # a float for one skeleton, else (N,)
            return float(get(r0)) if one else np.array([get(r) for r in each], dtype=float)

        def per_foot(get):  # (2N,) over the feet f = k N + i
            return np.array([get(r, k) for k in range(2) for r in each], dtype=float)

        self.lx, self.lz = per_foot(lambda r, k: r.stance[k][0]), per_foot(lambda r, k: r.stance[k][1])
        self.ax, self.ay, self.az = (per_foot(lambda r, k, c=c: r.a2b[k][c]) for c in range(3))
        self.leg_len = per_foot(lambda r, k: r.leg_len[k])
        self.out = per_foot(lambda r, k: r.out[k])
        self.kout = per_foot(lambda r, k: r.kout[k])
        self.kout2 = np.array(r0.kout)[:, None]  # (2, 1): from the parameters only
        self.kout_d2 = np.array(r0.kout_d)[:, None]
        # _knee_height's constants, each its expression there
        self.d_lo = per_foot(lambda r, k: abs(r.u[k] - r.lo[k]) + 1e-6)
        self.d_hi = per_foot(lambda r, k: r.u[k] + r.lo[k] - 1e-6)
        self.u2_lo2 = per_foot(lambda r, k: r.u[k] * r.u[k] - r.lo[k] * r.lo[k])
        self.u2 = per_foot(lambda r, k: r.u[k] * r.u[k])
        self.ball_h = per_avatar(lambda r: r.dims.ball_height)
        self.kneel_h = per_avatar(lambda r: r.kneel_h)
        self.exit_h = per_avatar(lambda r: r.exit_h)
        self.crouch_h = per_avatar(lambda r: r.crouch_h)
        self.step_h = per_avatar(lambda r: r.step_h)
        self.foot_avatar = np.tile(np.arange(n), 2)  # avatar of foot f
        self.foot_sign = np.repeat([1.0, -1.0], n)  # the side's sign of the sway rule
        self.S = np.tile(np.array(_row(_Avatar()), dtype=float)[:, None], (1, n))  # (F, N) fresh state

    def _feet(self, j: int) -> np.ndarray:
        """(2N,) view of foot field j."""
        return self.S[j:j + 2].reshape(-1)

    def tick(self, t: np.ndarray, rx: np.ndarray, rz: np.ndarray, hips: np.ndarray, yaw: np.ndarray,
             upc: np.ndarray, floor_y: float, ctx: np.ndarray):
        """Advance the N avatars to their times t (N,) s, as N calls of _Rules.tick: root
        x, z (N,) m, hips (N, 2, 3) m world, body yaw (N,) rad, the pelvis's up cosine
        (N,), the floor height (m) and the kneel style the context asks for (N,) (-1:
        none). Returns (targets (N, 14) as _Rules.tick's, posture (N,), kneel style (N,))."""
        with np.errstate(all="ignore"):
            return self._tick(t, rx, rz, hips, yaw, upc, floor_y, ctx)

    def _tick(self, t, rx, rz, hips, yaw, upc, floor_y, ctx):
        p, S, n, r0 = self.p, self.S, self.n, self.r0
        before = S.copy()  # the rare avatars' scalar ticks start from here
        hip_h = 0.5 * (hips[:, 0, 1] + hips[:, 1, 1]) - floor_y
        rare = (S[STARTED] == 0.0) | ~np.isfinite(t + rx + rz + yaw + upc + hips.sum(axis=(1, 2)))
        hip_f = hips.transpose(2, 1, 0).reshape(3, 2 * n)  # (3, 2N) hip of foot f

        # --- pelvis velocities (none if dt <= 0 or not finite)
        dt = t - S[T]
        ok = (dt > 0.0) & np.isfinite(dt)
        all_ok = bool(ok.all())
        dts = dt if all_ok else np.where(ok, dt, 1.0)
        a, a_fast, a_slow, a_ramp = self._alphas(dts)
        ux, uz = (rx - S[PX]) / dts, (rz - S[PZ]) / dts
        new = {VX: S[VX] + a * (ux - S[VX]), VZ: S[VZ] + a * (uz - S[VZ]),
               VY: S[VY] + a * ((hip_h - S[HY]) / dts - S[VY]), HY: hip_h,
               FX: S[FX] + a_fast * (ux - S[FX]), FZ: S[FZ] + a_fast * (uz - S[FZ]),
               SX: S[SX] + a_slow * (ux - S[SX]), SZ: S[SZ] + a_slow * (uz - S[SZ]), T: t, PX: rx, PZ: rz}
        for j, v in new.items():
            np.copyto(S[j], v, where=True if all_ok else ok)
        speed = _m(math.hypot, S[VX], S[VZ])
        np.copyto(S[GAIT_V], S[GAIT_V] + a_ramp * (speed - S[GAIT_V]), where=True if all_ok else ok)
        cy, sy = _m(math.cos, yaw), _m(math.sin, yaw)
        sway = (S[FX] - S[SX]) * cy - (S[FZ] - S[SZ]) * sy

        # --- the bob tracker (_Rules._bob); event: a minimum was taken
        desc = S[BOB_DESC] != 0.0
        low, high = S[BOB_LOW], S[BOB_HIGH]
        c_low = desc & (hip_h < low)
        event = desc & ~c_low & (hip_h > low + p.bob_hyst_m)
        c_high = ~desc & (hip_h > high)
        c_desc = ~desc & ~c_high & (hip_h < high - p.bob_hyst_m)
        if not all_ok:
            c_low &= ok
            event &= ok
            c_high &= ok
            c_desc &= ok
        interval = S[BOB_T_LOW] - S[LAST_MIN_T]
        np.copyto(S[PERIOD], S[PERIOD] + p.period_gain * (interval - S[PERIOD]),
                  where=event & (p.period_min_s <= interval) & (interval <= p.period_max_s))
        np.copyto(S[LAST_MIN_T], S[BOB_T_LOW], where=event)
        np.copyto(S[BOB_DESC], 0.0, where=event)
        np.copyto(S[BOB_DESC], 1.0, where=c_desc)
        np.copyto(S[BOB_HIGH], hip_h, where=event | c_high)
        c_low |= c_desc
        np.copyto(S[BOB_LOW], hip_h, where=c_low)
        np.copyto(S[BOB_T_LOW], t, where=c_low)
        np.copyto(S[BOB_SWAY_LOW], sway, where=c_low)

        # --- kneeling: entering, leaving or restyling is rare; a kneel keeps its lowest hips
        can_kneel = hip_h < self.kneel_h
        lying = upc < r0.lie_cos
        down = S[DOWN:DOWN + 2] != 0.0
        any_down = down[0] | down[1]
        has_ctx = ctx >= 0
        if any_down.any():
            upright = upc > r0.lie_exit_cos
            low_h = np.where(upright, np.where(hip_h < S[LOW_H], hip_h, S[LOW_H]), hip_h)
            np.copyto(S[LOW_H], low_h, where=any_down)
            leave = (hip_h > self.exit_h) | (upright & (hip_h > low_h + p.rise_exit_m))
            restyle = has_ctx & (ctx != S[STYLE]) & ~lying
            rare |= any_down & (leave | restyle | (lying & ~(down[0] & down[1])))
        rare |= ~any_down & can_kneel & (lying | has_ctx)
        swing = S[SWING:SWING + 2] != 0.0
        check = can_kneel & ~lying & ~has_ctx & ~rare
        if check.any():
            f = np.flatnonzero(check & ~down & ~swing)
            if f.size:
                rare[self.foot_avatar[f[self._knee_hit(f, hip_f, floor_y)]]] = True

        # --- stepping (_Rules._step): gait beats are rare, trigger steps are done here
        standing = (hip_h >= self.step_h) & (S[VY] > -p.step_max_drop_m_s)
        gait = speed > p.gait_speed_m_s
        in_gait = gait & (t - S[LAST_MIN_T] < p.gait_hold_periods * S[PERIOD])
        stepping = ~any_down & ~rare
        beat = (event & standing & gait) | (in_gait & standing & (S[BEAT_DONE] == 0.0) & (S[LAST_STANCE] >= 0.0)
                                            & (t >= S[BEAT_T] + p.beat_lead_s))
        rare |= stepping & beat
        i = np.flatnonzero(stepping & ~beat & ~swing[0] & ~swing[1])
        if i.size:
            self._triggers(i, t, hip_f, yaw, cy, sy, speed, floor_y, standing, gait, in_gait, sway)

        # --- outputs: (7, 2, N) targets bx, bz, lift, yaw, knee yaw, kneel, bend of each foot
        ramp = S[GAIT_V] / r0.gait_div
        ramp = np.where(1.0 < ramp, 1.0, ramp)
        bend = r0.bend0 + r0.bend_d * ramp
        w, target = S[W:W + 2], S[DOWN:DOWN + 2]  # target 1.0 if down else 0.0
        if all_ok or ok.any():
            rate = dts / r0.blend
            step = np.where(target > w, np.where(target < w + rate, target, w + rate),
                            np.where(target > w - rate, target, w - rate))
            np.copyto(w, step, where=(w != target) & ok)
        out = np.empty((7, 2, n))
        out[0], out[1], out[2], out[3], out[6] = S[X:X + 2], S[Z:Z + 2], 0.0, S[YAW:YAW + 2], bend
        f = np.flatnonzero(S[SWING:SWING + 2])
        if f.size:
            self._swing(f, t, hip_f, yaw, cy, sy, sway, ramp, bend, out.reshape(7, 2 * n))
        out[4] = out[3] + (self.kout2 + self.kout_d2 * ramp)
        out[5] = np.where((w == 0.0) | (w == 1.0), w, _smooth(w))
        rows = np.ascontiguousarray(out.transpose(2, 1, 0))
        posture = np.where(any_down, _KNEE_ON_GROUND, np.where(hip_h < self.crouch_h, _KNEE_BENDING, _STANDING))
        posture, style = posture.astype(np.int64), S[STYLE].astype(np.int64)
        idx = np.flatnonzero(rare)
        if idx.size:
            self._scalar(idx, before, t, rx, rz, hips, yaw, upc, floor_y, ctx, rows, posture, style)
        return rows.reshape(n, 14), posture, style

    def _alphas(self, dt: np.ndarray):
        """The smoothing weights of the velocity, fast, slow and ramp filters for each dt (N,) > 0,
        each ``1 - exp(-dt / tau)`` of the distinct dt (avatars mostly share a few)."""
        r = self.r0
        taus = (r.tau_v, r.tau_fast, r.tau_slow, r.tau_ramp)
        d0 = float(dt[0])
        if bool((dt == d0).all()):
            return [1.0 - math.exp(-d0 / tau) for tau in taus]
        u = np.sort(dt)
        u = u[np.concatenate(([True], u[1:] != u[:-1]))]  # np.unique, without its overhead
        if 4 * len(u) > len(dt):
            return [1.0 - _m(math.exp, -dt / tau) for tau in taus]
        return np.array([[1.0 - math.exp(-d / tau) for d in u.tolist()] for tau in taus])[:, np.searchsorted(u, dt)]

    def _ankle(self, f: np.ndarray, floor_y: float):
        """_Rules._ankle of the planted feet f: (x, y, z) arrays."""
        ax, ay, az = self.ax[f], self.ay[f], self.az[f]
        c, s = self._feet(CYAW)[f], self._feet(SNYAW)[f]
        bh = self.ball_h if isinstance(self.ball_h, float) else self.ball_h[self.foot_avatar[f]]
        return self._feet(X)[f] - (c * ax + s * az), floor_y + bh - ay, self._feet(Z)[f] - (-s * ax + c * az)

    def _knee_hit(self, f: np.ndarray, hip_f: np.ndarray, floor_y: float) -> np.ndarray:
        """For the planted feet f: does the crouch put the knee into the floor with the hip
        ahead of the ankle (_Rules.tick's test with _Rules._hip_ahead and _Rules._knee_height),
        or is the leg degenerate (True as well: the scalar rules decide)."""
        p = self.p
        ax, ay, az = self._ankle(f, floor_y)
        hx, hy, hz = hip_f[0, f], hip_f[1, f], hip_f[2, f]
        ahead = (hx - ax) * self._feet(SNYAW)[f] + (hz - az) * self._feet(CYAW)[f]
        ex, ey, ez = ax - hx, ay - hy, az - hz
        d0 = np.sqrt(ex * ex + ey * ey + ez * ez)
        d_lo, d_hi = self.d_lo[f], self.d_hi[f]
        d = np.where(d_lo > d0, d_lo, d0)
        d = np.where(d_hi < d, d_hi, d)
        ex, ey, ez = ex / d0, ey / d0, ez / d0
        a = (self.u2_lo2[f] + d * d) / (2 * d)
        h = self.u2[f] - a * a
        h = np.sqrt(np.where(0.0 > h, 0.0, h))
        ky = self._feet(YAW)[f] + self.kout[f]
        px, pz = _m(math.sin, ky), _m(math.cos, ky)
        dot = px * ex + pz * ez
        nx, ny, nz = px - dot * ex, -dot * ey, pz - dot * ez
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        knee_y = hy + a * ey + h * ny / nn
        hit = (ahead > p.kneel_hip_ahead_m) & (knee_y - floor_y < p.knee_contact_m)
        return hit | (d0 < 1e-9) | (nn < 1e-9)

    def _neutral(self, f: np.ndarray, i: np.ndarray, hip_f, yaw, cy, sy):
        """_Rules._neutral of the feet f (avatars i) before its velocity shift: (x, z, yaw)."""
        lx, lz = self.lx[f], self.lz[f]
        c, s = cy[i], sy[i]
        return hip_f[0, f] + c * lx + s * lz, hip_f[2, f] - s * lx + c * lz, _wrap(yaw[i] + self.out[f])

    def _triggers(self, i, t, hip_f, yaw, cy, sy, speed, floor_y, standing, gait, in_gait, sway) -> None:
        """The step triggers of the standing avatars i with both feet planted: the foot
        furthest off starts its swing (_Rules._step, _Rules._start_swing)."""
        p, S, n = self.p, self.S, self.n
        f = np.concatenate((i, i + n))
        ii = np.concatenate((i, i))
        # the neutral place counts standing, not in gait, unless the pelvis sways away from the foot
        score = np.zeros(len(f))
        j = np.flatnonzero((standing & ~in_gait)[ii] & ~(gait[ii] & (sway[ii] * self.foot_sign[f] > 0.0)))
        if j.size:
            fj, ij = f[j], ii[j]
            nx, nz, nyaw = self._neutral(fj, ij, hip_f, yaw, cy, sy)
            nx, nz = nx + S[VX, ij] * 0.0, nz + S[VZ, ij] * 0.0  # the velocity shift of no look-ahead
            a = _m(math.hypot, self._feet(X)[fj] - nx, self._feet(Z)[fj] - nz) / p.step_trigger_m
            b = np.abs(_wrap(self._feet(YAW)[fj] - nyaw)) / self.r0.turn_div
            score[j] = np.where(b > a, b, a)
        ax, ay, az = self._ankle(f, floor_y)
        reach = _m(math.hypot, ax - hip_f[0, f], ay - hip_f[1, f], az - hip_f[2, f]) / (
            np.where(in_gait[ii], p.gait_overstretch, p.overstretch) * self.leg_len[f])
        over = 1.0 + reach
        score = np.where((reach > 1.0) & (over > score), over, score)
        s0, s1 = score[:len(i)], score[len(i):]
        right = s1 > np.where(s0 > 1.0, s0, 1.0)
        f = np.concatenate((i[(s0 > 1.0) & ~right], i[right] + n))
        if f.size:
            ii = self.foot_avatar[f]
            sp = speed[ii]
            dur = p.swing_s - p.swing_s_per_m_s * sp
            fs = self._feet
            fs(SWING)[f] = 1.0
            fs(T0)[f] = t[ii]
            fs(DUR)[f] = np.where(dur > p.swing_min_s, dur, p.swing_min_s)
            fs(AHEAD)[f] = p.land_lookahead_s
            fs(SLIFT)[f] = fs(SBEND)[f] = fs(VX0)[f] = fs(VZ0)[f] = 0.0
            fs(SSX)[f], fs(SSZ)[f], fs(SYAW)[f] = fs(X)[f], fs(Z)[f], fs(YAW)[f]
            fs(HEIGHT)[f] = p.lift_m + p.lift_per_m_s * sp
            fs(FIXED)[f] = 0.0

    def _swing(self, f, t, hip_f, yaw, cy, sy, sway, ramp, bend, out) -> None:
        """The feet f in flight (_Rules._swing_pose): their targets into out (7, 2N); a
        swing that is over lands."""
        p, S, fs = self.p, self.S, self._feet
        i = self.foot_avatar[f]
        t0, dur = fs(T0)[f], fs(DUR)[f]
        s = (t[i] - t0) / dur
        tx, tz, tyaw = fs(FIX_X)[f], fs(FIX_Z)[f], fs(FIX_YAW)[f]
        j = np.flatnonzero(fs(FIXED)[f] == 0.0)
        if j.size:  # landing on the neutral place predicted for the landing time
            fj, ij = f[j], i[j]
            x, z, nyaw = self._neutral(fj, ij, hip_f, yaw, cy, sy)
            left = dur[j] - (t[ij] - t0[j])
            ahead = np.where(0.0 > left, 0.0, left) + fs(AHEAD)[fj]
            w = self.r0.sway_off * sway[ij]  # the part of the sway not extrapolated
            dx, dz = (S[VX, ij] - w * cy[ij]) * ahead, (S[VZ, ij] + w * sy[ij]) * ahead
            d = _m(math.hypot, dx, dz)
            cap = p.land_ahead_max_m
            far = d > cap
            dx, dz = np.where(far, dx * cap / d, dx), np.where(far, dz * cap / d, dz)
            tx[j], tz[j], tyaw[j] = x + dx, z + dz, nyaw
        land = s >= 1.0
        e = _smooth(s)
        sin_s = _m(math.sin, math.pi * np.where(0.0 > s, 0.0, s))  # s < 1: also sin(pi min(max(s, 0), 1))
        arc = sin_s * sin_s  # swing_arc(s)
        sx, sz, syaw = fs(SSX)[f], fs(SSZ)[f], fs(SYAW)[f]
        x, z = sx + (tx - sx) * e, sz + (tz - sz) * e
        vx0, vz0 = fs(VX0)[f], fs(VZ0)[f]
        kept = (vx0 != 0.0) | (vz0 != 0.0)  # a re-timed swing's kept velocity (_Rules._swing_pose)
        if kept.any():
            h = dur * s * (1.0 - s) * (1.0 - s)
            x, z = np.where(kept, x + vx0 * h, x), np.where(kept, z + vz0 * h, z)
        height, sbend = fs(HEIGHT)[f], fs(SBEND)[f]
        knee = np.where(height > 0.0, arc, 0.0)  # _Rules._swing_bend
        knee = np.where(sbend != 0.0, np.minimum(sbend * (1.0 - e) + knee, 1.0), knee)
        out[0, f] = np.where(land, tx, x)
        out[1, f] = np.where(land, tz, z)
        out[2, f] = np.where(land, 0.0, fs(SLIFT)[f] * (1.0 - e) + height * arc)
        out[3, f] = np.where(land, tyaw, syaw + _wrap(tyaw - syaw) * e)
        out[6, f] = np.where(land, bend[i], bend[i] + self.r0.bend_swing * ramp[i] * knee)
        fl = f[land]
        if fl.size:
            ty = tyaw[land]
            fs(X)[fl], fs(Z)[fl], fs(YAW)[fl] = tx[land], tz[land], ty
            for j in (SWING, FIXED, FIX_X, FIX_Z, FIX_YAW):  # a fixed target's values 0 as _row writes None
                fs(j)[fl] = 0.0
            fs(CYAW)[fl], fs(SNYAW)[fl] = _m(math.cos, ty), _m(math.sin, ty)

    def _scalar(self, idx: np.ndarray, before: np.ndarray, t, rx, rz, hips, yaw, upc, floor_y, ctx,
                rows: np.ndarray, posture: np.ndarray, style: np.ndarray) -> None:
        """The avatars idx ticked by their scalar rules from their state ``before`` the tick:
        their state, rows (N, 2, 7), posture and style replaced."""
        each = self.rules_each
        new, outs, post, sty = [], [], [], []
        for i, c, ti, x, z, h, y, u, k in zip(idx.tolist(), before[:, idx].T.tolist(), t[idx].tolist(),
                                               rx[idx].tolist(), rz[idx].tolist(), hips[idx].tolist(),
                                               yaw[idx].tolist(), upc[idx].tolist(), ctx[idx].tolist(), strict=True):
            st = _avatar(c)
            o, ps, s = each[i].tick(st, ti, x, z, h, y, u, floor_y, int(k))
            new.append(_row(st))
            outs.append(o)
            post.append(ps)
            sty.append(s)
        self.S[:, idx] = np.array(new, dtype=float).T
        rows[idx] = np.array(outs, dtype=float).reshape(-1, 2, 7)
        posture[idx] = post
        style[idx] = sty
