"""Round trips, malformed input and the golden vectors of the wire codec (docs/style.md sections 2 and 5)."""

from __future__ import annotations

import ast
import json
import math
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.errors import InputError, ProtocolError
from avatar_server.wire import (
    AvatarFrame,
    AvatarInfo,
    Calibrate,
    ClientDecoder,
    Context,
    Error,
    ErrorCode,
    Event,
    EventKind,
    FrameMessage,
    Hello,
    Replay,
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
from avatar_server.wire.twin import from_twin, to_twin

VECTORS = Path(__file__).resolve().parent.parent / "protocol" / "vectors"
WIRE = Path(__file__).resolve().parent.parent / "avatar_server" / "wire"


class _Skel:
    def __init__(self, info: AvatarInfo):
        self.names, self.parents, self.offsets_m = info.joints, np.array(info.parents), np.array(info.offsets_m)


def _chain_info(n: int, avatar_id: int = 1) -> AvatarInfo:
    return AvatarInfo(avatar_id, f"a{avatar_id}", tuple(f"j{i}" for i in range(n)), tuple(range(-1, n - 1)),
                      tuple((0.0, 0.05, 0.0) for _ in range(n)))


def _quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# --- round trips -------------------------------------------------------------------------------------

finite = st.floats(-1e6, 1e6, allow_nan=False)
ids = st.integers(0, 2**32 - 1)
tokens = st.text(max_size=40)

client_messages = st.one_of(
    st.builds(Subscribe, st.none() | st.lists(ids, max_size=5).map(tuple), st.none() | st.floats(0.5, 1000)),
    st.builds(SetRate, st.none() | st.floats(0.01, 1000)),
    st.builds(Context, tokens, ids, st.none() | st.booleans(), st.none() | st.booleans()),
    st.builds(Calibrate, tokens, ids),
    st.builds(Replay, tokens, ids, st.sampled_from(["play", "pause"])),
    st.builds(lambda t, a, p: Replay(t, a, "seek", position_s=p), tokens, ids, st.floats(0, 1e5)),
    st.builds(lambda t, a, r: Replay(t, a, "rate", rate=r), tokens, ids, st.floats(0.001, 16.0)),
)


@given(client_messages)
def test_client_messages_round_trip(msg):
    data = encode_client_message(msg)
    assert parse_client_message(data) == msg
    assert to_twin(parse_client_message(data)) == to_twin(msg)
    assert from_twin(to_twin(msg)) == data


@pytest.mark.parametrize("body, why", [
    ({"action": "rewind"}, "action must be one of"),
    ({"action": 3}, "action must be a string"),
    ({"action": "seek"}, "needs position_s"),
    ({"action": "seek", "position_s": "10"}, "position_s must be a finite number"),
    ({"action": "seek", "position_s": float("nan")}, "position_s must be a finite number"),
    ({"action": "rate"}, "needs rate"),
    ({"action": "rate", "rate": 0.0}, "rate must be in (0, 16]"),
    ({"action": "rate", "rate": 16.5}, "rate must be in (0, 16]"),
    ({"action": "pause", "rate": 2.0}, "takes no rate"),
    ({"action": "rate", "rate": 2.0, "position_s": 1.0}, "takes no position_s"),
    ({"action": "play", "speed": 2.0}, "unknown field"),
])
def test_replay_messages_with_bad_fields_are_refused(body, why):
    data = msgpack.packb([20, {"token": "right", "avatar": 1, **body}])
    with pytest.raises(ProtocolError) as e:
        parse_client_message(data, token="right")
    assert e.value.code == ErrorCode.BAD_FIELD and why in str(e.value)
    with pytest.raises(ProtocolError) as e:  # the token is checked before the values (after the keys)
        parse_client_message(data, token="other")
    assert e.value.code == (ErrorCode.BAD_FIELD if "unknown field" in why else ErrorCode.UNAUTHORIZED)


def test_the_token_is_checked_in_constant_time_when_configured():
    data = encode_client_message(Calibrate("right", 3))
    assert parse_client_message(data, token="right") == Calibrate("right", 3)
    with pytest.raises(ProtocolError) as e:
        parse_client_message(data, token="wrong")
    assert e.value.code == ErrorCode.UNAUTHORIZED
    # subscribe and set_rate need no token
    assert parse_client_message(encode_client_message(SetRate(10.0)), token="right") == SetRate(10.0)


@given(st.sampled_from(list(EventKind)), ids, finite, st.integers(0, 3), st.integers(1, 6))
def test_events_round_trip(kind, avatar, t, sensor, n):
    from avatar_server.wire.messages import EVENTS_WITH_INFO, EVENTS_WITH_REPLAY, EVENTS_WITH_SENSOR, ReplayState
    ev = Event(kind, avatar, t, _chain_info(n, avatar) if kind in EVENTS_WITH_INFO else None,
               sensor if kind in EVENTS_WITH_SENSOR else None,
               ReplayState(abs(t), abs(t) + 1.0, 0.5 * n, n % 2 == 0) if kind in EVENTS_WITH_REPLAY else None)
    got = ClientDecoder().decode(encode_event(ev))
    assert got == ev


@given(st.sampled_from(list(ErrorCode)), st.text(max_size=100), st.none() | st.integers(0, 255), st.booleans())
def test_errors_round_trip(code, message, request, fatal):
    assert ClientDecoder().decode(encode_error(code, message, request, fatal)) == Error(code, message, request, fatal)


@given(st.text(max_size=30), finite, st.lists(st.integers(1, 8), min_size=0, max_size=3))
def test_hello_round_trips(server, t, sizes):
    hello = Hello(server, t, tuple(_chain_info(n, i) for i, n in enumerate(sizes)))
    dec = ClientDecoder()
    assert dec.decode(encode_hello(hello)) == hello
    assert set(dec.avatars) == set(range(len(sizes)))


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 30), st.integers(0, 2**32 - 1), st.integers(2, 6))
def test_frames_round_trip_and_key_and_delta_leave_identical_state(n, seed, ticks):
    rng = np.random.default_rng(seed)
    info = _chain_info(n)
    enc = StreamEncoder(_Skel(info), 1)
    hello = encode_hello(Hello("s", 0.0, (info,)))
    by_delta, by_key = ClientDecoder(), ClientDecoder()
    by_delta.decode(hello)
    by_key.decode(hello)
    q = _quats(rng, n)
    keys = []
    for k in range(ticks):
        moved = rng.random(n) < 0.5
        q[moved] = _quats(rng, int(moved.sum())) if k % 3 == 2 else q[moved] + 0.01 * rng.normal(size=(moved.sum(), 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        frame = AvatarFrame(10.0 + k, 10.001 + k, rng.normal(size=3), q.copy(), posture=k % 3, kneel_style=k % 2,
                            sensor_valid=(True, k % 2 == 0, True, False), sensor_age_ms=(0, 7.4, 300, math.inf))
        sec = enc.encode(frame)
        a = by_key.decode(assemble_frame_message(k, 20.0 + k, [sec.key])).avatars[0]
        b = by_delta.decode(assemble_frame_message(k, 20.0 + k, [sec.bytes_for(sec.frame - 1 if k else None)]))
        b = b.avatars[0]
        assert np.array_equal(a.lattice, b.lattice) and np.array_equal(a.root_lattice, b.root_lattice)
        assert (a.frame, a.posture, a.kneel_style, a.sensor_valid, a.sensor_age_ms) == (
            b.frame, k % 3, k % 2, (True, k % 2 == 0, True, False), (0, 7, 255, 255))
        assert a.t_solve_s == pytest.approx(frame.t_solve_s, abs=1e-6) and a.t_sensor_s == frame.t_sensor_s
        assert np.abs(a.root_pos_m - frame.root_pos_m).max() <= 0.5e-4 + 1e-12
        keys.append(sec.key)
    # a client whose slot dropped a frame gets a delta from the last frame it holds
    sec2 = enc.encode(frame)
    older = sec2.bytes_for(sec2.frame - 2)
    fresh, holding = ClientDecoder(), ClientDecoder()
    for d in (fresh, holding):
        d.decode(hello)
    holding.decode(assemble_frame_message(0, 0.0, [keys[-2]]))
    want = by_key.decode(assemble_frame_message(1, 0.0, [sec2.key])).avatars[0]
    got = holding.decode(assemble_frame_message(1, 0.0, [older])).avatars[0]
    assert np.array_equal(got.lattice, want.lattice) and got.frame == want.frame
    if older != sec2.key:
        assert got.back == 2
        assert fresh.decode(assemble_frame_message(1, 0.0, [older])).resync == (1,)


def test_frame_twins_encode_back_to_the_same_bytes():
    rng = np.random.default_rng(5)
    info = _chain_info(12)
    enc = StreamEncoder(_Skel(info), 1)
    dec = ClientDecoder()
    dec.decode(encode_hello(Hello("s", 0.0, (info,))))
    q = _quats(rng, 12)
    for k in range(4):
        q[k] = _quats(rng, 1)[0]
        sec = enc.encode(AvatarFrame(1.0 * k, 1.0 * k + 0.002, np.zeros(3), q.copy()))
        data = assemble_frame_message(k, 5.0, [sec.bytes_for(sec.frame - 1 if k else None)])
        twin = to_twin(dec.decode(data), dec.avatars, dec.hello.quantization)
        assert from_twin(twin) == data


def test_a_message_of_several_sections_is_plain_concatenation():
    infos = [_chain_info(5, i) for i in range(20)]
    encs = [StreamEncoder(_Skel(i), i.avatar_id) for i in infos]
    secs = [e.encode(AvatarFrame(1.0, 1.0, np.zeros(3), np.tile([1.0, 0, 0, 0], (5, 1)))) for e in encs]
    data = assemble_frame_message(7, 2.5, [s.key for s in secs])
    assert msgpack.unpackb(data)[:3] == [1, 7, 2.5]
    dec = ClientDecoder()
    dec.decode(encode_hello(Hello("s", 0.0, tuple(infos))))
    got = dec.decode(data)
    assert isinstance(got, FrameMessage) and [a.avatar_id for a in got.avatars] == list(range(20))


# --- malformed input ---------------------------------------------------------------------------------


@pytest.mark.parametrize("obj, code", [
    ([16, {"protocol": 1, "avatars": [1], "extra": 1}], ErrorCode.BAD_FIELD),
    ([16, {}], ErrorCode.BAD_FIELD),
    ([16, {"protocol": 1, "avatars": ["a"]}], ErrorCode.BAD_FIELD),
    ([16, {"protocol": 1, "rate_hz": float("nan")}], ErrorCode.BAD_FIELD),
    ([16, {"protocol": 3}], ErrorCode.UNSUPPORTED_VERSION),
    ([17, {"rate_hz": 0}], ErrorCode.BAD_FIELD),
    ([18, {"avatar": 1, "weapon_drawn": True}], ErrorCode.UNAUTHORIZED),
    ([18, {"avatar": 1, "token": b"bytes"}], ErrorCode.BAD_FIELD),
    ([18, {"avatar": 1, "token": "x" * 300}], ErrorCode.BAD_FIELD),
    ([18, {"avatar": 1, "token": "t", "weapon_drawn": 1}], ErrorCode.BAD_FIELD),
    ([19, {"avatar": -1, "token": "t"}], ErrorCode.BAD_FIELD),
    ([0, {}], ErrorCode.UNKNOWN_TYPE),
    ([16], ErrorCode.MALFORMED),
    ([16, {"protocol": 1}, 3], ErrorCode.MALFORMED),
    ({"type": 16}, ErrorCode.MALFORMED),
    ("subscribe", ErrorCode.MALFORMED),
    ([True, {}], ErrorCode.MALFORMED),
])
def test_bad_client_messages_get_their_documented_code(obj, code):
    with pytest.raises(ProtocolError) as e:
        parse_client_message(msgpack.packb(obj, use_bin_type=True))
    assert e.value.code == code
    assert isinstance(e.value, InputError)


def test_oversize_client_messages_are_refused_before_parsing():
    with pytest.raises(ProtocolError) as e:
        parse_client_message(b"\x00" * (64 * 1024 + 1))
    assert e.value.code == ErrorCode.TOO_LARGE


@settings(max_examples=200)
@given(st.binary(max_size=300))
def test_any_bytes_parse_or_raise_protocol_error(data):
    for parse in (parse_client_message, ClientDecoder().decode):
        try:
            parse(data)
        except ProtocolError:
            pass


def _session_decoder(names: list[str]) -> ClientDecoder:
    dec = ClientDecoder()
    for n in names:
        dec.decode((VECTORS / f"{n}.bin").read_bytes())
    return dec


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["frame_key", "frame_delta", "frame_mixed", "hello", "event_avatar_joined",
                        "client_context", "client_subscribe_some"]),
       st.data())
def test_damaged_vectors_decode_or_raise_protocol_error_and_leave_state_alone(name, data):
    raw = bytearray((VECTORS / f"{name}.bin").read_bytes())
    op = data.draw(st.sampled_from(["flip", "truncate", "insert"]))
    pos = data.draw(st.integers(0, len(raw) - 1))
    if op == "flip":
        raw[pos] ^= 1 << data.draw(st.integers(0, 7))
    elif op == "truncate":
        del raw[pos:]
    else:
        raw[pos:pos] = data.draw(st.binary(min_size=1, max_size=4))
    meta = json.loads((VECTORS / f"{name}.json").read_text())
    if meta["direction"] == "client":
        try:
            parse_client_message(bytes(raw))
        except ProtocolError:
            pass
        return
    dec = _session_decoder(meta["after"])
    before = {a: dec.state(a) for a in dec.avatars}
    try:
        dec.decode(bytes(raw))
    except ProtocolError:
        after = {a: dec.state(a) for a in dec.avatars}
        for a, s in before.items():
            assert (s is None) == (after[a] is None)
            if s is not None:
                assert s[0] == after[a][0] and np.array_equal(s[2], after[a][2])


def test_a_delta_without_its_base_is_flagged_for_resync_not_applied():
    dec = _session_decoder(["hello"])
    got = dec.decode((VECTORS / "frame_delta.bin").read_bytes())
    assert got.avatars == () and got.resync == (1, 2)


# --- golden vectors ----------------------------------------------------------------------------------


def _vector_names() -> list[str]:
    return sorted(p.stem for p in VECTORS.glob("*.bin"))


def test_every_vector_has_its_json_twin_and_the_set_is_complete():
    names = _vector_names()
    assert all((VECTORS / f"{n}.json").is_file() for n in names)
    for needed in ("hello", "frame_key", "frame_delta", "event_avatar_joined", "error_bad_field",
                   "client_subscribe_all", "client_set_rate", "client_context", "client_calibrate"):
        assert needed in names


@pytest.mark.parametrize("name", _vector_names())
def test_vector_decodes_to_its_twin_and_encodes_back(name):
    data = (VECTORS / f"{name}.bin").read_bytes()
    meta = json.loads((VECTORS / f"{name}.json").read_text())
    if meta["direction"] == "client":
        if "reject" in meta:
            with pytest.raises(ProtocolError) as e:
                parse_client_message(data)
            assert e.value.code == meta["reject"]["code"]
            return
        msg = parse_client_message(data)
        assert to_twin(msg) == meta["message"]
        assert from_twin(meta["message"]) == data
        return
    dec = _session_decoder(meta["after"])
    if "reject" in meta:
        with pytest.raises(ProtocolError) as e:
            dec.decode(data)
        assert e.value.code == meta["reject"]["code"]
        return
    msg = dec.decode(data)
    twin = to_twin(msg, dec.avatars, dec.hello.quantization if dec.hello else None)
    assert twin == meta["message"]
    for s in meta["message"].get("avatars", []) if meta["message"]["type"] == "frame" else []:
        got = next(a for a in msg.avatars if a.avatar_id == s["avatar"])
        assert got.joints_blob.hex() == s["joints_hex"]
    if meta.get("reencode", True):
        assert from_twin(meta["message"]) == data


def test_make_vectors_check_reproduces_the_committed_files():
    out = subprocess.run([sys.executable, str(VECTORS / "make_vectors.py"), "--check"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_wire_package_is_pure():
    """No event loop, socket, thread or clock (docs/style.md section 1)."""
    forbidden = {"asyncio", "socket", "threading", "time", "datetime", "websockets", "selectors", "concurrent"}
    for path in WIRE.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            assert not {n.split(".")[0] for n in names} & forbidden, (path.name, names)
