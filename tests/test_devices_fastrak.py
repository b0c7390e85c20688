"""FASTRAK parser: the worked examples, resync byte by byte, garbage, corrupted fields, stray
headers, ASCII and binary, every orientation item, status record, startup sequence, fuzz."""

from __future__ import annotations

import math
import re
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.devices import fastrak
from avatar_server.devices.common import transmitter_frame
from avatar_server.devices.fastrak import FastrakConfig, FastrakParser, encode_record
from avatar_server.errors import UsageError

Q90Y = (0.70710677, 0.0, 0.70710677, 0.0)
EX1 = bytes.fromhex("303120 00002041 0000B0C0 0000A241 F304353F 00000000 F304353F 00000000 0D0A")
EX2 = bytes.fromhex("303220 0000C03F 00001040 000040C0 0000803F 00000000 00000000 00000000 20")
EX3 = b"01   10.00  -5.50  20.25 0.7071 0.0000 0.7071 0.0000\r\n"


def binary_parser(**kw) -> FastrakParser:
    return FastrakParser(FastrakConfig(**kw), keep_raw=True)


def good_records(n: int = 3, binary: bool = True) -> list[bytes]:
    out = []
    for k in range(n):
        a = 0.3 * k
        q = (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))
        out.append(encode_record(1 + k % 4, (2, 11, 1), (10.0 + k, -5.5, 20.25 - k), q, binary=binary))
    return out


def test_worked_examples_encode_and_decode():
    assert encode_record(1, (2, 11, 1), (10.0, -5.5, 20.25), Q90Y, binary=True) == EX1
    assert len(EX1) == 33
    assert encode_record(2, (2, 11, 0), (1.5, 2.25, -3.0), (1, 0, 0, 0), binary=True) == EX2
    assert len(EX2) == 32
    assert encode_record(1, (2, 11, 1), (10.0, -5.5, 20.25), Q90Y, binary=False) == EX3
    assert len(EX3) == 54

    (r,) = binary_parser().feed(EX1, 5.0)
    assert r.station == 1 and r.t_s == 5.0 and r.raw == EX1 and r.status == 0
    assert r.native_position == (10.0, -5.5, 20.25)
    np.testing.assert_allclose(r.native_orientation, Q90Y, atol=1e-7)
    # device (+X fwd, +Y right, +Z down, inches) -> ours (+X left, +Y up, +Z fwd, metres)
    np.testing.assert_allclose(r.position_m, [5.5 * 0.0254, -20.25 * 0.0254, 10.0 * 0.0254])
    # 90 degrees about device +Y (right) is 90 degrees about our -X
    np.testing.assert_allclose(r.orientation_wxyz, [math.sqrt(0.5), -math.sqrt(0.5), 0, 0], atol=1e-7)

    (r2,) = binary_parser(items=(2, 11, 0)).feed(EX2, 0.0)
    assert r2.station == 2 and r2.native_position == (1.5, 2.25, -3.0)
    (r3,) = FastrakParser(FastrakConfig(binary=False)).feed(EX3, 1.0)
    assert r3.native_position == (10.0, -5.5, 20.25)
    assert r3.native_orientation == (0.7071, 0.0, 0.7071, 0.0)
    np.testing.assert_allclose(r3.orientation_wxyz, r.orientation_wxyz, atol=1e-4)


@pytest.mark.parametrize("binary", [True, False])
def test_byte_by_byte_inside_garbage_with_corruption_and_stray_headers(binary):
    recs = good_records(4, binary)
    corrupt_term = bytearray(recs[0])
    corrupt_term[-1] = 0x0B  # bad terminator
    corrupt_status = bytearray(recs[1])
    corrupt_status[2] = ord("#")  # status must be a space or a letter
    corrupt_field = bytearray(recs[2])
    if binary:
        corrupt_field[3:7] = struct.pack("<f", float("nan"))
    else:
        corrupt_field[5] = ord("x")
    bad_quat = encode_record(1, (2, 11, 1), (1, 2, 3), (0.5, 0, 0, 0), binary=binary)  # |q| = 0.5
    far = encode_record(1, (2, 11, 1), (300.0, 0, 0), (1, 0, 0, 0), binary=binary)  # 762 cm away
    stream = (b"\x00\x30\x30\x31garbage 0 01 0\r\n" + recs[0] + bytes(corrupt_term) + b"01 "
              + recs[1] + bytes(corrupt_status) + b"0" + recs[2] + bytes(corrupt_field) + bad_quat + far
              + b"05 junk" + recs[3] + b"\x30\x31")
    for chunk in (1, 2, 7, len(stream)):
        p = FastrakParser(FastrakConfig(binary=binary), keep_raw=True)
        out = []
        for k in range(0, len(stream), chunk):
            out += p.feed(stream[k:k + chunk], float(k))
        assert [r.raw for r in out] == recs, chunk
        assert p.records == 4
        assert p.bad_records >= 3
        assert p.dropped_bytes + sum(map(len, recs)) + p.pending_bytes == len(stream)


def test_arrival_time_is_that_of_the_first_byte():
    rec = good_records(1)[0]
    p = binary_parser()
    assert p.feed(rec[:10], 1.0) == []
    assert p.feed(rec[10:20], 2.0) == []
    (r,) = p.feed(rec[20:] + rec[:5], 3.0)
    assert r.t_s == 1.0
    (r2,) = p.feed(rec[5:], 4.0)
    assert r2.t_s == 3.0


def test_a_stray_header_does_not_hold_back_the_last_record():
    """'0' '1' ' ' garbage just before the last record of a poll: the record comes out at once."""
    rec = good_records(1)[0]
    p = binary_parser()
    assert [r.raw for r in p.feed(b"01 " + rec, 0.0)] == [rec]
    assert p.pending_bytes == 0 and p.dropped_bytes == 3


def test_status_letter_is_a_warning_not_a_failure_and_disabled_stations_are_skipped():
    rec = bytearray(good_records(1)[0])
    rec[2] = ord("A")
    p = binary_parser(stations=(1,))
    (r,) = p.feed(bytes(rec), 0.0)
    assert r.status == ord("A") and r.valid
    other = encode_record(3, (2, 11, 1), (1, 2, 3), (1, 0, 0, 0), binary=True)
    assert p.feed(other, 0.0) == []
    assert p.dropped_bytes == len(other)


def test_euler_and_direction_cosine_items_ascii_and_binary_and_extended():
    q = (0.8, 0.2, -0.3, 0.4717)
    q = tuple(v / math.sqrt(sum(c * c for c in q)) for v in q)
    for items in [(2, 4, 1), (52, 54, 1), (2, 5, 6, 7, 16, 0), (52, 61, 1), (2, 11, 16, 1)]:
        for binary in (True, False):
            data = encode_record(2, items, (-100.0, 12.34, 0.5), q, binary=binary, stylus=1)
            assert len(data) == fastrak.record_length(items, binary)
            (r,) = FastrakParser(FastrakConfig(stations=(2,), items=items, binary=binary)).feed(data, 0.0)
            tol = 2e-4 if not binary and items[1] in (5, 11) else (2e-3 if not binary else 1e-6)
            qq = np.array(r.orientation_wxyz)
            ref = FastrakParser(FastrakConfig(stations=(2,))).frame.orientation_wxyz(q)
            assert min(np.abs(qq - ref).max(), np.abs(qq + ref).max()) < tol, (items, binary)
            np.testing.assert_allclose(r.native_position, (-100.0, 12.34, 0.5), atol=0.006)
            assert r.buttons == (1 if 16 in items else 0)


def test_full_width_negative_ascii_fields_and_blank_or_zero_padding():
    rec = b"01 -100.00+010.00-  5.50 0.7071 0.0000 0.7071 0.0000\r\n"
    (r,) = FastrakParser(FastrakConfig(binary=False)).feed(rec, 0.0)
    assert r.native_position == (-100.0, 10.0, -5.5)
    for bad in (b"01  1_0.00", b"01    nan", b"01    inf"):
        p = FastrakParser(FastrakConfig(binary=False))
        assert p.feed(bad + rec[10:], 0.0) == []


def test_centimetres_and_unit_limit():
    rec = encode_record(1, (2, 11, 1), (254.0, 0, 0), (1, 0, 0, 0), binary=True)
    (r,) = binary_parser(unit="cm").feed(rec, 0.0)
    np.testing.assert_allclose(r.position_m, [0, 0, 2.54])
    assert binary_parser(unit="in").feed(rec, 0.0) == []  # 254 in = 645 cm: out of range


def test_frame_origin_and_heading():
    frame = transmitter_frame(origin_m=(0, 2.0, 0), turned_deg=90)
    (r,) = FastrakParser(FastrakConfig(frame=frame)).feed(
        encode_record(1, (2, 11, 1), (10.0, 0, 0), (1, 0, 0, 0), binary=True), 0.0)
    np.testing.assert_allclose(r.position_m, [0.254, 2.0, 0.0], atol=1e-9)  # forward is now our +X


def test_config_errors():
    with pytest.raises(UsageError, match="terminator"):
        FastrakConfig(items=(2, 11))
    with pytest.raises(UsageError, match="not supported"):
        FastrakConfig(items=(2, 3, 11, 1))
    with pytest.raises(UsageError, match="orientation"):
        FastrakConfig(items=(2, 1))
    with pytest.raises(UsageError):
        FastrakConfig(unit="mm")
    with pytest.raises(UsageError):
        FastrakConfig(stations=(0,))


def test_status_record():
    rec = fastrak.encode_status_record(flags=fastrak.status_flags(binary=True, cm=False, continuous=True))
    assert len(rec) == 55 and rec[:1] == b"2" and rec[-1:] == b"\n"
    assert rec[3:6] == b"3F9"
    info = fastrak.parse_status_record(rec)
    assert info["binary"] and info["continuous"] and not info["cm"] and info["id"] == "F3"
    assert fastrak.status_flags(binary=False, cm=False, continuous=False) == 0x3F0
    assert fastrak.parse_status_record(rec[:-1]) is None
    assert not fastrak.is_status_record(b"0" + rec[1:])


def test_startup_sequence():
    cfg = FastrakConfig(stations=(1, 2), hemisphere=(0, 0, 1), unit="cm", binary=True)
    sent = [s.send for s in fastrak.startup_steps(cfg)]
    assert sent[0] == b"c"
    assert sent[1] == b"S"
    assert b"l3,0\r" in sent and b"l1,1\r" in sent
    assert sent.index(b"O1,2,11,1\r") < sent.index(b"H1,0,0,1\r") < sent.index(b"u") < sent.index(b"f")
    assert sent[-1] == b"C"
    assert [s.send for s in fastrak.reset_steps(6)] == [b"\r", b"Y", b"t", b"\x19", b"c"]
    assert [s.send for s in fastrak.reset_steps(3)] == [b"\r", b"\x19", b"c"]
    assert fastrak.reset_steps(3)[1].wait_s == 20.0
    assert [s.send for s in fastrak.startup_steps(FastrakConfig(binary=False, continuous=False))][-1] == b"F"


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400), st.integers(1, 50), st.booleans())
def test_fuzz_never_raises_and_accounts_for_every_byte(data, chunk, binary):
    p = FastrakParser(FastrakConfig(binary=binary))
    good = good_records(2, binary)
    stream = data[: len(data) // 2] + good[0] + data[len(data) // 2:] + good[1]
    total = 0
    out = []
    for k in range(0, len(stream), chunk):
        out += p.feed(stream[k:k + chunk], 0.0)
    total = sum(len(r.native_position) and fastrak.record_length((2, 11, 1), binary) for r in out)
    assert p.records == len(out)
    assert p.dropped_bytes + total + p.pending_bytes == len(stream)
    for r in out:
        assert np.all(np.isfinite(r.position_m)) and abs(np.linalg.norm(r.orientation_wxyz) - 1) < 1e-9


NUMBER = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[Ee][+-]?\d+)?")
"""An ASCII number field, blanks removed (spec section 1.4: fixed width, leading digits blank or zero)."""


@settings(max_examples=400, deadline=None)
@given(st.text(alphabet="0123456789+-.eE i\tn_", min_size=7, max_size=7), st.integers(0, 6))
def test_an_ascii_field_is_read_as_its_blank_stripped_number_or_the_record_is_bad(field, which):
    # one of the 7 fields (x, y, z, q0..q3) of a good record replaced by ``field``
    good = encode_record(1, (2, 11, 1), (0.5, -1.25, 3.0), (1.0, 0.0, 0.0, 0.0), binary=False)
    off = 3 + 7 * which
    data = good[:off] + field.encode() + good[off + 7:]
    p = FastrakParser(FastrakConfig(stations=(1,), binary=False))
    out = p.feed(data, 0.0)
    text = field.encode().replace(b" ", b"")
    if not NUMBER.fullmatch(text):
        assert out == [] and p.bad_records >= 1
        return
    value = float(text)
    values = [0.5, -1.25, 3.0, 1.0, 0.0, 0.0, 0.0]
    values[which] = value
    pos_ok = all(abs(v) <= 400 / 2.54 for v in values[:3])
    quat_ok = abs(math.sqrt(sum(v * v for v in values[3:])) - 1.0) <= 0.01
    if pos_ok and quat_ok:
        (r,) = out
        assert r.native_position + r.native_orientation == tuple(values)
    else:
        assert out == []
