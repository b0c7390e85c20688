"""The daemon's side of the wire codec (:mod:`avatar_server.wire`, protocol/SPEC.md).

Turns scene objects into the codec's values: an avatar's :class:`~avatar_server.wire.AvatarInfo`,
the hello, events, and one solved avatar into the codec's frame, encoded once per
tick by the avatar's :class:`~avatar_server.wire.StreamEncoder`. Pure.
"""

from __future__ import annotations

import math
from dataclasses import replace

from .. import __version__
from ..wire import (
    AvatarFrame,
    AvatarInfo,
    Event,
    EventKind,
    Hello,
    ReplayState,
    Section,
    StreamEncoder,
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


def new_encoder(a: Avatar, previous: StreamEncoder | None = None) -> StreamEncoder:
    """A stream encoder for an avatar's current skeleton. Frame numbers continue after
    ``previous`` so no client can take a new frame for a delta on an old one."""
    first = (previous.last_frame or 0) + 1 if previous is not None else 1
    return StreamEncoder(a.skeleton, a.id, first_frame=first)


def encode_solved(encoder: StreamEncoder, s: SolvedAvatar, t_solve_s: float) -> Section:
    """One solved avatar as the section every client gets (keyframe and delta)."""
    ages = tuple(1e3 * (t_solve_s - t) if math.isfinite(t) else math.inf for t in s.sensor_t_s.tolist())
    frame = AvatarFrame.from_pose(s.pose, 0, s.t_sample_s, t_solve_s, tuple(s.sensor_valid.tolist()), ages)
    return encoder.encode(frame)
