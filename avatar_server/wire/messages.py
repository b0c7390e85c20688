"""The values the wire protocol carries (``protocol/SPEC.md`` sections 3 and 5-8).

Plain frozen dataclasses; :mod:`avatar_server.wire.codec` turns them into bytes
and back. Units are in the field names (``_s`` seconds, ``_m`` metres, ``_ms``
milliseconds); quaternions are (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from .quantize import Quantization

PROTOCOL_VERSION = 1
"""The one protocol version this codec speaks."""

MAX_CLIENT_MESSAGE = 64 * 1024
"""Largest client message the server accepts, bytes (SPEC 9)."""

N_SENSORS = 4
"""Sensors per avatar, in ``avatar_server.sensors.Role`` order: head, pelvis, left hand, right hand."""

AGE_UNKNOWN_MS = 255
"""Sensor age meaning "255 ms or older, or never seen"."""


class MsgType(IntEnum):
    """Element 0 of every message (SPEC 3)."""

    HELLO = 0
    FRAME = 1
    EVENT = 2
    ERROR = 3
    SUBSCRIBE = 16
    SET_RATE = 17
    CONTEXT = 18
    CALIBRATE = 19
    REPLAY = 20


SERVER_TYPES = frozenset({MsgType.HELLO, MsgType.FRAME, MsgType.EVENT, MsgType.ERROR})
CLIENT_TYPES = frozenset({MsgType.SUBSCRIBE, MsgType.SET_RATE, MsgType.CONTEXT, MsgType.CALIBRATE, MsgType.REPLAY})
CONTROL_TYPES = frozenset({MsgType.CONTEXT, MsgType.CALIBRATE, MsgType.REPLAY})
"""Client messages that must carry the configured ``token``."""


class ErrorCode(IntEnum):
    """Error codes (SPEC 8). The server sends them in an error message; ProtocolError.code holds one."""

    MALFORMED = 1  # not msgpack, not [type, body], or a bad frame structure
    UNKNOWN_TYPE = 2  # element 0 is not a known message type for this direction
    BAD_FIELD = 3  # a missing, unknown, wrongly typed or out-of-range field
    TOO_LARGE = 4  # the message is longer than the limit (64 KiB for clients)
    UNAUTHORIZED = 5  # a control message without the right token
    UNSUPPORTED_VERSION = 6  # the peer speaks another protocol version
    UNKNOWN_AVATAR = 7  # an avatar id the server does not have
    NOT_AVAILABLE = 8  # the request is valid but cannot be done now (e.g. calibration without data)
    INTERNAL = 9  # the server failed; not the client's fault


FATAL_CODES = frozenset({ErrorCode.UNSUPPORTED_VERSION, ErrorCode.INTERNAL})
"""Codes after which the server closes the connection (after sending the error)."""


class EventKind(IntEnum):
    """Event kinds (SPEC 7)."""

    AVATAR_JOINED = 0  # with ``info``
    AVATAR_LEFT = 1
    SKELETON_CHANGED = 2  # with ``info``; the avatar's next section is a keyframe
    CALIBRATION_CHANGED = 3
    SOURCE_LOST = 4  # with ``sensor``
    SOURCE_BACK = 5  # with ``sensor``
    REPLAY_STATE = 6  # with ``replay``


EVENTS_WITH_INFO = frozenset({EventKind.AVATAR_JOINED, EventKind.SKELETON_CHANGED})
EVENTS_WITH_SENSOR = frozenset({EventKind.SOURCE_LOST, EventKind.SOURCE_BACK})
EVENTS_WITH_REPLAY = frozenset({EventKind.REPLAY_STATE})

REPLAY_ACTIONS = ("play", "pause", "seek", "rate")
MAX_REPLAY_RATE = 16.0

POSTURE_NAMES = ("standing", "knee_bending", "knee_on_ground")
KNEEL_STYLE_NAMES = ("medical", "firing")


# --- server -> client ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayState:
    """Where a replayed avatar's source is (SPEC 7, replay_state): position_s seconds from
    the start of the replay in [0, duration_s], the playback speed factor, paused or not.
    Between events a client extrapolates: position_s + (t - event t_s) * rate while playing."""

    position_s: float
    duration_s: float
    rate: float
    paused: bool


@dataclass(frozen=True)
class AvatarInfo:
    """One avatar's skeleton as announced in the hello or an event.

    joints: names in wire order; parents: parent index per joint (-1 for the root);
    offsets_m: (x, y, z) rest offset of each joint from its parent in the parent's
    frame (the root's is its rest position), metres.
    """

    avatar_id: int
    name: str
    joints: tuple[str, ...]
    parents: tuple[int, ...]
    offsets_m: tuple[tuple[float, float, float], ...]
    replay: ReplayState | None = None  # in the hello, for an avatar served from a replay

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @classmethod
    def from_skeleton(cls, avatar_id: int, name: str, skeleton) -> AvatarInfo:
        """From an ``avatar_server.skeleton.Skeleton``."""
        return cls(int(avatar_id), str(name), tuple(skeleton.names),
                   tuple(int(p) for p in skeleton.parents),
                   tuple((float(x), float(y), float(z)) for x, y, z in skeleton.offsets_m))


@dataclass(frozen=True)
class Hello:
    """The first message on every connection (SPEC 5)."""

    server: str
    t_s: float
    avatars: tuple[AvatarInfo, ...]
    quantization: Quantization = field(default_factory=Quantization)
    protocol: int = PROTOCOL_VERSION
    max_client_message: int = MAX_CLIENT_MESSAGE


@dataclass(frozen=True, eq=False)
class AvatarFrame:
    """One solved avatar frame, the input of ``StreamEncoder.encode``.

    t_sensor_s: timestamp of the sensor data the frame was solved from; t_solve_s:
    when the solve finished (same clock). posture: 0 standing, 1 knee-bending,
    2 knee-on-ground; kneel_style: 0 medical, 1 firing. sensor_valid and
    sensor_age_ms: per sensor in Role order (age saturates at 255).
    root_pos_m: (3,); local_quat: (J, 4) local rotations (w, x, y, z).
    """

    t_sensor_s: float
    t_solve_s: float
    root_pos_m: np.ndarray
    local_quat: np.ndarray
    posture: int = 0
    kneel_style: int = 0
    sensor_valid: tuple[bool, bool, bool, bool] = (True, True, True, True)
    sensor_age_ms: tuple[float, float, float, float] = (0, 0, 0, 0)

    @classmethod
    def from_pose(cls, pose, i: int, t_sensor_s: float, t_solve_s: float,
                  sensor_valid=(True, True, True, True), sensor_age_ms=(0, 0, 0, 0),
                  local_quat: np.ndarray | None = None) -> AvatarFrame:
        """Frame ``i`` of a ``solvers.Pose``. Pass ``local_quat`` (B, J, 4) when already computed."""
        q = pose.local_quat()[i] if local_quat is None else local_quat[i]
        return cls(float(t_sensor_s), float(t_solve_s), np.asarray(pose.root_pos_m[i], dtype=float), q,
                   int(pose.posture[i]), int(pose.kneel_style[i]),
                   tuple(bool(v) for v in sensor_valid), tuple(sensor_age_ms))


@dataclass(frozen=True, eq=False)
class AvatarState:
    """One decoded avatar section of a frame message, and the state it leaves.

    Wire fields: avatar_id, frame (this avatar's frame number), back (0 for a
    keyframe, else the delta's base is frame - back), t_sensor_s, solve_us
    (t_solve - t_sensor in microseconds), posture, kneel_style, sensor_valid,
    sensor_age_ms, root_wire (the root integers as sent: absolute for a keyframe,
    the difference for a delta), joints_blob (the bit-packed rotations).

    Decoded: root_lattice (3,) and lattice (J, 4) int are the state after this
    section; root_pos_m (3,) and local_quat (J, 4) (w, x, y, z) their values;
    changed: the joints this section set (all of them for a keyframe).
    """

    avatar_id: int
    frame: int
    back: int
    t_sensor_s: float
    solve_us: int
    posture: int
    kneel_style: int
    sensor_valid: tuple[bool, ...]
    sensor_age_ms: tuple[int, ...]
    root_wire: tuple[int, int, int]
    joints_blob: bytes
    root_lattice: np.ndarray
    lattice: np.ndarray
    root_pos_m: np.ndarray
    local_quat: np.ndarray
    changed: tuple[int, ...]

    @property
    def is_keyframe(self) -> bool:
        return self.back == 0

    @property
    def t_solve_s(self) -> float:
        return self.t_sensor_s + self.solve_us * 1e-6


@dataclass(frozen=True, eq=False)
class FrameMessage:
    """One tick for one client: every subscribed avatar that has a new frame.

    resync: avatar ids whose section was a delta this decoder could not apply
    (no state, or state for another base frame); they are not in ``avatars``.
    A client that sees any should send a new subscribe (SPEC 6.4).
    """

    seq: int
    t_send_s: float
    avatars: tuple[AvatarState, ...]
    resync: tuple[int, ...] = ()


@dataclass(frozen=True)
class Event:
    """Something happened to an avatar (SPEC 7). info for joined/skeleton_changed, sensor for
    source_*, replay for replay_state."""

    kind: EventKind
    avatar_id: int
    t_s: float
    info: AvatarInfo | None = None
    sensor: int | None = None
    replay: ReplayState | None = None


@dataclass(frozen=True)
class Error:
    """An error reply (SPEC 8). request: the client message type it answers, if any."""

    code: ErrorCode
    message: str
    request: int | None = None
    fatal: bool = False


# --- client -> server ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Subscribe:
    """Subscribe to some avatars (None: all, including ones that join later); forces keyframes."""

    avatars: tuple[int, ...] | None = None
    rate_hz: float | None = None
    protocol: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class SetRate:
    """Ask for at most ``rate_hz`` frames per second per avatar (None: the server's full rate)."""

    rate_hz: float | None


@dataclass(frozen=True)
class Context:
    """Context for an avatar's kneel choice (control message: needs the token). None = unchanged."""

    token: str
    avatar_id: int
    casualty_nearby: bool | None = None
    weapon_drawn: bool | None = None


@dataclass(frozen=True)
class Calibrate:
    """Calibrate an avatar now (control message: needs the token)."""

    token: str
    avatar_id: int


@dataclass(frozen=True)
class Replay:
    """Control an avatar's replay (control message: needs the token). action: "play",
    "pause", "seek" (with position_s, seconds from the start) or "rate" (with rate, a speed
    factor in (0, 16])."""

    token: str
    avatar_id: int
    action: str
    position_s: float | None = None
    rate: float | None = None


ServerMessage = Hello | FrameMessage | Event | Error
ClientMessage = Subscribe | SetRate | Context | Calibrate | Replay
