"""The wire protocol, version 1 (``protocol/SPEC.md``): a pure msgpack codec.

Pure: bytes and arrays in, values out; times are passed in; no asyncio, no
sockets, no clock. Every malformed input raises
:class:`avatar_server.errors.ProtocolError` (an ``InputError``) whose ``code``
is an :class:`ErrorCode` to send back with :func:`error_for`.

Server side (the daemon)::

    enc = BatchEncoder(skeleton.parents)               # all avatars of one joint tree
    enc.add(avatar_id, skeleton)                       # a stream per avatar; reset(id), remove(id)
    secs = enc.encode(ids, local_quat, root_pos_m, t_sensor_s, t_solve_s, posture, kneel_style,
                      sensor_valid, sensor_age_ms)     # (B, ...) arrays: one Section per avatar, one call
    # or one avatar alone: StreamEncoder(skeleton, avatar_id).encode(AvatarFrame.from_pose(pose, i, ...))
    # once per tick, for all clients: sec.key (keyframe bytes), sec.delta (vs frame-1, or None)
    data = sec.bytes_for(client_last_frame)           # None -> key; frame-1 -> delta;
                                                      # older -> cached delta from it, or key
    msg = assemble_frame_message(seq, t_send_s, [data, ...])   # header + concatenation, no re-encoding
    encode_hello(Hello(server, t_s, (AvatarInfo.from_skeleton(id, name, skel), ...)))
    encode_event(Event(EventKind.SOURCE_LOST, avatar_id, t_s, sensor=2))
    encode_error(ErrorCode.BAD_FIELD, "why", request=msg_type)   # or error_for(exc, request)
    parse_client_message(data, token=config_token) -> Subscribe | SetRate | Context | Calibrate | Replay

Client side::

    dec = ClientDecoder()
    dec.decode(data) -> Hello | FrameMessage | Event | Error
    # FrameMessage.avatars: AvatarState (root_pos_m, local_quat (J, 4) wxyz, posture, ...);
    # FrameMessage.resync: avatars whose delta had no base -> send Subscribe again
    encode_client_message(Subscribe(avatars=None, rate_hz=None))

Modules: :mod:`.quantize` (the lattice, bit packing), :mod:`.messages` (the
values), :mod:`.codec` (bytes), :mod:`.encoder` (the frame encoder, all avatars of a
tick at once), :mod:`.reference` (the original one-avatar encoder it matches byte for
byte), :mod:`.twin` (JSON twins of the golden vectors).
"""

from .codec import (
    ClientDecoder,
    assemble_frame_message,
    encode_client_message,
    encode_error,
    encode_event,
    encode_hello,
    error_for,
    parse_client_message,
)
from .encoder import AvatarStream, BatchEncoder, Section, StreamEncoder
from .messages import (
    PROTOCOL_VERSION,
    AvatarFrame,
    AvatarInfo,
    AvatarState,
    Calibrate,
    Context,
    Error,
    ErrorCode,
    Event,
    EventKind,
    FrameMessage,
    Hello,
    MsgType,
    Replay,
    ReplayState,
    SetRate,
    Subscribe,
)
from .quantize import Quantization

__all__ = [
    "PROTOCOL_VERSION", "AvatarFrame", "AvatarInfo", "AvatarState", "AvatarStream", "BatchEncoder", "Calibrate",
    "ClientDecoder", "Context", "Error", "ErrorCode", "Event", "EventKind", "FrameMessage", "Hello", "MsgType",
    "Quantization", "Replay", "ReplayState", "Section", "SetRate", "StreamEncoder", "Subscribe",
    "assemble_frame_message", "encode_client_message", "encode_error", "encode_event", "encode_hello", "error_for",
    "parse_client_message",
]
