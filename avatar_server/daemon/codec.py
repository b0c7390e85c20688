"""The daemon's side of the wire codec (:mod:`avatar_server.wire`, protocol/SPEC.md).

Turns scene objects into the codec's values: an avatar's :class:`~avatar_server.wire.AvatarInfo`,
the hello, events, and a tick's solved avatars into sections, all encoded in one call
per joint tree (:class:`TickEncoder`, over :class:`~avatar_server.wire.BatchEncoder`). Pure.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import __version__
from ..transforms import quat_from_matrix
from ..wire import (
    AvatarInfo,
    AvatarStream,
    BatchEncoder,
    Event,
    EventKind,
    Hello,
    ReplayState,
    Section,
    encode_event,
    encode_hello,
)
from .scene import Avatar, SolvedAvatar

SERVER_NAME = f"avatar-server/{__version__}"


def avatar_info(a: Avatar) -> AvatarInfo:
    return AvatarInfo.from_skeleton(a.id, a.name, a.skeleton)


def hello_bytes(avatars: list[Avatar], t_s: float, max_client_message: int,
                replays: dict[int, ReplayState] | None = None) -> bytes:
    """The hello: this server, its avatars' skeletons (with the replay state of those
    served from a replay) and the quantization (SPEC 5)."""
    replays = replays or {}
    infos = tuple(replace(avatar_info(a), replay=replays.get(a.id)) for a in avatars)
    return encode_hello(Hello(SERVER_NAME, float(t_s), infos, max_client_message=int(max_client_message)))


def event_bytes(kind: EventKind, a: Avatar, t_s: float) -> bytes:
    """An event about an avatar; joined and skeleton_changed carry its skeleton."""
    info = avatar_info(a) if kind in (EventKind.AVATAR_JOINED, EventKind.SKELETON_CHANGED) else None
    return encode_event(Event(kind, a.id, float(t_s), info))


class TickEncoder:
    """Every avatar's wire stream; :meth:`encode` encodes a tick's solved avatars once for all
    clients, in one :class:`~avatar_server.wire.BatchEncoder` call per joint tree."""

    def __init__(self) -> None:
        self._batches: dict[tuple[int, ...], BatchEncoder] = {}
        self._of: dict[int, BatchEncoder] = {}

    def __contains__(self, avatar_id: int) -> bool:
        return avatar_id in self._of

    @property
    def streams(self) -> dict[int, AvatarStream]:
        """avatar id -> its stream (error bound, last frame)."""
        return {aid: b.stream(aid) for aid, b in self._of.items()}

    def new_stream(self, a: Avatar) -> AvatarStream:
        """A fresh stream for an avatar's current skeleton (its next section is a keyframe). Frame
        numbers continue after its previous stream's, so no client takes a new frame for a delta
        on an old one."""
        old = self._of.get(a.id)
        first = 1
        if old is not None:
            first = (old.stream(a.id).last_frame or 0) + 1
            self.drop(a.id)
        parents = tuple(int(p) for p in a.skeleton.parents)
        batch = self._batches.get(parents)
        if batch is None:
            batch = self._batches[parents] = BatchEncoder(parents)
        self._of[a.id] = batch
        return batch.add(a.id, a.skeleton, first_frame=first)

    def drop(self, avatar_id: int) -> None:
        batch = self._of.pop(avatar_id, None)
        if batch is not None:
            batch.remove(avatar_id)

    def encode(self, solved: list[SolvedAvatar], t_solve_s: float) -> list[Section]:
        """Each solved avatar (B = 1 poses) as the section every client gets (keyframe and delta),
        in the order given. Sensor ages are ms from each sensor's newest sample to ``t_solve_s``."""
        out: list[Section | None] = [None] * len(solved)
        groups: dict[int, list[int]] = {}
        for i, s in enumerate(solved):
            groups.setdefault(id(self._of[s.avatar.id]), []).append(i)
        for idx in groups.values():
            batch = self._of[solved[idx[0]].avatar.id]
            got = [solved[i] for i in idx]
            sensor_t = np.stack([s.sensor_t_s for s in got])
            with np.errstate(invalid="ignore"):
                ages = np.where(np.isfinite(sensor_t), 1e3 * (t_solve_s - sensor_t), np.inf)
            secs = batch.encode(
                [s.avatar.id for s in got], quat_from_matrix(np.concatenate([s.pose.local_rot for s in got])),
                np.concatenate([s.pose.root_pos_m for s in got]), [s.t_sample_s for s in got], float(t_solve_s),
                np.concatenate([s.pose.posture for s in got]), np.concatenate([s.pose.kneel_style for s in got]),
                np.stack([s.sensor_valid for s in got]), ages)
            for i, sec in zip(idx, secs, strict=True):
                out[i] = sec
        return out
