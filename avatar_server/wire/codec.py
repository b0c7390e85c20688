"""Bytes in, values out: the msgpack codec of protocol version 1 (``protocol/SPEC.md``).

Pure: no clock (every time is passed in), no asyncio, no sockets. See the
package docstring (:mod:`avatar_server.wire`) for how the daemon uses it.

Encoder side (server): the section packers (:func:`pack_section`, the key and
delta blobs; :mod:`.encoder` turns solved frames into sections, all avatars of a tick
at once); :func:`assemble_frame_message` glues prebuilt section bytes behind a message
header without re-encoding; :func:`encode_hello`, :func:`encode_event` and
:func:`encode_error` make the rest; :func:`parse_client_message` checks what
clients send and raises :class:`ProtocolError` with an :class:`ErrorCode`.

Decoder side (client): :class:`ClientDecoder` keeps the hello, the avatar
list and each avatar's reconstruction state, and applies keyframes and deltas.
"""

from __future__ import annotations

import hmac
import math
import struct
from typing import Any

import msgpack
import numpy as np

from ..errors import ProtocolError
from .messages import (
    AGE_UNKNOWN_MS,
    EVENTS_WITH_INFO,
    EVENTS_WITH_REPLAY,
    EVENTS_WITH_SENSOR,
    FATAL_CODES,
    MAX_CLIENT_MESSAGE,
    MAX_REPLAY_RATE,
    N_SENSORS,
    PROTOCOL_VERSION,
    REPLAY_ACTIONS,
    AvatarInfo,
    AvatarState,
    Calibrate,
    ClientMessage,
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
    ServerMessage,
    SetRate,
    Subscribe,
)
from .quantize import (
    BitWriter,
    Quantization,
    check_points,
    key_blob_bytes,
    mask_fields,
    pack_fields,
    quat_from_lattice,
    signed_width,
)

MAX_TOKEN_BYTES = 256
MAX_SUBSCRIBE_AVATARS = 4096
MAX_RATE_HZ = 1000.0
ABSOLUTE_CODE = 15  # delta blob: this 4-bit code means "absolute lattice point follows"

_F64 = struct.Struct(">d")


# --- low-level msgpack ---------------------------------------------------------------------------


def _packb(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _array_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x90 | n,))
    if n < 1 << 16:
        return b"\xdc" + n.to_bytes(2, "big")
    return b"\xdd" + n.to_bytes(4, "big")


def _float64(x: float) -> bytes:
    return b"\xcb" + _F64.pack(float(x))


def _unpack(data: bytes, what: str) -> Any:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(ErrorCode.MALFORMED, f"{what}: expected bytes, got {type(data).__name__}")
    try:
        return msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True,
                               ext_hook=_reject_ext)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise ProtocolError(ErrorCode.MALFORMED, f"{what}: not a single msgpack object ({exc})") from None


def _reject_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(ErrorCode.MALFORMED, f"msgpack ext type {code} is not used by this protocol")


def _split(obj: Any, what: str) -> tuple[int, list]:
    if not isinstance(obj, list) or not obj or type(obj[0]) is not int:
        raise ProtocolError(ErrorCode.MALFORMED, f"{what}: a message is an array [type, ...]")
    return obj[0], obj


# --- field checks (every failure is a ProtocolError) -------------------------------------------


def _int(v: Any, name: str, lo: int, hi: int, code: ErrorCode = ErrorCode.BAD_FIELD) -> int:
    if type(v) is not int or not lo <= v <= hi:
        raise ProtocolError(code, f"{name} must be an integer in [{lo}, {hi}], not {v!r}")
    return v


def _num(v: Any, name: str, code: ErrorCode = ErrorCode.BAD_FIELD) -> float:
    if type(v) not in (int, float) or not math.isfinite(v):
        raise ProtocolError(code, f"{name} must be a finite number, not {v!r}")
    return float(v)


def _str(v: Any, name: str, max_bytes: int, code: ErrorCode = ErrorCode.BAD_FIELD) -> str:
    if type(v) is not str or len(v.encode("utf-8")) > max_bytes:
        raise ProtocolError(code, f"{name} must be a string of at most {max_bytes} bytes")
    return v


def _bool(v: Any, name: str, code: ErrorCode = ErrorCode.BAD_FIELD) -> bool:
    if type(v) is not bool:
        raise ProtocolError(code, f"{name} must be true or false, not {v!r}")
    return v


def _map(v: Any, name: str, required: set[str], optional: set[str], strict: bool,
         code: ErrorCode = ErrorCode.BAD_FIELD) -> dict:
    if not isinstance(v, dict):
        raise ProtocolError(code, f"{name} must be a map")
    missing = required - v.keys()
    if missing:
        raise ProtocolError(code, f"{name} is missing {sorted(missing)}")
    if strict:
        unknown = v.keys() - required - optional
        if unknown:
            raise ProtocolError(code, f"{name} has unknown field(s) {sorted(unknown)}")
    return v


def _list(v: Any, name: str, max_len: int, code: ErrorCode = ErrorCode.BAD_FIELD) -> list:
    if not isinstance(v, list) or len(v) > max_len:
        raise ProtocolError(code, f"{name} must be an array of at most {max_len} items")
    return v


# --- sections: the per-avatar part of a frame message --------------------------------------------


def _flags(posture: int, kneel_style: int, valid: tuple[bool, ...]) -> int:
    f = (int(posture) & 3) | ((int(kneel_style) & 1) << 2)
    for i, v in enumerate(valid):
        if v:
            f |= 1 << (3 + i)
    return f


def _ages(age_ms: tuple[float, ...]) -> bytes:
    out = bytearray(N_SENSORS)
    for i, a in enumerate(age_ms):
        a = float(a)
        out[i] = AGE_UNKNOWN_MS if not math.isfinite(a) or a >= AGE_UNKNOWN_MS else max(0, round(a))
    return bytes(out)


def pack_section(avatar_id: int, frame: int, back: int, t_sensor_s: float, solve_us: int, flags: int,
                 ages: bytes, root: tuple[int, int, int], joints_blob: bytes) -> bytes:
    """One section's bytes from its wire fields (SPEC 6.1)."""
    return (b"\x99" + _packb(avatar_id) + _packb(frame) + _packb(back) + _float64(t_sensor_s)
            + _packb(solve_us) + _packb(flags) + _packb(ages) + _packb(list(root)) + _packb(joints_blob))


def _point_values(pts: np.ndarray, q_: Quantization) -> np.ndarray:
    """(n, 4) lattice points -> (n,) ints k << 3b | (v0 + V) << 2b | (v1 + V) << b | (v2 + V)."""
    b, vm = q_.rot_bits, q_.v_max
    return (pts[:, 0] << 3 * b) | ((pts[:, 1] + vm) << 2 * b) | ((pts[:, 2] + vm) << b) | (pts[:, 3] + vm)


def pack_key_blob(points, q_: Quantization) -> bytes:
    """The keyframe joint blob (SPEC 6.2): per joint a 2-bit index, then three rot_bits-bit (v + V)."""
    pts = np.asarray(points, dtype=np.int64).reshape(-1, 4)
    return pack_fields(_point_values(pts, q_), np.full(len(pts), 2 + 3 * q_.rot_bits))


def _signed_widths(dv: np.ndarray) -> np.ndarray:
    """Row-wise :func:`signed_width` of an (n, 3) int array."""
    mag = np.where(dv >= 0, dv, ~dv)
    return np.frexp(mag.astype(float))[1].max(axis=1).astype(np.int64) + 1


def delta_changes(base, new) -> list:
    """The canonical changes from lattice ``base`` to ``new`` ((J, 4) of (k, v0, v1, v2)), in joint
    order: (j, None, (dv0, dv1, dv2)) when the index is kept and the differences fit 15 bits,
    else (j, (k, v0, v1, v2)) for the absolute point."""
    base, new = np.asarray(base, dtype=np.int64), np.asarray(new, dtype=np.int64)
    out = []
    for j in np.flatnonzero((base != new).any(axis=1)).tolist():
        dv = new[j, 1:] - base[j, 1:]
        if base[j, 0] == new[j, 0] and signed_width(*dv.tolist()) <= ABSOLUTE_CODE:
            out.append((j, None, tuple(dv.tolist())))
        else:
            out.append((j, tuple(new[j].tolist())))
    return out


def pack_delta_blob(n_joints: int, changes, q_: Quantization) -> bytes:
    """The delta joint blob (SPEC 6.3) from ``changes`` as :func:`delta_changes` gives them
    (the reference version, one joint at a time; :func:`_delta_blob_fast` must agree)."""
    bw = BitWriter()
    changed = {ch[0] for ch in changes}
    for j in range(n_joints):
        bw.write(int(j in changed), 1)
    b, vm = q_.rot_bits, q_.v_max
    for ch in changes:
        if ch[1] is not None:
            k, a, c, d = ch[1]
            bw.write(ABSOLUTE_CODE, 4)
            bw.write(k, 2)
            for v in (a, c, d):
                bw.write(v + vm, b)
        else:
            w = signed_width(*ch[2])
            bw.write(w - 1, 4)
            for v in ch[2]:
                bw.write_signed(v, w)
    return bw.getvalue()


def _delta_blob_fast(base: np.ndarray, new: np.ndarray, q_: Quantization) -> bytes:
    """:func:`pack_delta_blob` of :func:`delta_changes`, vectorized (the encoder's hot path)."""
    changed = (base != new).any(axis=1)
    idx = np.flatnonzero(changed)
    b_, n_ = base[idx], new[idx]
    dv = n_[:, 1:] - b_[:, 1:]
    w = _signed_widths(dv) if len(idx) else np.zeros(0, dtype=np.int64)
    absolute = (b_[:, 0] != n_[:, 0]) | (w > ABSOLUTE_CODE)
    b = q_.rot_bits
    wc = np.where(absolute, 1, w)
    m = (1 << wc) - 1
    diff = ((wc - 1) << 3 * wc) | ((dv[:, 0] & m) << 2 * wc) | ((dv[:, 1] & m) << wc) | (dv[:, 2] & m)
    vals = np.where(absolute, (ABSOLUTE_CODE << (2 + 3 * b)) | _point_values(n_, q_), diff)
    widths = np.where(absolute, 6 + 3 * b, 4 + 3 * wc)
    mv, mw = mask_fields(changed)
    return pack_fields(np.concatenate([mv, vals]), np.concatenate([mw, widths]))


def assemble_frame_message(seq: int, t_send_s: float, sections: list[bytes]) -> bytes:
    """A frame message from prebuilt section bytes (SPEC 6): header, then the sections as they are."""
    return (b"\x94\x01" + _packb(int(seq)) + _float64(t_send_s) + _array_header(len(sections))
            + b"".join(sections))


# --- hello, events, errors -----------------------------------------------------------------------


def _replay_map(r: ReplayState) -> dict:
    return {"position_s": float(r.position_s), "duration_s": float(r.duration_s), "rate": float(r.rate),
            "paused": bool(r.paused)}


def _info_map(info: AvatarInfo) -> dict:
    m = {"id": info.avatar_id, "name": info.name, "joints": list(info.joints),
         "parents": list(info.parents), "offsets_m": [list(map(float, o)) for o in info.offsets_m]}
    if info.replay is not None:
        m["replay"] = _replay_map(info.replay)
    return m


def encode_hello(hello: Hello) -> bytes:
    """The hello message (SPEC 5)."""
    return _packb([int(MsgType.HELLO), {
        "protocol": hello.protocol, "server": hello.server, "t_s": float(hello.t_s),
        "quantization": hello.quantization.to_dict(), "max_client_message": hello.max_client_message,
        "avatars": [_info_map(a) for a in hello.avatars]}])


def encode_event(event: Event) -> bytes:
    """An event message (SPEC 7)."""
    kind = EventKind(event.kind)
    body: dict = {"event": int(kind), "avatar": int(event.avatar_id), "t_s": float(event.t_s)}
    if kind in EVENTS_WITH_INFO:
        if event.info is None:
            raise ValueError(f"event {kind.name} needs info")
        body["info"] = _info_map(event.info)
    if kind in EVENTS_WITH_SENSOR:
        if event.sensor is None:
            raise ValueError(f"event {kind.name} needs sensor")
        body["sensor"] = int(event.sensor)
    if kind in EVENTS_WITH_REPLAY:
        if event.replay is None:
            raise ValueError(f"event {kind.name} needs replay")
        body["replay"] = _replay_map(event.replay)
    return _packb([int(MsgType.EVENT), body])


def encode_error(code: int, message: str, request: int | None = None, fatal: bool | None = None) -> bytes:
    """An error message (SPEC 8). fatal defaults to whether the code is one after which the server closes."""
    code = ErrorCode(code)
    body: dict = {"code": int(code), "message": str(message)}
    if request is not None:
        body["request"] = int(request)
    body["fatal"] = bool(code in FATAL_CODES) if fatal is None else bool(fatal)
    return _packb([int(MsgType.ERROR), body])


def error_for(exc: ProtocolError, request: int | None = None) -> bytes:
    """The error message answering a ProtocolError from :func:`parse_client_message`."""
    return encode_error(exc.code, str(exc), request)


# --- client messages -----------------------------------------------------------------------------


def encode_client_message(msg: ClientMessage) -> bytes:
    """A client message (SPEC 9); optional fields that are None are left out."""
    if isinstance(msg, Subscribe):
        body: dict = {"protocol": msg.protocol}
        if msg.avatars is not None:
            body["avatars"] = [int(a) for a in msg.avatars]
        if msg.rate_hz is not None:
            body["rate_hz"] = float(msg.rate_hz)
        return _packb([int(MsgType.SUBSCRIBE), body])
    if isinstance(msg, SetRate):
        return _packb([int(MsgType.SET_RATE), {"rate_hz": None if msg.rate_hz is None else float(msg.rate_hz)}])
    if isinstance(msg, Context):
        body = {"token": msg.token, "avatar": int(msg.avatar_id)}
        if msg.casualty_nearby is not None:
            body["casualty_nearby"] = bool(msg.casualty_nearby)
        if msg.weapon_drawn is not None:
            body["weapon_drawn"] = bool(msg.weapon_drawn)
        return _packb([int(MsgType.CONTEXT), body])
    if isinstance(msg, Calibrate):
        return _packb([int(MsgType.CALIBRATE), {"token": msg.token, "avatar": int(msg.avatar_id)}])
    if isinstance(msg, Replay):
        body = {"token": msg.token, "avatar": int(msg.avatar_id), "action": str(msg.action)}
        if msg.position_s is not None:
            body["position_s"] = float(msg.position_s)
        if msg.rate is not None:
            body["rate"] = float(msg.rate)
        return _packb([int(MsgType.REPLAY), body])
    raise TypeError(f"not a client message: {msg!r}")


def _rate(v: Any) -> float | None:
    if v is None:
        return None
    r = _num(v, "rate_hz")
    if not 0.0 < r <= MAX_RATE_HZ:
        raise ProtocolError(ErrorCode.BAD_FIELD, f"rate_hz must be in (0, {MAX_RATE_HZ:g}], not {r!r}")
    return r


def _opt_bool(v: Any, name: str) -> bool | None:
    return None if v is None else _bool(v, name)


def _token(body: dict, expected: str | None) -> str:
    if "token" not in body or body["token"] is None:
        raise ProtocolError(ErrorCode.UNAUTHORIZED, "control messages need the token from the server's config")
    tok = _str(body["token"], "token", MAX_TOKEN_BYTES)
    if expected is not None and not hmac.compare_digest(tok.encode("utf-8"), expected.encode("utf-8")):
        raise ProtocolError(ErrorCode.UNAUTHORIZED, "wrong token")
    return tok


_CLIENT_FIELDS: dict[MsgType, tuple[set[str], set[str]]] = {
    MsgType.SUBSCRIBE: ({"protocol"}, {"avatars", "rate_hz"}),
    MsgType.SET_RATE: ({"rate_hz"}, set()),
    MsgType.CONTEXT: ({"avatar"}, {"token", "casualty_nearby", "weapon_drawn"}),
    MsgType.CALIBRATE: ({"avatar"}, {"token"}),
    MsgType.REPLAY: ({"avatar", "action"}, {"token", "position_s", "rate"}),
}

_REPLAY_FIELD = {"seek": "position_s", "rate": "rate"}
"""The one extra field a replay action needs (play and pause take none)."""


def _replay(tok: str, avatar: int, body: dict) -> Replay:
    action = _str(body["action"], "action", 16)
    if action not in REPLAY_ACTIONS:
        raise ProtocolError(ErrorCode.BAD_FIELD, f"replay action must be one of {', '.join(REPLAY_ACTIONS)}, "
                                                 f"not {action!r}")
    need = _REPLAY_FIELD.get(action)
    for name in ("position_s", "rate"):
        if name == need and body.get(name) is None:
            raise ProtocolError(ErrorCode.BAD_FIELD, f"replay {action} needs {name}")
        if name != need and name in body:
            raise ProtocolError(ErrorCode.BAD_FIELD, f"replay {action} takes no {name}")
    value = None if need is None else _num(body[need], need)
    if need == "rate" and not 0.0 < value <= MAX_REPLAY_RATE:
        raise ProtocolError(ErrorCode.BAD_FIELD, f"rate must be in (0, {MAX_REPLAY_RATE:g}], not {value!r}")
    return Replay(tok, avatar, action, value if need == "position_s" else None, value if need == "rate" else None)


def parse_client_message(data: bytes, token: str | None = None,
                         max_size: int = MAX_CLIENT_MESSAGE) -> ClientMessage:
    """Check and decode one client message (SPEC 9); any fault raises ProtocolError with its code.

    token: the configured control token; when given, context and calibrate
    messages must carry it (compared in constant time). Without it only its
    presence and type are checked and the caller compares ``msg.token``.
    """
    if isinstance(data, str):
        raise ProtocolError(ErrorCode.MALFORMED, "client messages are binary websocket frames, not text")
    if len(data) > max_size:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"client message of {len(data)} bytes is over {max_size}")
    typ, obj = _split(_unpack(data, "client message"), "client message")
    if typ not in _CLIENT_FIELDS:
        raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"unknown client message type {typ}")
    typ = MsgType(typ)
    if len(obj) != 2:
        raise ProtocolError(ErrorCode.MALFORMED, f"{typ.name.lower()}: expected [type, {{fields}}]")
    required, optional = _CLIENT_FIELDS[typ]
    body = _map(obj[1], typ.name.lower(), required, optional, strict=True)
    if typ is MsgType.SUBSCRIBE:
        version = _int(body["protocol"], "protocol", 0, 2**31)
        if version != PROTOCOL_VERSION:
            raise ProtocolError(ErrorCode.UNSUPPORTED_VERSION,
                                f"this server speaks protocol {PROTOCOL_VERSION}, not {version}")
        avatars = body.get("avatars")
        if avatars is not None:
            avatars = tuple(_int(a, "avatars[]", 0, 2**32 - 1)
                            for a in _list(avatars, "avatars", MAX_SUBSCRIBE_AVATARS))
        return Subscribe(avatars, _rate(body.get("rate_hz")), version)
    if typ is MsgType.SET_RATE:
        return SetRate(_rate(body["rate_hz"]))
    avatar = _int(body["avatar"], "avatar", 0, 2**32 - 1)
    tok = _token(body, token)
    if typ is MsgType.CONTEXT:
        return Context(tok, avatar, _opt_bool(body.get("casualty_nearby"), "casualty_nearby"),
                       _opt_bool(body.get("weapon_drawn"), "weapon_drawn"))
    if typ is MsgType.REPLAY:
        return _replay(tok, avatar, body)
    return Calibrate(tok, avatar)


# --- the client's decoder ------------------------------------------------------------------------


class _AvatarTrack:
    """One avatar's decoded state: frame, lattice points (as a list and (J, 4) ints), their unit
    quaternions (J, 4), root integers."""

    __slots__ = ("frame", "lattice", "points", "quats", "root")

    def __init__(self, frame: int, points: list, root: tuple[int, int, int], lattice: np.ndarray,
                 quats: np.ndarray):
        self.frame, self.points, self.root, self.lattice, self.quats = frame, points, root, lattice, quats


def _parse_info(v: Any, where: str) -> AvatarInfo:
    m = _map(v, where, {"id", "name", "joints", "parents", "offsets_m"}, set(), strict=False,
             code=ErrorCode.MALFORMED)
    bad = ErrorCode.MALFORMED
    aid = _int(m["id"], f"{where}.id", 0, 2**32 - 1, bad)
    name = _str(m["name"], f"{where}.name", 1024, bad)
    joints = tuple(_str(s, f"{where}.joints[]", 256, bad) for s in _list(m["joints"], f"{where}.joints", 1024, bad))
    n = len(joints)
    if n == 0:
        raise ProtocolError(bad, f"{where}: an avatar needs at least one joint")
    parents = _list(m["parents"], f"{where}.parents", n, bad)
    offsets = _list(m["offsets_m"], f"{where}.offsets_m", n, bad)
    if len(parents) != n or len(offsets) != n:
        raise ProtocolError(bad, f"{where}: joints, parents and offsets_m must have the same length")
    par = tuple(_int(p, f"{where}.parents[{j}]", -1, j - 1, bad) for j, p in enumerate(parents))
    if par[0] != -1:
        raise ProtocolError(bad, f"{where}: joint 0 must be the root (parent -1)")
    offs = []
    for o in offsets:
        o = _list(o, f"{where}.offsets_m[]", 3, bad)
        if len(o) != 3:
            raise ProtocolError(bad, f"{where}: each offset is [x, y, z]")
        offs.append(tuple(_num(x, f"{where}.offsets_m[]", bad) for x in o))
    replay = _parse_replay(m["replay"], f"{where}.replay") if m.get("replay") is not None else None
    return AvatarInfo(aid, name, joints, par, tuple(offs), replay)


def _parse_replay(v: Any, where: str) -> ReplayState:
    bad = ErrorCode.MALFORMED
    m = _map(v, where, {"position_s", "duration_s", "rate", "paused"}, set(), strict=False, code=bad)
    return ReplayState(_num(m["position_s"], f"{where}.position_s", bad), _num(m["duration_s"], f"{where}.duration_s",
                       bad), _num(m["rate"], f"{where}.rate", bad), _bool(m["paused"], f"{where}.paused", bad))


class ClientDecoder:
    """Decode the server's messages on one connection, keeping what they imply.

    hello: the hello (None until it arrives); avatars: id -> AvatarInfo (from the
    hello and the joined / left / skeleton_changed events). For frames, each
    avatar's lattice state is kept; a keyframe replaces it, a delta applies to
    it only when the state's frame is the delta's base (else the avatar id is
    listed in ``FrameMessage.resync`` and its state is dropped).
    Any malformed message raises ProtocolError and changes no state.
    """

    def __init__(self) -> None:
        self.hello: Hello | None = None
        self.avatars: dict[int, AvatarInfo] = {}
        self._tracks: dict[int, _AvatarTrack] = {}

    def state(self, avatar_id: int) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(frame, root_pos_m (3,), local_quat (J, 4)) last decoded for an avatar, or None."""
        t = self._tracks.get(avatar_id)
        if t is None or self.hello is None:
            return None
        q_ = self.hello.quantization
        return t.frame, np.array(t.root, dtype=float) * q_.root_step_m, t.quats.copy()

    def decode(self, message: bytes) -> ServerMessage:
        typ, obj = _split(_unpack(message, "server message"), "server message")
        if typ == MsgType.FRAME:
            return self._frame(obj)
        if typ not in (MsgType.HELLO, MsgType.EVENT, MsgType.ERROR):
            raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"unknown server message type {typ}")
        if len(obj) != 2:
            raise ProtocolError(ErrorCode.MALFORMED, "expected [type, {fields}]")
        if typ == MsgType.HELLO:
            return self._hello(obj[1])
        if typ == MsgType.EVENT:
            return self._event(obj[1])
        return self._error(obj[1])

    def _hello(self, body: Any) -> Hello:
        bad = ErrorCode.MALFORMED
        m = _map(body, "hello", {"protocol", "server", "t_s", "quantization", "max_client_message", "avatars"},
                 set(), strict=False, code=bad)
        version = _int(m["protocol"], "hello.protocol", 0, 2**31, bad)
        if version != PROTOCOL_VERSION:
            raise ProtocolError(ErrorCode.UNSUPPORTED_VERSION,
                                f"the server speaks protocol {version}; this decoder speaks {PROTOCOL_VERSION}")
        qm = _map(m["quantization"], "hello.quantization", {"rot_bits", "root_step_m"}, set(), strict=False, code=bad)
        try:
            q_ = Quantization(_int(qm["rot_bits"], "rot_bits", 8, 15, bad), _num(qm["root_step_m"], "root_step_m", bad))
        except ValueError as exc:
            raise ProtocolError(bad, f"hello.quantization: {exc}") from None
        infos = tuple(_parse_info(a, f"hello.avatars[{i}]")
                      for i, a in enumerate(_list(m["avatars"], "hello.avatars", 4096, bad)))
        hello = Hello(_str(m["server"], "hello.server", 1024, bad), _num(m["t_s"], "hello.t_s", bad), infos, q_,
                      version, _int(m["max_client_message"], "hello.max_client_message", 0, 2**31, bad))
        self.hello = hello
        self.avatars = {a.avatar_id: a for a in infos}
        self._tracks.clear()
        return hello

    def _event(self, body: Any) -> Event:
        bad = ErrorCode.MALFORMED
        m = _map(body, "event", {"event", "avatar", "t_s"}, set(), strict=False, code=bad)
        kind = EventKind(_int(m["event"], "event.event", 0, max(EventKind), bad))
        aid = _int(m["avatar"], "event.avatar", 0, 2**32 - 1, bad)
        info = sensor = None
        if kind in EVENTS_WITH_INFO:
            if "info" not in m:
                raise ProtocolError(bad, f"event {kind.name.lower()} needs info")
            info = _parse_info(m["info"], "event.info")
            if info.avatar_id != aid:
                raise ProtocolError(bad, "event.info.id differs from event.avatar")
        if kind in EVENTS_WITH_SENSOR:
            if "sensor" not in m:
                raise ProtocolError(bad, f"event {kind.name.lower()} needs sensor")
            sensor = _int(m["sensor"], "event.sensor", 0, N_SENSORS - 1, bad)
        replay = None
        if kind in EVENTS_WITH_REPLAY:
            if "replay" not in m:
                raise ProtocolError(bad, f"event {kind.name.lower()} needs replay")
            replay = _parse_replay(m["replay"], "event.replay")
        ev = Event(kind, aid, _num(m["t_s"], "event.t_s", bad), info, sensor, replay)
        if info is not None:
            self.avatars[aid] = info
            self._tracks.pop(aid, None)
        elif kind is EventKind.AVATAR_LEFT:
            self.avatars.pop(aid, None)
            self._tracks.pop(aid, None)
        return ev

    def _error(self, body: Any) -> Error:
        bad = ErrorCode.MALFORMED
        m = _map(body, "error", {"code", "message", "fatal"}, set(), strict=False, code=bad)
        raw = _int(m["code"], "error.code", 0, 2**31, bad)
        try:
            code: Any = ErrorCode(raw)
        except ValueError:
            code = raw  # a newer server's code: keep the number
        request = m.get("request")
        if request is not None:
            request = _int(request, "error.request", 0, 255, bad)
        return Error(code, _str(m["message"], "error.message", 65536, bad), request, _bool(m["fatal"], "fatal", bad))

    def _frame(self, obj: list) -> FrameMessage:
        bad = ErrorCode.MALFORMED
        if self.hello is None:
            raise ProtocolError(bad, "a frame message before the hello")
        if len(obj) != 4:
            raise ProtocolError(bad, "a frame message is [1, seq, t_send_s, [sections]]")
        seq = _int(obj[1], "frame.seq", 0, 2**64 - 1, bad)
        t_send = _num(obj[2], "frame.t_send_s", bad)
        sections = _list(obj[3], "frame.sections", 1 << 16, bad)
        # decode everything first, commit state after: a malformed message changes nothing
        pending: dict[int, _AvatarTrack] = {}
        out, resync, dropped = [], [], []
        for i, sec in enumerate(sections):
            got = self._section(sec, f"frame.sections[{i}]", pending)
            if isinstance(got, int):
                resync.append(got)
                dropped.append(got)
                continue
            state, track = got
            pending[state.avatar_id] = track
            out.append(state)
        for aid in dropped:
            self._tracks.pop(aid, None)
        self._tracks.update(pending)
        return FrameMessage(seq, t_send, tuple(out), tuple(resync))

    def _section(self, sec: Any, where: str, pending: dict) -> tuple[AvatarState, _AvatarTrack] | int:
        bad = ErrorCode.MALFORMED
        if not isinstance(sec, list) or len(sec) != 9:
            raise ProtocolError(bad, f"{where}: a section is an array of 9")
        aid = _int(sec[0], f"{where}.avatar", 0, 2**32 - 1, bad)
        info = self.avatars.get(aid)
        if info is None:
            raise ProtocolError(ErrorCode.UNKNOWN_AVATAR, f"{where}: avatar {aid} was never announced")
        if aid in pending:
            raise ProtocolError(bad, f"{where}: avatar {aid} twice in one message")
        frame = _int(sec[1], f"{where}.frame", 0, 2**64 - 1, bad)
        back = _int(sec[2], f"{where}.back", 0, frame, bad)
        t_sensor = _num(sec[3], f"{where}.t_sensor_s", bad)
        solve_us = _int(sec[4], f"{where}.solve_us", -(2**63), 2**63 - 1, bad)
        flags = _int(sec[5], f"{where}.flags", 0, 127, bad)
        if flags & 3 == 3:
            raise ProtocolError(bad, f"{where}: posture 3 is not defined")
        ages = sec[6]
        if not isinstance(ages, bytes) or len(ages) != N_SENSORS:
            raise ProtocolError(bad, f"{where}.ages must be bin of {N_SENSORS} bytes")
        root_w = _list(sec[7], f"{where}.root", 3, bad)
        if len(root_w) != 3:
            raise ProtocolError(bad, f"{where}.root must be 3 integers")
        root_w = tuple(_int(v, f"{where}.root[]", -(2**63), 2**63 - 1, bad) for v in root_w)
        blob = sec[8]
        if not isinstance(blob, bytes):
            raise ProtocolError(bad, f"{where}.joints must be bin")
        q_ = self.hello.quantization
        n = info.n_joints
        if back == 0:
            lattice = self._key_points(blob, n, q_, where)
            check_points(lattice, q_, where)
            points, changed, root = lattice.tolist(), tuple(range(n)), root_w
            quats = quat_from_lattice(lattice, q_)
        else:
            base = self._tracks.get(aid)
            if base is None or base.frame != frame - back:
                return aid
            points, changed, rows = self._apply_delta(blob, base.points, q_, where)
            root = (base.root[0] + root_w[0], base.root[1] + root_w[1], base.root[2] + root_w[2])
            lattice, quats = base.lattice.copy(), base.quats.copy()
            if changed:  # an unchanged point keeps its quaternion: the same integers give the same floats
                lattice[list(changed)] = rows
                quats[list(changed)] = quat_from_lattice(lattice[list(changed)], q_)
        track = _AvatarTrack(frame, points, root, lattice, quats)
        state = AvatarState(
            avatar_id=aid, frame=frame, back=back, t_sensor_s=t_sensor, solve_us=solve_us,
            posture=flags & 3, kneel_style=(flags >> 2) & 1,
            sensor_valid=tuple(bool(flags >> (3 + i) & 1) for i in range(N_SENSORS)),
            sensor_age_ms=tuple(ages), root_wire=root_w, joints_blob=blob,
            root_lattice=np.array(root, dtype=np.int64), lattice=track.lattice,
            root_pos_m=np.array(root, dtype=float) * q_.root_step_m,
            local_quat=quats.copy(), changed=changed)
        return state, track

    @staticmethod
    def _key_points(blob: bytes, n: int, q_: Quantization, where: str) -> np.ndarray:
        if len(blob) != key_blob_bytes(n, q_):
            raise ProtocolError(ErrorCode.MALFORMED, f"{where}: a keyframe blob for {n} joints is "
                                f"{key_blob_bytes(n, q_)} bytes, not {len(blob)}")
        b = q_.rot_bits
        bits = np.unpackbits(np.frombuffer(blob, dtype=np.uint8))[: n * (2 + 3 * b)].reshape(n, 2 + 3 * b)
        k = bits[:, 0].astype(np.int64) * 2 + bits[:, 1]
        v = bits[:, 2:].reshape(n, 3, b).astype(np.int64) @ (1 << np.arange(b - 1, -1, -1, dtype=np.int64))
        return np.column_stack([k, v - q_.v_max])

    @staticmethod
    def _apply_delta(blob: bytes, base: list, q_: Quantization, where: str) -> tuple[list, tuple[int, ...], list]:
        """(points, changed joints, their new points) of a delta blob (SPEC 6.3) on ``base``;
        the bit fields are read straight off one big integer."""
        n = len(base)
        acc, left = int.from_bytes(blob, "big"), 8 * len(blob)
        if n > left:
            raise ProtocolError(ErrorCode.MALFORMED, f"{where}: the bit stream ends early")
        left -= n
        mask = acc >> left
        b, vm = q_.rot_bits, q_.v_max
        kw, vmask = 2 + 3 * b, (1 << b) - 1
        points = list(base)
        changed = tuple(j for j, c in enumerate(format(mask, f"0{n}b")) if c == "1")
        rows = []
        for j in changed:
            if left < 4:
                raise ProtocolError(ErrorCode.MALFORMED, f"{where}: the bit stream ends early")
            left -= 4
            code = (acc >> left) & 15
            if code == ABSOLUTE_CODE:
                if left < kw:
                    raise ProtocolError(ErrorCode.MALFORMED, f"{where}: the bit stream ends early")
                left -= kw
                f = acc >> left
                p = ((f >> 3 * b) & 3, ((f >> 2 * b) & vmask) - vm, ((f >> b) & vmask) - vm, (f & vmask) - vm)
            else:
                w = code + 1
                if left < 3 * w:
                    raise ProtocolError(ErrorCode.MALFORMED, f"{where}: the bit stream ends early")
                left -= 3 * w
                f, m, top = acc >> left, (1 << w) - 1, w - 1
                d0, d1, d2 = (f >> 2 * w) & m, (f >> w) & m, f & m
                k, a, c, d = base[j]
                p = (k, a + d0 - ((d0 >> top) << w), c + d1 - ((d1 >> top) << w), d + d2 - ((d2 >> top) << w))
            points[j] = p
            rows.append(p)
        if left >= 8:
            raise ProtocolError(ErrorCode.MALFORMED, f"{where}: {left // 8} stray bytes after the delta")
        if rows and max(max(abs(p[1]), abs(p[2]), abs(p[3])) for p in rows) > vm:
            raise ProtocolError(ErrorCode.MALFORMED,
                                f"{where}: a joint rotation is off the lattice (index or component out of range)")
        return points, changed, rows
