"""The scene: the avatars being served, their newest sensor samples, and one solve tick.

Pure (no event loop, no clock): samples go in with :meth:`Scene.ingest`, a tick is
:meth:`Scene.snapshot` (copy the newest sample of every sensor, on the thread that
ingests) followed by :meth:`Scene.solve` (which may run on a worker thread, as it only
touches solver state). Avatars that share a solver, a skeleton and mounts (the same
source and body) form one :class:`SolveGroup` and are solved in one batched
``solver.solve`` call; each group keeps its per-avatar state (kneel, planted feet)
across ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..calibration import Mount, calibrate_from_pose, stack_mounts, typical_mounts
from ..errors import UsageError
from ..recording.frames import frames_from_samples
from ..sensors import Role, SensorFrames, SensorSample
from ..skeleton import Skeleton, build_skeleton
from ..solvers import make_solver
from ..solvers.batch import SkeletonBatch
from ..solvers.natural import CONTEXT_FLAGS
from ..solvers.pose import Pose
from .config import AvatarConfig
from .sources import SourceData

_GRIP_COLUMN = {Role.LEFT_HAND: 0, Role.RIGHT_HAND: 1}


class LatestInput:
    """The newest sample of each of one avatar's four sensors (sample-and-hold).

    fresh: a sample arrived since the last :meth:`Scene.snapshot`.
    """

    def __init__(self) -> None:
        self.position_m = np.zeros((4, 3))
        self.orientation_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
        self.valid = np.zeros(4, bool)
        self.seen = np.zeros(4, bool)
        self.grip = np.zeros(2)
        self.t_s = np.full(4, -np.inf)
        self.fresh = False

    @property
    def ready(self) -> bool:
        """Every sensor has sent a valid sample at least once (the solver needs one of each)."""
        return bool(self.seen.all())

    @property
    def newest_t_s(self) -> float:
        return float(self.t_s.max())

    def update(self, s: SensorSample) -> None:
        r = int(s.role)
        if s.t_s < self.t_s[r]:
            return  # an older sample than the one held: keep the newer
        self.t_s[r] = s.t_s
        # (on a few floats math.isfinite is several times faster than np.isfinite)
        good = (bool(s.valid) and all(map(math.isfinite, np.ravel(s.position_m).tolist()))
                and all(map(math.isfinite, np.ravel(s.orientation_wxyz).tolist())))
        self.valid[r] = good
        if good:
            self.position_m[r] = s.position_m
            self.orientation_wxyz[r] = s.orientation_wxyz
            self.seen[r] = True
        if r in _GRIP_COLUMN and s.grip is not None:
            self.grip[_GRIP_COLUMN[r]] = s.grip
        self.fresh = True


@dataclass
class Avatar:
    """One served avatar: wire id, config, source data and the skeleton and mounts solved with."""

    id: int
    cfg: AvatarConfig
    data: SourceData
    skeleton: Skeleton
    mounts: dict[Role, Mount]
    floor_y_m: float
    calibration: int = 0  # bumped by each "calibrate now", so a recalibrated avatar gets its own group
    latest: LatestInput = field(default_factory=LatestInput)
    context: dict = field(default_factory=lambda: dict.fromkeys(CONTEXT_FLAGS, False))

    @property
    def name(self) -> str:
        return self.cfg.name

    @property
    def group_key(self) -> tuple:
        if self.cfg.solver in BODY_BATCHING_SOLVERS and self.cfg.source.kind in VIRTUAL_SOURCES:
            # virtual actors never wait for hardware: all of them, whatever their bodies, in one batch
            return (self.cfg.solver, "virtual")
        return (self.cfg.solver, self.data.label, self.cfg.body, self.id if self.calibration else None,
                self.calibration)


def avatar_body_inputs(cfg: AvatarConfig, data: SourceData) -> tuple[Skeleton, dict[Role, Mount]]:
    """The skeleton and mounts for an avatar: the config's body (else the source's) with
    the source's mounts, else a calibration from its calibration samples, else typical."""
    body = cfg.body or data.body
    if data.mounts is not None and len(data.mounts) == 4:
        return build_skeleton(body), data.mounts
    if data.calibration:
        calib = calibrate_from_pose(frames_from_samples(data.calibration), body, data.floor_y_m)
        return calib.skeleton, calib.mounts
    return build_skeleton(body), typical_mounts()


BODY_BATCHING_SOLVERS = ("natural",)
"""Solvers that solve avatars of different bodies (a skeleton batch) in one call."""

VIRTUAL_SOURCES = ("recording", "bvh")
"""Sources that deliver samples by themselves (replays, virtual actors): never waiting for
hardware, so they can share a batch whose every member must be ready to solve."""


def _same_body(a: Avatar, b: Avatar) -> bool:
    """Whether two avatars have equal skeletons, mounts and floors (one skeleton serves both)."""
    if a.floor_y_m != b.floor_y_m or a.skeleton.names != b.skeleton.names:
        return False
    if not np.array_equal(a.skeleton.offsets_m, b.skeleton.offsets_m):
        return False
    return all(np.array_equal(a.mounts[r].segment_in_sensor_m, b.mounts[r].segment_in_sensor_m)
               and np.array_equal(a.mounts[r].sensor_from_segment_wxyz, b.mounts[r].sensor_from_segment_wxyz)
               for r in Role)


class SolveGroup:
    """Avatars solved together in one batch by one solver: the same skeleton and mounts,
    or, for a body-batching solver, any bodies (a skeleton batch, one row per member)."""

    def __init__(self, key: tuple, first: Avatar) -> None:
        self.key = key
        self.members: list[Avatar] = [first]
        self.rebuild()

    def rebuild(self) -> None:
        """A fresh solver for the members as they are now (after a join, leave or calibration)."""
        m = self.members
        first = m[0]
        if all(_same_body(a, first) for a in m[1:]):
            self.solver = make_solver(first.cfg.solver, first.skeleton, first.mounts, first.floor_y_m)
        else:
            self.solver = make_solver(first.cfg.solver, SkeletonBatch([a.skeleton for a in m]),
                                      stack_mounts([a.mounts for a in m]), np.array([a.floor_y_m for a in m]))
        self.solver.reset(len(m))

    def index(self, avatar: Avatar) -> int:
        return self.members.index(avatar)


@dataclass
class GroupInput:
    """What one group solves at a tick: its members and their frames (B avatars).

    sensor_t_s: (B, 4) time of each sensor's newest sample; sensor_valid: (B, 4)
    whether that sample was good.
    """

    group: SolveGroup
    members: list[Avatar]
    frames: SensorFrames
    sensor_t_s: np.ndarray
    sensor_valid: np.ndarray


@dataclass
class SolvedAvatar:
    """One avatar's result of a tick: its pose (B = 1), the time of its newest sample,
    and per sensor (Role order) the newest sample's time and whether it was good."""

    avatar: Avatar
    pose: Pose
    t_sample_s: float
    sensor_t_s: np.ndarray
    sensor_valid: np.ndarray


def _take(pose: Pose, b: int) -> Pose:
    return Pose(pose.root_pos_m[b:b + 1], pose.local_rot[b:b + 1], pose.posture[b:b + 1],
                pose.kneel_style[b:b + 1], pose.reached[b:b + 1])


class Scene:
    """The avatars, grouped for batched solving, and their newest inputs."""

    def __init__(self) -> None:
        self.avatars: dict[int, Avatar] = {}
        self.groups: dict[tuple, SolveGroup] = {}
        self._ids: dict[str, int] = {}  # name -> wire id, stable across reloads

    # --- membership ------------------------------------------------------------------

    def id_for(self, name: str) -> int:
        if name not in self._ids:
            self._ids[name] = max(self._ids.values(), default=-1) + 1
        return self._ids[name]

    def by_name(self, name: str) -> Avatar | None:
        i = self._ids.get(name)
        return self.avatars.get(i) if i is not None else None

    def add(self, cfg: AvatarConfig, data: SourceData) -> Avatar:
        if self.by_name(cfg.name) is not None:
            raise UsageError(f"avatar {cfg.name!r} is already in the scene")
        skel, mounts = avatar_body_inputs(cfg, data)
        a = Avatar(self.id_for(cfg.name), cfg, data, skel, mounts, data.floor_y_m)
        self.avatars[a.id] = a
        self._join(a)
        return a

    def remove(self, avatar_id: int) -> Avatar:
        a = self.avatars.pop(avatar_id)
        self._leave(a)
        return a

    def _join(self, a: Avatar) -> None:
        g = self.groups.get(a.group_key)
        if g is None:
            g = self.groups[a.group_key] = SolveGroup(a.group_key, a)
        else:
            g.members.append(a)
            g.rebuild()
        self._apply_contexts(g)

    def _leave(self, a: Avatar) -> None:
        g = self.groups[a.group_key]
        g.members.remove(a)
        if not g.members:
            del self.groups[a.group_key]
        else:
            g.rebuild()
            self._apply_contexts(g)

    @staticmethod
    def _apply_contexts(g: SolveGroup) -> None:
        # The batch size changed under the solver: give every member its context again.
        if hasattr(g.solver, "set_context"):
            for i, m in enumerate(g.members):
                g.solver.set_context(m.context, avatars=i, n_avatars=len(g.members))

    def group_of(self, a: Avatar) -> SolveGroup:
        return self.groups[a.group_key]

    # --- inputs ----------------------------------------------------------------------

    def ingest(self, avatar_id: int, samples: list[SensorSample]) -> None:
        latest = self.avatars[avatar_id].latest
        for s in samples:
            latest.update(s)

    @property
    def has_fresh_input(self) -> bool:
        return any(a.latest.fresh for a in self.avatars.values())

    def snapshot(self) -> list[GroupInput]:
        """The inputs of every group with a fresh sample whose members are all ready;
        clears the fresh flags. A group waits until each member has one good sample of
        every sensor, so its batch size never changes under the solver's state."""
        out = []
        for g in self.groups.values():
            members = list(g.members)
            if not any(a.latest.fresh for a in members) or not all(a.latest.ready for a in members):
                continue
            b = len(members)
            lat = [a.latest for a in members]
            frames = SensorFrames(
                np.array([x.newest_t_s for x in lat]),
                np.stack([x.position_m for x in lat]),
                np.stack([x.orientation_wxyz for x in lat]),
                np.stack([x.valid for x in lat]).reshape(b, 4),
                np.stack([x.grip for x in lat]).reshape(b, 2),
            )
            for x in lat:
                x.fresh = False
            out.append(GroupInput(g, members, frames, np.stack([x.t_s for x in lat]),
                                  frames.valid.copy()))
        return out

    @staticmethod
    def solve(inputs: list[GroupInput]) -> list[SolvedAvatar]:
        """Solve every group of a snapshot, one batched call per group."""
        out = []
        for gi in inputs:
            pose = gi.group.solver.solve(gi.frames)
            for b, a in enumerate(gi.members):
                out.append(SolvedAvatar(a, _take(pose, b), float(gi.frames.t_s[b]), gi.sensor_t_s[b],
                                        gi.sensor_valid[b]))
        return out

    # --- control ---------------------------------------------------------------------

    def set_context(self, avatar_id: int, **flags: bool | None) -> dict:
        """Update one avatar's kneel context (``casualty_nearby``, ``weapon_drawn``; None
        leaves a flag as it is) and give it to its solver; the context now in force."""
        a = self.avatars[avatar_id]
        g = self.group_of(a)
        if not hasattr(g.solver, "set_context"):
            raise UsageError(f"avatar {a.name!r} uses the {a.cfg.solver} solver, which takes no context")
        unknown = set(flags) - set(CONTEXT_FLAGS)
        if unknown:
            raise UsageError(f"unknown context {sorted(unknown)}; known: {', '.join(CONTEXT_FLAGS)}")
        a.context.update({k: bool(v) for k, v in flags.items() if v is not None})
        g.solver.set_context(a.context, avatars=g.index(a), n_avatars=len(g.members))
        return dict(a.context)

    def calibrate(self, avatar_id: int) -> Avatar:
        """Re-measure one avatar's mounts (and height, arm length) from its newest samples,
        taken as the calibration (H-Anim rest) pose; it then has its own solve group."""
        a = self.avatars[avatar_id]
        if not (a.latest.ready and a.latest.valid.all()):
            raise UsageError(f"avatar {a.name!r} has no valid sample of all four sensors to calibrate from")
        lat = a.latest
        frames = SensorFrames(np.array([lat.newest_t_s]), lat.position_m[None].copy(),
                              lat.orientation_wxyz[None].copy(), np.ones((1, 4), bool), lat.grip[None].copy())
        calib = calibrate_from_pose(frames, a.cfg.body, a.floor_y_m)
        self._leave(a)
        a.skeleton, a.mounts = calib.skeleton, calib.mounts
        a.calibration += 1
        self._join(a)
        return a
