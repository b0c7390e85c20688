"""Flock of Birds: 14-bit words, the worked examples, phasing-bit resync byte by byte, group
mode addresses, buttons, formats, startup sequence and replies, fuzz."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.devices import flock
from avatar_server.devices.common import quat_wxyz_from_azelroll_deg
from avatar_server.devices.flock import FlockConfig, FlockParser, decode_word, encode_record, encode_words
from avatar_server.errors import UsageError

EX_QUAT = bytes.fromhex("8010 0078 0020 0020 0020 0060 0020 02")
EX_ANGLES = bytes.fromhex("80 10 00 78 00 20 00 20 00 70 00 40 03")


def test_word_packing_round_trips_every_representable_word():
    for w in range(-32768, 32768, 4):
        b = encode_words([w])
        assert b[0] & 0x80 and not b[1] & 0x80
        assert decode_word(b[0], b[1]) == w
    assert decode_word(0x80, 0x10) == 8192
    assert decode_word(0x00, 0x78) == -4096


def test_decode_words_is_decode_word_for_every_byte_pair():
    pairs = bytes(b for ls in range(256) for ms in range(256) for b in (ls, ms))
    want = [decode_word(ls, ms) for ls in range(256) for ms in range(256)]
    assert flock.decode_words(pairs) == want
    assert flock.decode_words(b"") == []


def test_worked_examples():
    cfg = FlockConfig(receivers=(2,))
    assert encode_record(cfg, (9.0, -4.5, 18.0), (0.5, 0.5, -0.5, 0.5), address=2) == EX_QUAT
    (r,) = FlockParser(cfg, keep_raw=True).feed(EX_QUAT, 7.0)
    assert r.station == 2 and r.t_s == 7.0 and r.raw == EX_QUAT
    assert r.native_position == (9.0, -4.5, 18.0)
    assert r.native_orientation == (0.5, 0.5, -0.5, 0.5)
    np.testing.assert_allclose(r.position_m, np.array([4.5, -18.0, 9.0]) * 0.0254)

    cfg = FlockConfig(receivers=(3,), data_format="POSITION/ANGLES")
    (r,) = FlockParser(cfg).feed(EX_ANGLES, 0.0)
    assert r.native_position == (9.0, -4.5, 18.0) and r.native_orientation == (90.0, -45.0, -180.0)
    assert encode_record(cfg, (9.0, -4.5, 18.0), quat_wxyz_from_azelroll_deg(90, -45, -180), address=3) == EX_ANGLES
    ert = FlockParser(FlockConfig(receivers=(3,), data_format="POSITION/ANGLES", range_in=144))
    assert ert.feed(EX_ANGLES, 0.0)[0].native_position == (36.0, -18.0, 72.0)
    assert FlockConfig(data_format="POSITION/QUATERNION").record_length == 15
    assert FlockConfig(data_format="POSITION/ANGLES").record_length == 13


def test_resync_example_drops_leading_bytes():
    p = FlockParser(FlockConfig(receivers=(2,)))
    assert len(p.feed(b"\x12\x34" + EX_QUAT, 0.0)) == 1
    assert p.dropped_bytes == 2 and p.bad_records == 0


def _records(cfg, n=4):
    out = []
    for k in range(n):
        a = 0.4 * k
        out.append(encode_record(cfg, (1.0 + k, -2.0, 3.5), (math.cos(a), 0, math.sin(a), 0),
                                 address=cfg.receivers[k % len(cfg.receivers)]))
    return out


@pytest.mark.parametrize("fmt", ["POSITION/QUATERNION", "POSITION/ANGLES"])
def test_byte_by_byte_with_lost_bytes_bad_addresses_and_stray_phasing_bytes(fmt):
    cfg = FlockConfig(receivers=(1, 2, 3, 4), data_format=fmt)
    recs = _records(cfg)
    lost = recs[0][:5] + recs[0][6:]  # a byte lost: the next record's phasing byte arrives early
    bad_addr = recs[1][:-1] + b"\x09"  # bird 9 is not configured
    stream = (b"\x01\x02\xff" + recs[0] + lost + recs[1] + bad_addr + b"\x80" + recs[2] + b"\x85\x00\x01"
              + recs[3])
    for chunk in (1, 3, len(stream)):
        p = FlockParser(cfg, keep_raw=True)
        out = []
        for k in range(0, len(stream), chunk):
            out += p.feed(stream[k:k + chunk], 0.0)
        assert [r.raw for r in out] == recs
        assert p.bad_records >= 3
        assert p.dropped_bytes + sum(map(len, recs)) + p.pending_bytes == len(stream)


def test_quaternion_check_and_buttons():
    cfg = FlockConfig(receivers=(1,), buttons=True)
    good = encode_record(cfg, (0, 0, 0), (1, 0, 0, 0), button=0x30)
    (r,) = FlockParser(cfg).feed(good, 0.0)
    assert r.buttons == 0x30
    bad_button = good[:-2] + b"\x20" + good[-1:]
    zero_q = encode_record(cfg, (0, 0, 0), (0.5, 0, 0, 0))
    p = FlockParser(cfg)
    assert p.feed(bad_button + zero_q, 0.0) == []
    assert p.bad_records == 2


def test_non_group_mode_and_other_formats():
    cfg = FlockConfig(receivers=(1,), group=False, data_format="QUATERNION")
    rec = encode_record(cfg, orientation_wxyz=(0, 1, 0, 0))
    assert len(rec) == 8
    (r,) = FlockParser(cfg).feed(rec, 0.0)
    assert r.station == 1
    np.testing.assert_allclose(r.native_orientation, (0, 32764 / 32768, 0, 0))
    cfg = FlockConfig(receivers=(1,), group=False, data_format="POSITION")
    (r,) = FlockParser(cfg).feed(encode_record(cfg, (10.0, 0, -10.0)), 0.0)
    np.testing.assert_allclose(r.native_position, (10.0, 0, -10.0), atol=36 * 2 / 32768)
    with pytest.raises(UsageError):
        FlockConfig(receivers=(1, 2), group=False)
    with pytest.raises(UsageError):
        FlockConfig(data_format="MATRIX")
    with pytest.raises(UsageError):
        FlockConfig(range_in=48)


def test_quantisation_is_four_counts():
    cfg = FlockConfig(receivers=(1,), range_in=36)
    step = 4 * 36 / 32768
    for x in np.linspace(-35.9, 35.9, 97):
        (r,) = FlockParser(cfg).feed(encode_record(cfg, (x, 0, 0), (1, 0, 0, 0), address=1), 0.0)
        assert abs(r.native_position[0] - x) <= step / 2 + 1e-12


def test_startup_sequence_and_replies():
    cfg = FlockConfig(receivers=(1, 2), hemisphere="lower", range_in=72)
    steps = flock.startup_steps(cfg)
    sent = [s.send for s in steps]
    assert steps[0].rts is True and steps[1].rts is False
    assert sent[2] == b"B"
    assert b"P\x32\x02" in sent and b"P\x23\x01" in sent
    assert sent.index(b"\xf1]") < sent.index(b"\xf2]") < sent.index(b"\xf1L\x0c\x00") < sent.index(b"\xf2L\x0c\x00")
    assert b"P\x03\x01\x00" in sent
    status = next(s for s in steps if s.send == b"O\x24")
    assert status.reply_len == 14 and status.check(bytes([0xE0, 0xE0] + [0] * 12))
    assert not status.check(bytes([0xE0, 0xA0] + [0] * 12))
    assert sent[-1] == b"@"
    assert flock.measurement_rate_hz(bytes([32, 0, 9700 & 0xFF, 9700 >> 8])) == pytest.approx(100.0)
    assert [s.send for s in flock.shutdown_steps()] == [b"B", b"G"]
    assert flock.to_fbb(17) == b"\xe1"


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.integers(1, 40))
def test_fuzz_never_raises_and_accounts_for_every_byte(data, chunk):
    cfg = FlockConfig()
    p = FlockParser(cfg)
    stream = data + _records(cfg, 1)[0]
    out = []
    for k in range(0, len(stream), chunk):
        out += p.feed(stream[k:k + chunk], 0.0)
    assert p.dropped_bytes + len(out) * cfg.record_length + p.pending_bytes == len(stream)
    # a record always begins with its phasing byte, so the good one at the end always comes out
    assert out and out[-1].raw is None and out[-1].native_position[0] == pytest.approx(1.0, abs=0.01)
