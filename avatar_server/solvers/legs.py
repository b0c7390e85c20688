"""The paper's legs: a natural stance from the pelvis alone, and the kneeling
state machine (standing -> knee bending -> knee on ground and back).

Reading of the paper (docs/solvers.md, "Kneeling"):
- Standing: each foot flat on the floor under its hip (at the rest stance
  offset, turned with the pelvis's heading); the knee from the two-bone
  identity between hip and ankle, bending forward.
- Knee bending, entered when the hips drop below ``bend_enter`` of their
  standing height: the ball of each foot (the toe joint, frame B0) is pinned
  where it was; the ankle stays at its rest 90 degrees so shank and foot pivot
  together about the toe; the triangle thigh (u), knee-to-toe (l) and
  hip-to-toe (from the pelvis's height above the ground, dgl) gives the knee,
  hip and toe angles. Horizontal motion of the pelvis sensor is ignored: the
  hip keeps the horizontal offset from the toe it had on entry, and the root is
  recomputed (Root' = Root B^-1 B0) so the pinned toes stay put.
- Knee on ground, entered when a knee comes down to the floor: the lower legs
  stay fixed, the thigh turns about the knee by a4 = arcsin(K/u) with K the
  pelvis sensor's horizontal displacement since entry (taken with the sensor's
  hip height, so the hips can also sink), and the root is recomputed the same way.
- The recomputed root may drift ``KneelParams.follow_m`` from the sensor's; beyond
  that the pins slide after the user.
- Back up through the same states, with hysteresis on each threshold.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..skeleton import Skeleton
from ..transforms import axis_rotation, normalize, yaw_of
from .batch import SkeletonBatch
from .chains import aim, bone_end, hinge, hinge_angle_for_reach, smoothstep
from .pose import Posture

CONTACT_TOLERANCE_M = 0.005
SIT_BACK_SOFT_M = 0.03
KNEE_SIGN = 1.0  # knee flexion is a positive rotation about +X (shank swings to -Z)
X_AXIS = np.array([1.0, 0.0, 0.0])
Z_AXIS = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class KneelParams:
    """Thresholds of the kneeling state machine (fractions of the standing hip height).

    ``follow_m``: in the kneeling states the recomputed root (Root' = Root B^-1 B0) may
    drift this far from where the pelvis sensor puts it, horizontally (m); beyond that the
    pinned feet and knees slide after the user, so a user who moves about on their knees
    keeps their avatar (the paper leaves this to future work). ``inf``: pinned for good.
    """

    bend_enter: float = 0.60
    bend_exit: float = 0.66
    knee_contact_m: float = 0.05  # knee joint centre height above the floor when the knee is down
    ground_exit_m: float = 0.04  # the hips must rise this much above their knee-down height to leave
    follow_m: float = 0.02  # how far the recomputed root may drift from the sensor's, horizontally
    thigh_to_hip_height: bool = True  # on the ground, a4 also from the sensor's hip height (False: arcsin(K/u))


@dataclass(frozen=True)
class LegGeometry:
    """Rest geometry of both legs of a skeleton (index 0 = left, 1 = right).

    Built on a :class:`~avatar_server.solvers.batch.SkeletonBatch` of B skeletons, every
    per-leg array gains a leading avatar axis ((2, 3) -> (B, 2, 3)) and the scalar heights
    become (B,) arrays; the paper solver's functions take a single skeleton's geometry.
    """

    skeleton: Skeleton | SkeletonBatch

    @cached_property
    def joints(self) -> np.ndarray:
        """(2, 6): hip, knee, talocrural, tarsometatarsal, metatarsophalangeal, tarsal_interphalangeal."""
        names = ("hip", "knee", "talocrural", "tarsometatarsal", "metatarsophalangeal", "tarsal_interphalangeal")
        return np.stack([self.skeleton.indices(*(f"{s}_{n}" for n in names)) for s in "lr"])

    @cached_property
    def batched(self) -> bool:
        """Whether this is the geometry of a skeleton batch (arrays with a leading avatar axis)."""
        return self.skeleton.offsets_m.ndim == 3

    @cached_property
    def sacroiliac(self) -> int:
        return self.skeleton.index("sacroiliac")

    def _off(self, k: int) -> np.ndarray:
        return self.skeleton.offsets_m[..., self.joints[:, k], :]  # ([B,] 2, 3)

    @cached_property
    def hip_in_root(self) -> np.ndarray:
        """([B,] 2, 3) hip joint centres in the pelvis (root) frame."""
        return self.skeleton.offsets_m[..., self.sacroiliac, None, :] + self._off(0)

    @cached_property
    def thigh(self) -> np.ndarray:
        return self._off(1)

    @cached_property
    def shank(self) -> np.ndarray:
        return self._off(2)

    @cached_property
    def ankle_to_ball(self) -> np.ndarray:
        return self._off(3) + self._off(4)

    @cached_property
    def rest(self) -> np.ndarray:
        return self.skeleton.rest_positions_m

    def rest_of(self, k: int) -> np.ndarray:
        """([B,] 2, 3) rest positions of leg joint k (index into :attr:`joints`' columns) of both legs."""
        return self.rest[..., self.joints[:, k], :]

    @cached_property
    def hip_to_ankle_rest(self) -> np.ndarray:
        """([B,] 2, 3) horizontal stance offset from each hip to its ankle at rest."""
        v = self.rest_of(2) - self.rest_of(0)
        v[..., 1] = 0.0
        return v

    @cached_property
    def ankle_height(self) -> float | np.ndarray:
        """Rest height of the left ankle (m); (B,) for a batch."""
        return _scalar(self.rest[..., self.joints[0, 2], 1])

    @cached_property
    def standing_hip_height(self) -> float | np.ndarray:
        """Mean rest height of the hips (m); (B,) for a batch."""
        return _scalar(self.rest_of(0)[..., 1].mean(axis=-1))

    @cached_property
    def knee_to_ball_rest(self) -> np.ndarray:
        """([B,] 2, 3) rest vector from the ball of the foot up to the knee."""
        return self.rest_of(1) - self.rest_of(4)

    @cached_property
    def hip_to_knee_rest(self) -> np.ndarray:
        return self.rest_of(1) - self.rest_of(0)

    def each(self) -> list[LegGeometry]:
        """The geometry of each skeleton of a batch (of a single skeleton: [self])."""
        if not self.batched:
            return [self]
        return [LegGeometry(s) for s in self.skeleton.skeletons]


def _scalar(x: np.ndarray) -> float | np.ndarray:
    """A 0-d result as a Python float (a single skeleton), an array as is (a batch)."""
    return float(x) if np.ndim(x) == 0 else x


@dataclass
class LegState:
    """Per-avatar state of the kneeling state machine (B avatars)."""

    posture: np.ndarray  # (B,) Posture
    ball_pin: np.ndarray  # (B, 2, 3) pinned ball-of-foot positions (world)
    heading_pin: np.ndarray  # (B,) heading (rad) on entering knee bending
    hip_from_ball: np.ndarray  # (B, 2, 2) horizontal hip offset from the ball (heading frame: x, z)
    knee_fixed: np.ndarray  # (B, 2, 3) knee positions frozen on the ground
    lower_fixed: np.ndarray  # (B, 2, 3, 3) lower-leg world rotations frozen on the ground
    thigh_on_entry: np.ndarray  # (B, 2, 3, 3) thigh world rotations on touching the ground
    pelvis_on_entry: np.ndarray  # (B, 3) root position from the sensor on touching the ground
    hip_height_on_entry: np.ndarray  # (B,) hip height above the floor on touching the ground
    hip_height_on_bend: np.ndarray  # (B,) hip height above the floor on entering knee bending

    @classmethod
    def new(cls, n: int) -> LegState:
        eye = np.broadcast_to(np.eye(3), (n, 2, 3, 3)).copy()
        return cls(np.zeros(n, dtype=np.int64), np.zeros((n, 2, 3)), np.zeros(n), np.zeros((n, 2, 2)),
                   np.zeros((n, 2, 3)), eye, eye.copy(), np.zeros((n, 3)), np.zeros(n), np.zeros(n))


@dataclass
class LegSolution:
    """Leg joint rotations and the (possibly recomputed) root for B avatars."""

    local: np.ndarray  # (B, 2, 6, 3, 3) local rotations of the six leg joints
    root_pos: np.ndarray  # (B, 3)
    ball: np.ndarray  # (B, 2, 3) ball-of-foot world positions
    knee: np.ndarray  # (B, 2, 3)
    thigh_rot: np.ndarray  # (B, 2, 3, 3) world
    lower_rot: np.ndarray  # (B, 2, 3, 3) world rotation of the shank
    hip: np.ndarray  # (B, 2, 3)


def _heading(yaw: np.ndarray) -> np.ndarray:
    return axis_rotation("y", yaw)


def solve_standing(geom: LegGeometry, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float) -> LegSolution:
    """Feet flat under the hips, knees by the two-bone identity (batched over B)."""
    b = len(root_pos)
    yaw = yaw_of(root_rot)
    head = _heading(yaw)  # (B, 3, 3)
    hip = root_pos[:, None] + np.einsum("bij,kj->bki", root_rot, geom.hip_in_root)  # (B, 2, 3)
    ankle = hip + np.einsum("bij,kj->bki", head, geom.hip_to_ankle_rest)
    ankle[..., 1] = floor_y + geom.ankle_height
    local = np.broadcast_to(np.eye(3), (b, 2, 6, 3, 3)).copy()
    lateral = np.einsum("bij,bjk->bik", np.swapaxes(root_rot, -1, -2), head)[..., 0]  # heading x in root frame
    thigh_rot = np.empty((b, 2, 3, 3))
    lower_rot = np.empty((b, 2, 3, 3))
    knee = np.empty((b, 2, 3))
    for k in range(2):
        w = np.einsum("bji,bj->bi", root_rot, ankle[:, k] - hip[:, k])
        dist = np.linalg.norm(w, axis=-1)
        flex, _ = hinge_angle_for_reach(geom.thigh[k], geom.shank[k], dist, KNEE_SIGN)
        flex = np.maximum(flex, 0.0)
        w0 = bone_end(geom.thigh[k], geom.shank[k], flex, KNEE_SIGN)
        hip_local = aim(w0, np.broadcast_to(X_AXIS, w0.shape), w, lateral)
        knee_local = hinge(flex, KNEE_SIGN)
        thigh_rot[:, k] = root_rot @ hip_local
        lower_rot[:, k] = thigh_rot[:, k] @ knee_local
        local[:, k, 0] = hip_local
        local[:, k, 1] = knee_local
        local[:, k, 2] = np.swapaxes(lower_rot[:, k], -1, -2) @ head
        knee[:, k] = hip[:, k] + np.einsum("bij,j->bi", thigh_rot[:, k], geom.thigh[k])
    ankle_pos = knee + np.einsum("bkij,kj->bki", lower_rot, geom.shank)
    ball = ankle_pos + np.einsum("bij,kj->bki", head, geom.ankle_to_ball)
    return LegSolution(local, root_pos.copy(), ball, knee, thigh_rot, lower_rot, hip)


def _locals_from_world(root_rot, thigh_rot, lower_rot, head) -> np.ndarray:
    b = len(root_rot)
    local = np.broadcast_to(np.eye(3), (b, 2, 6, 3, 3)).copy()
    rt = np.swapaxes(root_rot, -1, -2)
    for k in range(2):
        local[:, k, 0] = rt @ thigh_rot[:, k]
        local[:, k, 1] = np.swapaxes(thigh_rot[:, k], -1, -2) @ lower_rot[:, k]
        # ankle and tarsometatarsal stay at rest (the fixed 90 degrees); the toes lie flat
        local[:, k, 4] = np.swapaxes(lower_rot[:, k], -1, -2) @ head
    return local


def contact_hip_forward(geom: LegGeometry, params: KneelParams) -> tuple[np.ndarray, np.ndarray]:
    """Where the hip is, relative to the pinned ball of the foot, when the knee meets
    the ground with the thigh upright: (forward offsets (2,), heights above the ball (2,))."""
    lt = np.linalg.norm(geom.knee_to_ball_rest, axis=-1)
    u = np.linalg.norm(geom.thigh, axis=-1)
    forward = np.sqrt(np.maximum(lt**2 - params.knee_contact_m**2, 0.0))
    return forward, params.knee_contact_m + u


def solve_knee_bending(geom: LegGeometry, state: LegState, root_rot: np.ndarray, root_pos: np.ndarray,
                       floor_y: float, params: KneelParams = KneelParams()) -> LegSolution:
    """Toes pinned, ankles at their rest angle, knee/hip/toe angles from the hip height.

    The hip's height comes from the pelvis sensor; its horizontal place does not
    (the paper ignores it): it moves from its offset on entry, in front of the
    pinned ball, to above the knee's ground contact as the hips go down.
    """
    head = _heading(state.heading_pin)
    fwd = head[..., 2]  # (B, 3)
    lateral = head[..., 0]
    hip_sensor = root_pos[:, None] + np.einsum("bij,kj->bki", root_rot, geom.hip_in_root)
    height = hip_sensor[..., 1] - state.ball_pin[..., 1]  # (B, 2)
    x_contact, h_contact = contact_hip_forward(geom, params)
    offset = state.hip_from_ball.copy()  # (B, 2, 2): (lateral, forward)
    if x_contact is not None:
        h_entry = state.hip_height_on_bend[:, None] - (state.ball_pin[..., 1] - floor_y)
        s = np.clip((h_entry - height) / np.maximum(h_entry - h_contact, 1e-6), 0.0, 1.0)
        offset[..., 1] += s * (x_contact - offset[..., 1])
    hip = state.ball_pin + np.einsum("bij,bkj->bki", head[..., [0, 2]], offset)
    hip[..., 1] = hip_sensor[..., 1]
    u = np.linalg.norm(geom.thigh, axis=-1)  # (2,)
    lt = np.linalg.norm(geom.knee_to_ball_rest, axis=-1)
    d_vec = hip - state.ball_pin
    d = np.clip(np.linalg.norm(d_vec, axis=-1), np.abs(u - lt) + 1e-6, u + lt - 1e-6)
    e1 = normalize(d_vec)
    n = normalize(fwd[:, None] - np.sum(fwd[:, None] * e1, axis=-1, keepdims=True) * e1)
    cos_a3 = np.clip((lt**2 + d**2 - u**2) / (2 * lt * d), -1.0, 1.0)
    sin_a3 = np.sqrt(1.0 - cos_a3**2)
    knee = state.ball_pin + lt[None, :, None] * (cos_a3[..., None] * e1 + sin_a3[..., None] * n)
    hip = state.ball_pin + d[..., None] * e1
    lat = np.broadcast_to(lateral[:, None], knee.shape)
    lower_rot = aim(np.broadcast_to(geom.knee_to_ball_rest, knee.shape), np.broadcast_to(X_AXIS, knee.shape),
                    knee - state.ball_pin, lat)
    thigh_rot = aim(np.broadcast_to(geom.hip_to_knee_rest, knee.shape), np.broadcast_to(X_AXIS, knee.shape),
                    knee - hip, lat)
    local = _locals_from_world(root_rot, thigh_rot, lower_rot, head)
    new_root = (hip - np.einsum("bij,kj->bki", root_rot, geom.hip_in_root)).mean(axis=1)
    return LegSolution(local, new_root, state.ball_pin.copy(), knee, thigh_rot, lower_rot, hip)


def solve_knee_on_ground(geom: LegGeometry, state: LegState, root_rot: np.ndarray, root_pos: np.ndarray,
                         floor_y: float, params: KneelParams = KneelParams()) -> LegSolution:
    """Lower legs frozen; the thighs turn about the knees by a4.

    The paper's a4 = arcsin(K/u), K the pelvis sensor's horizontal displacement since
    contact, is the turn of a thigh whose hip moves on its circle about the knee. We
    take a4 as the turn, seen from the side, from the hip on contact towards the point K
    ahead of it at the sensor's hip height: the same angle on that circle; inside it, as
    when the user sits back towards the heels, the thigh leans onto the circle at that
    height (:func:`_sit_back`) and the following slides the knees after the hips.
    """
    head = _heading(state.heading_pin)
    fwd = head[..., 2]
    k_disp = np.sum((root_pos - state.pelvis_on_entry) * fwd, axis=-1)  # (B,) K
    hip_y = root_pos[:, None, 1] + np.einsum("bj,kj->bk", root_rot[:, 1], geom.hip_in_root)  # the sensor's hips
    contact = -np.einsum("bkij,kj->bki", state.thigh_on_entry, geom.thigh)  # knee -> hip on contact
    k_contact = np.sum(contact * fwd[:, None], axis=-1)
    if params.thigh_to_hip_height:
        ahead = k_contact + k_disp[:, None]  # where the hip is ahead of the knee, from K
        height = hip_y - state.knee_fixed[..., 1]  # ... and above it, from the sensor
        ahead = _sit_back(ahead, height, np.hypot(k_contact, contact[..., 1]))
        a4 = np.arctan2(ahead, height) - np.arctan2(k_contact, contact[..., 1])  # (B, 2)
    else:  # as the paper writes it
        a4 = np.arcsin(np.clip(k_disp[:, None] / np.linalg.norm(geom.thigh, axis=-1), -1.0, 1.0))
    turn = head[:, None] @ axis_rotation("x", a4) @ np.swapaxes(head, -1, -2)[:, None]
    thigh_rot = turn @ state.thigh_on_entry
    knee = state.knee_fixed.copy()
    hip = knee - np.einsum("bkij,kj->bki", thigh_rot, geom.thigh)
    local = _locals_from_world(root_rot, thigh_rot, state.lower_fixed, head)
    new_root = (hip - np.einsum("bij,kj->bki", root_rot, geom.hip_in_root)).mean(axis=1)
    return LegSolution(local, new_root, state.ball_pin.copy(), knee, thigh_rot, state.lower_fixed.copy(), hip)


def _sit_back(ahead: np.ndarray, height: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """The hip's offset ahead of its knee (m, seen from the side) for a sensor's hip
    ``ahead`` and ``height`` above the knee, inside the thigh's circle of ``radius`` about it:
    the thigh cannot reach down there from where it points, so the hips sit back onto the
    circle at that height (people lower their hips onto their heels), or, for hips well
    ahead of the knee, forward onto it; a point on or outside the circle is kept. The circle's
    half-width at that height, sqrt(radius^2 - height^2), is softened by SIT_BACK_SOFT_M
    where it opens (no infinite speed as the hips first sink below an upright thigh)."""
    e = SIT_BACK_SOFT_M
    half = np.sqrt(np.maximum(radius * radius - height * height, 0.0) + e * e) - e
    w = smoothstep(ahead / np.maximum(half, 1e-12), 0.0, 1.0)  # 0 at the knee or behind, 1 from the circle's front
    return np.where(ahead <= 0.0, np.minimum(ahead, -half), np.where(ahead >= half, ahead, w * ahead - (1 - w) * half))


def _follow_shift(drift: np.ndarray, radius: float) -> np.ndarray:
    """(..., 3) horizontal shift that brings a root drift (recomputed root minus the sensor's)
    back within ``radius`` metres horizontally; zero within it."""
    d = drift * np.array([1.0, 0.0, 1.0])
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return -d * np.maximum(0.0, 1.0 - radius / np.maximum(n, 1e-12))


def _shift(sol: LegSolution, shift: np.ndarray) -> None:
    """Move a solution's world positions by (B, 3) ``shift`` (in place)."""
    sol.root_pos += shift
    for a in (sol.ball, sol.knee, sol.hip):
        a += shift[:, None]


def _select(mask: np.ndarray, a: LegSolution, b: LegSolution) -> LegSolution:
    """Per avatar: a where mask, else b."""
    out = {}
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        m = mask.reshape((-1,) + (1,) * (x.ndim - 1))
        out[name] = np.where(m, x, y)
    return LegSolution(**out)


@dataclass
class PaperLegs:
    """The paper's leg solver with its per-avatar kneeling state (B avatars)."""

    geom: LegGeometry
    params: KneelParams = field(default_factory=KneelParams)
    state: LegState | None = None

    def reset(self, n: int) -> None:
        self.state = LegState.new(n)

    def _hip_height(self, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float) -> np.ndarray:
        g = self.geom
        return (root_pos[:, None, 1] + np.einsum("bj,kj->bk", root_rot[:, 1], g.hip_in_root)).mean(axis=1) - floor_y

    def _pin(self, rows: np.ndarray | slice, standing: LegSolution, src: np.ndarray | slice,
             root_rot: np.ndarray, hip_h: np.ndarray) -> None:
        """Enter knee bending: pin the balls of the feet of the standing solution."""
        st = self.state
        yaw = yaw_of(root_rot[src])
        head = _heading(yaw)
        st.ball_pin[rows] = standing.ball[src]
        st.heading_pin[rows] = yaw
        rel = standing.hip[src] - standing.ball[src]
        st.hip_from_ball[rows] = np.einsum("bji,bkj->bki", head[..., [0, 2]], rel)
        st.hip_height_on_bend[rows] = hip_h[src]
        st.posture[rows] = Posture.KNEE_BENDING

    def _touch(self, rows, bend: LegSolution, src, root_pos: np.ndarray, hip_h: np.ndarray) -> None:
        """Enter knee on ground: freeze the lower legs where the knee-bending solution has them."""
        st = self.state
        st.knee_fixed[rows] = bend.knee[src]
        st.lower_fixed[rows] = bend.lower_rot[src]
        st.thigh_on_entry[rows] = bend.thigh_rot[src]
        st.pelvis_on_entry[rows] = root_pos[src]
        st.hip_height_on_entry[rows] = hip_h[src]
        st.posture[rows] = Posture.KNEE_ON_GROUND

    def solve(self, root_rot: np.ndarray, root_pos: np.ndarray, floor_y: float) -> LegSolution:
        """One tick for B avatars: update the state machine and solve the legs.

        Transitions are decided on the state at the start of the tick: standing ->
        knee bending (hips below ``bend_enter``), knee bending -> standing (above
        ``bend_exit``), knee on ground -> knee bending (hips risen by
        ``ground_exit_m``); then a knee-bending avatar whose knee reaches the floor
        goes to knee on ground in the same tick.
        """
        b = len(root_pos)
        if self.state is None or len(self.state.posture) != b:
            self.reset(b)
        st, p, g = self.state, self.params, self.geom
        hip_h = self._hip_height(root_rot, root_pos, floor_y)
        ratio = hip_h / g.standing_hip_height
        start = st.posture.copy()
        enter = (start == Posture.STANDING) & (ratio < p.bend_enter)
        leave = (start == Posture.KNEE_BENDING) & (ratio > p.bend_exit)
        standing = None  # (not needed when every avatar kneels on through this tick)
        if (leave | (start == Posture.STANDING)).any():
            standing = solve_standing(g, root_rot, root_pos, floor_y)
        if np.any(enter):
            self._pin(enter, standing, enter, root_rot, hip_h)
        st.posture[leave] = Posture.STANDING
        up = (start == Posture.KNEE_ON_GROUND) & (hip_h > st.hip_height_on_entry + p.ground_exit_m)
        st.posture[up] = Posture.KNEE_BENDING

        sol = standing
        if np.any(st.posture == Posture.KNEE_BENDING):
            bend = solve_knee_bending(g, st, root_rot, root_pos, floor_y, p)
            knee_h = bend.knee[..., 1].min(axis=1) - floor_y
            down = (st.posture == Posture.KNEE_BENDING) & (knee_h < p.knee_contact_m + CONTACT_TOLERANCE_M)
            if np.any(down):
                self._touch(down, bend, down, root_pos, hip_h)
            sol = bend if sol is None else _select(st.posture == Posture.KNEE_BENDING, bend, sol)
        if np.any(st.posture == Posture.KNEE_ON_GROUND):
            ground = solve_knee_on_ground(g, st, root_rot, root_pos, floor_y, p)
            sol = ground if sol is None else _select(st.posture == Posture.KNEE_ON_GROUND, ground, sol)
        if np.isfinite(p.follow_m) and np.any(st.posture != Posture.STANDING):
            shift = _follow_shift(sol.root_pos - root_pos, p.follow_m)
            shift[st.posture == Posture.STANDING] = 0.0
            self._slide(shift)
            _shift(sol, shift)
        return sol

    def _slide(self, shift: np.ndarray) -> None:
        """Move the pinned feet and knees by (B, 3) ``shift``: the avatar follows the user."""
        self.state.ball_pin += shift[:, None]
        self.state.knee_fixed += shift[:, None]

    def solve_sequence(self, root_rot: np.ndarray, root_pos: np.ndarray,
                       floor_y: float) -> tuple[LegSolution, np.ndarray]:
        """F consecutive frames of one avatar from a fresh state; the same result as F
        calls of :meth:`solve`. Standing stretches are solved in one vectorized call; the
        kneeling states, whose pins follow the user frame by frame, tick by tick.
        Returns (solution, posture (F,))."""
        n = len(root_pos)
        self.reset(1)
        ratio = self._hip_height(root_rot, root_pos, floor_y) / self.geom.standing_hip_height
        out = solve_standing(self.geom, root_rot, root_pos, floor_y)
        posture = np.zeros(n, dtype=np.int64)
        i = 0
        while i < n:
            down = np.flatnonzero(ratio[i:] < self.params.bend_enter)
            if not len(down):
                break
            i += int(down[0])
            while i < n:  # from entering knee bending until standing again
                sol = self.solve(root_rot[i : i + 1], root_pos[i : i + 1], floor_y)
                _write(out, sol, slice(i, i + 1), slice(0, 1))
                posture[i] = self.state.posture[0]
                i += 1
                if posture[i - 1] == Posture.STANDING:
                    break
        return out, posture


def _write(dst: LegSolution, src: LegSolution, rows: slice, src_rows: slice) -> None:
    for f in dst.__dataclass_fields__:
        getattr(dst, f)[rows] = getattr(src, f)[src_rows]
