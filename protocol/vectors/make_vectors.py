"""Write (or, with --check, verify) the golden vectors of protocol version 1.

Each vector is NAME.bin (one websocket message) beside NAME.json:

    {"direction": "server" | "client",
     "after": [names of vectors a server-side decoder must decode first, in order],
     "message": the JSON twin of the decoded message      (valid vectors)
     "reject": {"code": int, "code_name": str}             (vectors that must be refused)
     "reencode": false                                     (only where the twin cannot give the bytes back)}

The poses are synthetic and built only from exact arithmetic and math.sin/cos,
so the bytes do not depend on numpy's BLAS or on a solver's version.

    python protocol/vectors/make_vectors.py          # rewrite the vectors
    python protocol/vectors/make_vectors.py --check  # exit 1 if any file differs
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from avatar_server.joints import joint_table  # noqa: E402
from avatar_server.wire import (  # noqa: E402
    AvatarFrame,
    AvatarInfo,
    Calibrate,
    ClientDecoder,
    Context,
    ErrorCode,
    Event,
    EventKind,
    Hello,
    Replay,
    ReplayState,
    SetRate,
    StreamEncoder,
    Subscribe,
    assemble_frame_message,
    encode_client_message,
    encode_error,
    encode_event,
    encode_hello,
    parse_client_message,
)
from avatar_server.wire.twin import to_twin  # noqa: E402


class _Skel:
    """Just what StreamEncoder reads: names, parents, offsets_m."""

    def __init__(self, info: AvatarInfo):
        self.names = info.joints
        self.parents = np.array(info.parents)
        self.offsets_m = np.array(info.offsets_m)


def _infos() -> tuple[AvatarInfo, AvatarInfo]:
    t = joint_table()
    centres = t.default_centres_m
    offs = []
    for j, p in enumerate(t.parents):
        offs.append(tuple(float(v) for v in (centres[j] if p < 0 else centres[j] - centres[p])))
    a = AvatarInfo(1, "trainee-1", t.names, tuple(int(p) for p in t.parents), tuple(offs))
    b = AvatarInfo(2, "trainee-2", t.names, a.parents, tuple(tuple(v * 0.9375 for v in o) for o in offs))
    return a, b


def _quat(axis: tuple[float, float, float], deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    n = math.sqrt(sum(c * c for c in axis))
    s = math.sin(h) / n
    return (math.cos(h), axis[0] * s, axis[1] * s, axis[2] * s)


def _pose(info: AvatarInfo, phase: float) -> np.ndarray:
    """A walking-ish pose: a turned root, a bent spine, swinging arms and legs, curled fingers."""
    q = [(1.0, 0.0, 0.0, 0.0)] * info.n_joints
    ix = {n: i for i, n in enumerate(info.joints)}
    q[0] = _quat((0, 1, 0), 150.0 + 2 * phase)
    for n in ("vl5", "vl3", "vl1", "vt10", "vt6", "vt2", "vc6", "vc3"):
        q[ix[n]] = _quat((1, 0.1, 0), 2.5 + 0.5 * phase)
    q[ix["l_shoulder"]] = _quat((1, 0, 0.2), -30.0 + 4 * phase)
    q[ix["r_shoulder"]] = _quat((1, 0, -0.2), 30.0 - 4 * phase)
    q[ix["l_elbow"]] = _quat((1, 0, 0), -45.0 - phase)
    q[ix["r_elbow"]] = _quat((1, 0, 0), -20.0)
    q[ix["l_hip"]] = _quat((1, 0, 0), 25.0 - 3 * phase)
    q[ix["r_hip"]] = _quat((1, 0, 0), -25.0 + 3 * phase)
    q[ix["l_knee"]] = _quat((1, 0, 0), 10.0)
    q[ix["r_knee"]] = _quat((1, 0, 0), 40.0 - 2 * phase)
    for n in info.joints:
        if "interphalangeal" in n and n[0] in "lr" and "tarsal" not in n:
            q[ix[n]] = _quat((1, 0, 0), 20.0)
    return np.array(q)


def _frame(info: AvatarInfo, phase: float, t: float, posture: int = 0) -> AvatarFrame:
    return AvatarFrame(t_sensor_s=t, t_solve_s=t + 0.003125, root_pos_m=np.array([0.25 + 0.01 * phase, 0.93, -1.5]),
                       local_quat=_pose(info, phase), posture=posture, kneel_style=1,
                       sensor_valid=(True, True, phase < 2, True), sensor_age_ms=(4, 3, 12 + phase, 255))


def build() -> dict[str, tuple[bytes, dict]]:
    a, b = _infos()
    hello = Hello("avatar-server vectors", 1000.0, (a, b))
    out: dict[str, tuple[bytes, dict]] = {}
    enc = {i.avatar_id: StreamEncoder(_Skel(i), i.avatar_id, first_frame=41) for i in (a, b)}
    ticks = []
    for k, t in enumerate((1000.5, 1000.5 + 1 / 60, 1000.5 + 2 / 60)):
        ticks.append({i.avatar_id: enc[i.avatar_id].encode(_frame(i, float(k), t, posture=min(k, 1)))
                      for i in (a, b)})
    frames = {
        "frame_key": assemble_frame_message(900, 1000.505, [ticks[0][1].key, ticks[0][2].key]),
        "frame_delta": assemble_frame_message(901, 1000.522, [ticks[1][1].delta, ticks[1][2].delta]),
        "frame_mixed": assemble_frame_message(903, 1000.539, [ticks[2][1].bytes_for(ticks[0][1].frame),
                                                              ticks[2][2].key]),
    }
    after = {"frame_key": ["hello"], "frame_delta": ["hello", "frame_key"], "frame_mixed": ["hello", "frame_key"],
             "frame_resync": ["hello"]}
    frames["frame_resync"] = frames["frame_delta"]
    replayed = replace(a, replay=ReplayState(12.5, 64.25, 2.0, False))
    server = {"hello": encode_hello(hello), **frames,
              "hello_replay": encode_hello(Hello("avatar-server vectors", 1000.0, (replayed, b)))}
    skel_b2 = AvatarInfo(2, "trainee-2", b.joints, b.parents, tuple(tuple(v * 1.03125 for v in o) for o in b.offsets_m))
    server.update({
        "event_avatar_joined": encode_event(Event(EventKind.AVATAR_JOINED, 3, 1001.0,
                                                  AvatarInfo(3, "instructor", a.joints, a.parents, a.offsets_m))),
        "event_avatar_left": encode_event(Event(EventKind.AVATAR_LEFT, 2, 1002.0)),
        "event_skeleton_changed": encode_event(Event(EventKind.SKELETON_CHANGED, 2, 1003.0, skel_b2)),
        "event_calibration_changed": encode_event(Event(EventKind.CALIBRATION_CHANGED, 1, 1004.0)),
        "event_source_lost": encode_event(Event(EventKind.SOURCE_LOST, 1, 1005.0, sensor=2)),
        "event_source_back": encode_event(Event(EventKind.SOURCE_BACK, 1, 1005.25, sensor=2)),
        "event_replay_state": encode_event(Event(EventKind.REPLAY_STATE, 1, 1006.5,
                                                 replay=ReplayState(30.0, 64.25, 0.5, True))),
        "error_bad_field": encode_error(ErrorCode.BAD_FIELD, "subscribe has unknown field(s) ['rate']", 16),
        "error_unsupported_version": encode_error(ErrorCode.UNSUPPORTED_VERSION,
                                                  "this server speaks protocol 1, not 2", 16),
    })
    for name, data in server.items():
        dec = ClientDecoder()
        for prev in after.get(name, []):
            dec.decode(server[prev])
        twin = to_twin(dec.decode(data), dec.avatars, dec.hello.quantization if dec.hello else None)
        meta = {"direction": "server", "after": after.get(name, []), "message": twin}
        if name == "frame_resync":
            meta["reencode"] = False
        out[name] = (data, meta)
    client = {
        "client_subscribe_all": Subscribe(),
        "client_subscribe_some": Subscribe((1, 2), 30.0),
        "client_set_rate": SetRate(60.0),
        "client_set_rate_full": SetRate(None),
        "client_context": Context("s3cret", 1, casualty_nearby=True, weapon_drawn=False),
        "client_calibrate": Calibrate("s3cret", 2),
        "client_replay_play": Replay("s3cret", 1, "play"),
        "client_replay_pause": Replay("s3cret", 1, "pause"),
        "client_replay_seek": Replay("s3cret", 1, "seek", position_s=42.5),
        "client_replay_rate": Replay("s3cret", 1, "rate", rate=0.25),
    }
    for name, msg in client.items():
        data = encode_client_message(msg)
        out[name] = (data, {"direction": "client", "after": [], "message": to_twin(parse_client_message(data))})
    import msgpack
    rejects = {
        "reject_not_msgpack": b"\xc1",
        "reject_not_an_array": msgpack.packb({"type": "subscribe"}),
        "reject_unknown_type": msgpack.packb([99, {}]),
        "reject_unknown_field": msgpack.packb([16, {"protocol": 1, "rate": 30}]),
        "reject_wrong_version": msgpack.packb([16, {"protocol": 2}]),
        "reject_no_token": msgpack.packb([19, {"avatar": 1}]),
        "reject_token_not_a_string": msgpack.packb([18, {"token": 42, "avatar": 1, "weapon_drawn": True}]),
        "reject_bad_rate": msgpack.packb([17, {"rate_hz": -5.0}]),
        "reject_replay_bad_action": msgpack.packb([20, {"token": "s3cret", "avatar": 1, "action": "rewind"}]),
        "reject_replay_seek_without_position": msgpack.packb([20, {"token": "s3cret", "avatar": 1,
                                                                   "action": "seek"}]),
        "reject_replay_rate_too_high": msgpack.packb([20, {"token": "s3cret", "avatar": 1, "action": "rate",
                                                           "rate": 32.0}]),
        "reject_replay_no_token": msgpack.packb([20, {"avatar": 1, "action": "pause"}]),
    }
    for name, data in rejects.items():
        try:
            parse_client_message(data)
        except Exception as exc:  # must be a ProtocolError; the test checks the code
            code = ErrorCode(exc.code)
        else:
            raise AssertionError(f"{name} was accepted")
        out[name] = (data, {"direction": "client", "after": [], "reject": {"code": int(code),
                                                                          "code_name": code.name.lower()}})
    bad_key = bytearray(frames["frame_key"])
    truncated = bytes(bad_key[:-5])
    out["reject_frame_truncated"] = (truncated, {"direction": "server", "after": ["hello"],
                                                 "reject": {"code": 1, "code_name": "malformed"}})
    return out


def _dumps(obj) -> str:
    """JSON with one item per line, except arrays of plain values, which stay on one line."""
    text = json.dumps(obj, indent=1)
    return re.sub(r"\[\s*([^\[\]{}]*?)\s*\]", lambda m: "[" + re.sub(r"\s*\n\s*", " ", m.group(1)) + "]", text) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="verify instead of writing")
    args = ap.parse_args(argv)
    bad = []
    vectors = build()
    for name, (data, meta) in vectors.items():
        text = _dumps(meta)
        bin_p, json_p = HERE / f"{name}.bin", HERE / f"{name}.json"
        if args.check:
            if not bin_p.is_file() or bin_p.read_bytes() != data or json_p.read_text() != text:
                bad.append(name)
        else:
            bin_p.write_bytes(data)
            json_p.write_text(text)
    known = {p.stem for p in HERE.glob("*.bin")}
    stray = sorted(known - set(vectors))
    if args.check:
        if bad or stray:
            print("vectors differ: " + ", ".join(bad + [f"{s} (stray)" for s in stray]))
            return 1
        print(f"{len(vectors)} vectors match")
    else:
        print(f"wrote {len(vectors)} vectors to {HERE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
