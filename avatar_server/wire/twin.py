"""JSON twins of wire messages, for the golden vectors in ``protocol/vectors/``.

``to_twin(message)`` gives a JSON-ready dict of a decoded message (floats as
decoded, bytes as hex, every wire integer as sent, plus decoded values such as
quaternions for people to read); ``from_twin(twin)`` encodes one back to bytes
through the same packers the server uses. A decoder in any language passes the
vectors when it decodes each ``.bin`` to its ``.json`` (floats within 1e-9).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .codec import (
    _flags,
    assemble_frame_message,
    encode_client_message,
    encode_error,
    encode_event,
    encode_hello,
    pack_delta_blob,
    pack_key_blob,
    pack_section,
)
from .messages import (
    KNEEL_STYLE_NAMES,
    POSTURE_NAMES,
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
    Replay,
    ReplayState,
    SetRate,
    Subscribe,
)
from .quantize import Quantization


def _replay(r: ReplayState) -> dict:
    return {"position_s": r.position_s, "duration_s": r.duration_s, "rate": r.rate, "paused": r.paused}


def _replay_from(d: dict | None) -> ReplayState | None:
    return None if d is None else ReplayState(d["position_s"], d["duration_s"], d["rate"], d["paused"])


def _info(a: AvatarInfo) -> dict:
    d = {"id": a.avatar_id, "name": a.name, "joints": list(a.joints), "parents": list(a.parents),
         "offsets_m": [list(o) for o in a.offsets_m]}
    if a.replay is not None:
        d["replay"] = _replay(a.replay)
    return d


def _info_from(d: dict) -> AvatarInfo:
    return AvatarInfo(d["id"], d["name"], tuple(d["joints"]), tuple(d["parents"]),
                      tuple(tuple(o) for o in d["offsets_m"]), _replay_from(d.get("replay")))


def _section(s: AvatarState, info: AvatarInfo | None, q: Quantization) -> dict:
    names = info.joints if info is not None else None
    out: dict[str, Any] = {
        "avatar": s.avatar_id, "frame": s.frame, "back": s.back, "t_sensor_s": s.t_sensor_s,
        "solve_us": s.solve_us, "t_solve_s": s.t_solve_s, "posture": s.posture,
        "posture_name": POSTURE_NAMES[s.posture], "kneel_style": s.kneel_style,
        "kneel_style_name": KNEEL_STYLE_NAMES[s.kneel_style], "sensor_valid": list(s.sensor_valid),
        "sensor_age_ms": list(s.sensor_age_ms), "root": list(s.root_wire),
        "root_pos_m": s.root_pos_m.tolist(), "joints_hex": s.joints_blob.hex(),
    }
    if s.is_keyframe:
        out["points"] = s.lattice.tolist()
    else:
        changes = []
        for j, entry in _delta_entries(s, q):
            d = {"joint": j, "name": names[j] if names else None}
            d.update(entry)
            changes.append(d)
        out["changes"] = changes
    out["local_quat_wxyz"] = s.local_quat.tolist()
    return out


def _delta_entries(s: AvatarState, q: Quantization) -> list:
    """Each changed joint's wire entry, read back from the section's blob."""
    from .codec import ABSOLUTE_CODE
    from .quantize import BitReader
    n = len(s.lattice)
    br = BitReader(s.joints_blob, "twin")
    br.read(n)
    out = []
    for j in s.changed:
        code = br.read(4)
        if code == ABSOLUTE_CODE:
            out.append((j, {"point": [br.read(2)] + [br.read(q.rot_bits) - q.v_max for _ in range(3)]}))
        else:
            out.append((j, {"dv": [br.read_signed(code + 1) for _ in range(3)]}))
    return out


def to_twin(msg: Any, avatars: dict[int, AvatarInfo] | None = None, quantization: Quantization | None = None) -> dict:
    """The JSON twin of a decoded message. ``avatars`` and ``quantization`` (from the decoder) name joints."""
    if isinstance(msg, Hello):
        return {"type": "hello", "protocol": msg.protocol, "server": msg.server, "t_s": msg.t_s,
                "quantization": msg.quantization.to_dict(), "max_client_message": msg.max_client_message,
                "avatars": [_info(a) for a in msg.avatars]}
    if isinstance(msg, FrameMessage):
        secs = []
        for s in msg.avatars:
            secs.append(_section(s, (avatars or {}).get(s.avatar_id), quantization or Quantization()))
        return {"type": "frame", "seq": msg.seq, "t_send_s": msg.t_send_s, "avatars": secs,
                "resync": list(msg.resync)}
    if isinstance(msg, Event):
        d: dict[str, Any] = {"type": "event", "event": int(msg.kind), "event_name": EventKind(msg.kind).name.lower(),
                             "avatar": msg.avatar_id, "t_s": msg.t_s}
        if msg.info is not None:
            d["info"] = _info(msg.info)
        if msg.sensor is not None:
            d["sensor"] = msg.sensor
        if msg.replay is not None:
            d["replay"] = _replay(msg.replay)
        return d
    if isinstance(msg, Error):
        d = {"type": "error", "code": int(msg.code), "code_name": ErrorCode(msg.code).name.lower(),
             "message": msg.message, "fatal": msg.fatal}
        if msg.request is not None:
            d["request"] = msg.request
        return d
    if isinstance(msg, Subscribe):
        d = {"type": "subscribe", "protocol": msg.protocol}
        if msg.avatars is not None:
            d["avatars"] = list(msg.avatars)
        if msg.rate_hz is not None:
            d["rate_hz"] = msg.rate_hz
        return d
    if isinstance(msg, SetRate):
        return {"type": "set_rate", "rate_hz": msg.rate_hz}
    if isinstance(msg, Context):
        d = {"type": "context", "token": msg.token, "avatar": msg.avatar_id}
        if msg.casualty_nearby is not None:
            d["casualty_nearby"] = msg.casualty_nearby
        if msg.weapon_drawn is not None:
            d["weapon_drawn"] = msg.weapon_drawn
        return d
    if isinstance(msg, Calibrate):
        return {"type": "calibrate", "token": msg.token, "avatar": msg.avatar_id}
    if isinstance(msg, Replay):
        d = {"type": "replay", "token": msg.token, "avatar": msg.avatar_id, "action": msg.action}
        if msg.position_s is not None:
            d["position_s"] = msg.position_s
        if msg.rate is not None:
            d["rate"] = msg.rate
        return d
    raise TypeError(f"no twin for {type(msg).__name__}")


def from_twin(t: dict, quantization: Quantization | None = None) -> bytes:
    """Encode a twin back to its bytes (frames: from points / changes, not from joints_hex)."""
    kind = t["type"]
    if kind == "hello":
        q = t["quantization"]
        return encode_hello(Hello(t["server"], t["t_s"], tuple(_info_from(a) for a in t["avatars"]),
                                  Quantization(q["rot_bits"], q["root_step_m"]), t["protocol"],
                                  t["max_client_message"]))
    if kind == "frame":
        q_ = quantization or Quantization()
        sections = []
        for s in t["avatars"]:
            n = len(s["local_quat_wxyz"])
            if s["back"] == 0:
                blob = pack_key_blob(np.array(s["points"], dtype=np.int64), q_)
            else:
                changes = [(c["joint"], tuple(c["point"])) if "point" in c else (c["joint"], None, tuple(c["dv"]))
                           for c in s["changes"]]
                blob = pack_delta_blob(n, changes, q_)
            sections.append(pack_section(s["avatar"], s["frame"], s["back"], s["t_sensor_s"], s["solve_us"],
                                         _flags(s["posture"], s["kneel_style"], tuple(s["sensor_valid"])),
                                         bytes(s["sensor_age_ms"]), tuple(s["root"]), blob))
        return assemble_frame_message(t["seq"], t["t_send_s"], sections)
    if kind == "event":
        return encode_event(Event(EventKind(t["event"]), t["avatar"], t["t_s"],
                                  _info_from(t["info"]) if "info" in t else None, t.get("sensor"),
                                  _replay_from(t.get("replay"))))
    if kind == "error":
        return encode_error(t["code"], t["message"], t.get("request"), t["fatal"])
    if kind == "subscribe":
        avatars = t.get("avatars")
        return encode_client_message(Subscribe(None if avatars is None else tuple(avatars), t.get("rate_hz"),
                                               t["protocol"]))
    if kind == "set_rate":
        return encode_client_message(SetRate(t["rate_hz"]))
    if kind == "context":
        return encode_client_message(Context(t["token"], t["avatar"], t.get("casualty_nearby"),
                                             t.get("weapon_drawn")))
    if kind == "calibrate":
        return encode_client_message(Calibrate(t["token"], t["avatar"]))
    if kind == "replay":
        return encode_client_message(Replay(t["token"], t["avatar"], t["action"], t.get("position_s"), t.get("rate")))
    raise ValueError(f"unknown twin type {kind!r}")
