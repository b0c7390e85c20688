"""LIBERTY / PATRIOT binary: the worked example, resync byte by byte, header checks,
corrupted fields, station-state reply, startup sequence, fuzz."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.devices import liberty
from avatar_server.devices.liberty import LibertyConfig, LibertyParser, encode_record
from avatar_server.errors import UsageError

Q45 = (math.cos(math.radians(22.5)), 0.0, 0.0, math.sin(math.radians(22.5)))
EXAMPLE = bytes.fromhex(
    "4C59014300002500 00008040 000000C0 00002841 5E836C3F 00000000 00000000 15EFC33E 40E20100 BE730000 20")


def _rec(station=1, k=0, **kw):
    a = 0.2 * k
    return encode_record(station, (2, 7, 8, 9, 0), (4.0 + k, -2.0, 10.5), (math.cos(a), math.sin(a), 0, 0),
                         timestamp_ms=1000 + k, frame=k, **kw)


def test_worked_example():
    assert encode_record(1, (2, 7, 8, 9, 0), (4.0, -2.0, 10.5), Q45, timestamp_ms=123456, frame=29630) == EXAMPLE
    assert len(EXAMPLE) == 45 and EXAMPLE[6] == 37
    (r,) = LibertyParser(keep_raw=True).feed(EXAMPLE, 2.5)
    assert r.station == 1 and r.t_s == 2.5 and r.raw == EXAMPLE
    assert r.native_position == (4.0, -2.0, 10.5)
    np.testing.assert_allclose(r.native_orientation, Q45, atol=1e-7)
    assert r.device_time_s == 123.456 and r.frame_count == 29630
    np.testing.assert_allclose(r.position_m, np.array([2.0, -10.5, 4.0]) * 0.0254, atol=1e-9)


def test_byte_by_byte_with_garbage_and_corruption():
    recs = [_rec(1 + k % 4, k) for k in range(4)]
    bad_size = bytearray(recs[0])
    bad_size[6] = 36
    bad_term = recs[1][:-1] + b"!"
    nan = bytearray(recs[2])
    nan[8:12] = struct.pack("<f", float("inf"))
    bad_station = bytearray(recs[3])
    bad_station[2] = 9
    state = liberty.encode_station_state(0xF, 0xF)
    stream = (b"LLYLY\x01" + recs[0] + bytes(bad_size) + bad_term + b"L" + recs[1] + bytes(nan) + recs[2]
              + state + bytes(bad_station) + b"LY\x01C" + recs[3] + b"L")
    for chunk in (1, 5, len(stream)):
        p = LibertyParser(keep_raw=True)
        out = []
        for k in range(0, len(stream), chunk):
            out += p.feed(stream[k:k + chunk], 0.0)
        assert [r.raw for r in out] == recs
        assert p.bad_records >= 2
        assert p.dropped_bytes + sum(map(len, recs)) + p.pending_bytes == len(stream)


def test_error_byte_space_or_zero_is_ok_and_a_letter_is_a_warning():
    (r,) = LibertyParser().feed(_rec(error=0x20), 0.0)
    assert r.status == 0
    (r,) = LibertyParser().feed(_rec(error=ord("a")), 0.0)
    assert r.status == ord("a") and r.valid


def test_patriot_preamble_euler_items_and_cm():
    cfg = LibertyConfig(model="patriot", stations=(1, 2), items=(2, 4, 1), unit="cm")
    q = (0.9, 0.1, 0.3, -0.2)
    q = tuple(v / math.sqrt(sum(c * c for c in q)) for v in q)
    data = encode_record(2, (2, 4, 1), (100.0, 0, 0), q, preamble=b"PA", command=ord("P"))
    (r,) = LibertyParser(cfg).feed(data, 0.0)
    assert r.station == 2
    np.testing.assert_allclose(r.position_m, [0, 0, 1.0], atol=1e-6)
    ref = LibertyParser(cfg).frame.orientation_wxyz(q)
    assert np.abs(r.orientation_wxyz - ref).max() < 1e-5
    assert LibertyParser().feed(data, 0.0) == []  # LY parser ignores PA frames


def test_station_state_reply_and_config_errors():
    reply = liberty.encode_station_state(0b1111, 0b0111)
    assert len(reply) == 12 and liberty.parse_station_state(reply) == (0b1111, 0b0111)
    assert liberty.parse_station_state(reply[:-1]) is None
    with pytest.raises(UsageError):
        LibertyConfig(items=(7, 8))
    with pytest.raises(UsageError):
        LibertyConfig(model="viper")
    with pytest.raises(UsageError):
        LibertyConfig(stations=(17,))


def test_startup_sequence():
    cfg = LibertyConfig(stations=(1, 3), unit="cm")
    steps = liberty.startup_steps(cfg)
    sent = [s.send for s in steps]
    assert sent[:4] == [b"\r", b"F0\r", b"\r", b"P"]
    assert b"\x16\r" in sent and b"O*,2,7,8,9,0\r" in sent and b"U1\r" in sent
    assert sent.index(b"F1\r") < sent.index(b"\x150\r") < sent.index(b"C\r")
    active = next(s for s in steps if s.send == b"\x150\r")
    assert active.check(liberty.encode_station_state(0b0101, 0b0101))
    assert not active.check(liberty.encode_station_state(0b0101, 0b0001))
    assert liberty.startup_steps(cfg, attempt=2)[0].send == b"\x19\r"


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.integers(1, 40))
def test_fuzz_never_raises_and_accounts_for_every_byte(data, chunk):
    p = LibertyParser()
    stream = data + _rec()
    out = []
    for k in range(0, len(stream), chunk):
        out += p.feed(stream[k:k + chunk], 0.0)
    assert p.dropped_bytes + len(out) * 45 + p.pending_bytes == len(stream)
