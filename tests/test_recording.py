"""The AVREC recording format: golden files, round trips, damage, truncation, the writer, frames."""

from __future__ import annotations

import io
import json
import re
import struct
import zlib
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avatar_server.calibration import Mount
from avatar_server.errors import RecordingError
from avatar_server.recording import (
    Recording,
    RecordingHeader,
    RecordingWarning,
    RecordingWriter,
    SampleArrays,
    SensorInfo,
    decode_recording,
    encode_recording,
    frames_from_samples,
    read_recording,
    write_recording,
)
from avatar_server.recording.format import FRAME_OVERHEAD, KIND_HEADER, MAGIC, encode_frame
from avatar_server.sensors import Role, SensorSample
from avatar_server.skeleton import BodyDimensions

REPO = Path(__file__).resolve().parent.parent
GOLDEN = REPO / "recordings" / "golden"
VERSION_MESSAGE = r"recording format version {} is not supported \(this build reads 1\)"


def sample(role=Role.HEAD, t=0.0, pos=(0.0, 1.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0), valid=True, grip=None,
           sid=None) -> SensorSample:
    return SensorSample(role, np.array(pos, float), np.array(quat, float), t, valid, grip,
                        int(role) if sid is None else sid)


def four_sensor_header(**kw) -> RecordingHeader:
    return RecordingHeader(sensors=[SensorInfo(int(r), r, r.label) for r in Role],
                           created_utc="2024-01-01T00:00:00.000Z", **kw)


def small_samples(n: int = 8) -> list[SensorSample]:
    return [sample(Role(i % 4), t=0.01 * i, pos=(0.1 * i, 1.0, -0.2 * i), grip=0.5 if i % 4 >= 2 else None)
            for i in range(n)]


def sample_json(s: SensorSample, raw: bytes | None) -> dict:
    return {"t_s": s.t_s, "sensor_id": s.sensor_id, "role": s.role.label, "valid": s.valid,
            "position_m": s.position_m.tolist(), "orientation_wxyz": s.orientation_wxyz.tolist(),
            "grip": s.grip, "raw_hex": None if raw is None else raw.hex()}


def same_samples(a: list[SensorSample], b: list[SensorSample]) -> bool:
    """Bit-exact equality (a -0.0 must stay -0.0)."""
    return len(a) == len(b) and all(
        x.role == y.role and x.sensor_id == y.sensor_id and x.valid == y.valid
        and struct.pack("<d", x.t_s) == struct.pack("<d", y.t_s)
        and np.asarray(x.position_m, float).tobytes() == y.position_m.tobytes()
        and np.asarray(x.orientation_wxyz, float).tobytes() == y.orientation_wxyz.tobytes()
        and (x.grip is None) == (y.grip is None) and (x.grip is None or x.grip == y.grip)
        for x, y in zip(a, b, strict=True))


def record_offsets(data: bytes) -> list[int]:
    """Start offsets of the frames in a well-formed file, header frame first, plus the end."""
    pos, out = 6, []
    while pos < len(data):
        out.append(pos)
        pos += FRAME_OVERHEAD + struct.unpack_from("<I", data, pos + 2)[0]
    return out + [len(data)]


# --- golden files -----------------------------------------------------------------------


@pytest.mark.parametrize("stem", ["v1-small", "v1-minimal"])
def test_golden_file_decodes_to_its_json_and_json_encodes_to_its_bytes(stem):
    data = (GOLDEN / f"{stem}.avrec").read_bytes()
    content = json.loads((GOLDEN / f"{stem}.json").read_text())
    rec = decode_recording(data)
    assert rec.header.to_dict() == content["header"]
    assert [sample_json(s, r) for s, r in zip(rec.samples, rec.raw, strict=True)] == content["samples"]
    assert rec.warnings == content["warnings"] and rec.dropped_bytes == content["dropped_bytes"]

    header = RecordingHeader.from_dict(content["header"])
    samples = [SensorSample(Role.parse(d["role"]), np.array(d["position_m"]), np.array(d["orientation_wxyz"]),
                            d["t_s"], d["valid"], d["grip"], d["sensor_id"]) for d in content["samples"]]
    raw = [None if d["raw_hex"] is None else bytes.fromhex(d["raw_hex"]) for d in content["samples"]]
    assert encode_recording(header, samples, raw) == data


def test_golden_small_covers_the_header_and_sample_features():
    rec = read_recording(GOLDEN / "v1-small.avrec")
    h = rec.header
    assert {s.role for s in h.sensors} == set(Role) and h.mounts is not None and set(h.mounts) == set(Role)
    assert h.calibration and h.body.height == 1.75 and h.source["kind"] == "synthetic"
    assert any(not s.valid for s in rec.samples) and any(s.grip for s in rec.samples)
    assert any(r is not None for r in rec.raw)


def test_unsupported_version_golden_file_is_rejected_by_its_version():
    with pytest.raises(RecordingError, match=VERSION_MESSAGE.format(99)):
        read_recording(GOLDEN / "v99-unsupported.avrec")


@pytest.mark.parametrize("version", [0, 2, 255])
def test_any_other_version_byte_is_rejected(version):
    data = bytearray((GOLDEN / "v1-minimal.avrec").read_bytes())
    data[5] = version
    with pytest.raises(RecordingError, match=VERSION_MESSAGE.format(version)):
        decode_recording(bytes(data))


def test_generator_reproduces_the_committed_golden_files():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for name, data in mod.golden_files().items():
        assert (GOLDEN / name).read_bytes() == data, name


def test_docs_hex_example_is_the_minimal_golden_file():
    doc = (REPO / "docs" / "recording-format.md").read_text()
    block = doc.split("<!-- hexdump: recordings/golden/v1-minimal.avrec -->", 1)[1].split("```")[1]
    hex_bytes = "".join(line[6:] for line in block.splitlines() if re.match(r"^[0-9a-f]{4}  ", line))
    assert bytes.fromhex(hex_bytes) == (GOLDEN / "v1-minimal.avrec").read_bytes()


# --- round trips ------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def recordings(draw):
    roles = draw(st.lists(st.sampled_from(list(Role)), min_size=1, max_size=4, unique=True))
    ids = draw(st.lists(st.integers(0, 2**31), min_size=len(roles), max_size=len(roles), unique=True))
    header = RecordingHeader(
        sensors=[SensorInfo(i, r, draw(st.text(max_size=8))) for i, r in zip(ids, roles, strict=True)],
        body=BodyDimensions(height=draw(st.floats(0.5, 2.5))),
        floor_y_m=draw(finite),
        extra={"k": draw(st.integers(-(2**63), 2**64 - 1))},
    )
    quat = st.lists(finite, min_size=4, max_size=4).filter(any)
    samples, raws = [], []
    for _ in range(draw(st.integers(0, 12))):
        k = draw(st.integers(0, len(roles) - 1))
        samples.append(SensorSample(
            roles[k], np.array(draw(st.lists(finite, min_size=3, max_size=3))), np.array(draw(quat)),
            draw(finite), draw(st.booleans()), draw(st.none() | st.floats(0.0, 1.0)), ids[k]))
        raws.append(draw(st.none() | st.binary(max_size=40)))
    return header, samples, raws


@settings(max_examples=150, deadline=None)
@given(recordings())
def test_round_trip_is_exact(rec):
    header, samples, raws = rec
    data = encode_recording(header, samples, raws)
    out = decode_recording(data)
    assert out.warnings == [] and out.dropped_bytes == 0
    assert out.header.to_dict() == header.to_dict()
    assert same_samples(samples, out.samples) and out.raw == raws
    assert encode_recording(out.header, out.samples, out.raw) == data
    buf = io.BytesIO()
    with RecordingWriter(buf, header) as w:
        for s, r in zip(samples, raws, strict=True):
            w.write(s, r)
    assert buf.getvalue() == data


def test_array_view_matches_the_sample_list():
    rec = decode_recording(encode_recording(four_sensor_header(), small_samples(8)))
    a = rec.arrays
    assert len(a) == len(rec.samples) == 8
    assert np.array_equal(a.position_m, np.stack([s.position_m for s in rec.samples]))
    assert np.array_equal(a.role, [int(s.role) for s in rec.samples])
    assert np.isnan(a.grip[0]) and a.grip[2] == 0.5
    assert same_samples(SampleArrays.from_samples(rec.samples).to_samples(), rec.samples)


def test_header_mounts_calibration_and_unknown_keys_survive():
    mounts = {Role.HEAD: Mount(np.array([0.0, -0.08, -0.1]), np.array([0.9, 0.1, 0.0, 0.0]))}
    header = four_sensor_header(mounts=mounts, calibration=small_samples(4), source={"kind": "live"})
    header.unknown["from_the_future"] = {"a": [1, 2]}
    data = encode_recording(header, [])
    out = decode_recording(data).header
    # the mount quaternion is kept as written (not re-normalized), so bytes round-trip
    assert out.mounts[Role.HEAD].sensor_from_segment_wxyz.tolist() == [0.9, 0.1, 0.0, 0.0]
    assert same_samples(out.calibration, small_samples(4))
    assert out.unknown == {"from_the_future": {"a": [1, 2]}}
    assert encode_recording(out, []) == data


def test_write_recording_and_read_recording_files(tmp_path):
    path = tmp_path / "a.avrec"
    write_recording(path, four_sensor_header(), small_samples(5), raw=[b"x", None, None, None, b""])
    rec = read_recording(path)
    assert isinstance(rec, Recording) and same_samples(rec.samples, small_samples(5))
    assert rec.raw == [b"x", None, None, None, b""]


# --- truncation, damage, resync -----------------------------------------------------------


def test_truncation_at_every_byte_gives_a_prefix_of_the_samples():
    raw = [b"\xc1\x01", None, None, None, None, None]  # raw bytes that look like a frame start
    data = encode_recording(four_sensor_header(), small_samples(6), raw)
    full = decode_recording(data).samples
    offsets = record_offsets(data)
    header_end = offsets[1]
    for cut in range(len(data) + 1):
        if cut < header_end:
            with pytest.raises(RecordingError, match="not an avatar-server recording|truncated"):
                decode_recording(data[:cut])
            continue
        rec = decode_recording(data[:cut])
        whole = sum(1 for end in offsets[2:] if end <= cut)
        assert same_samples(rec.samples, full[:whole]), cut
        at_boundary = cut in offsets
        assert (rec.warnings == []) == at_boundary, cut
        assert rec.dropped_bytes == cut - max(o for o in offsets if o <= cut)
        if not at_boundary:
            assert "truncated" in rec.warnings[0]


def test_read_recording_warns_when_truncated(tmp_path):
    path = tmp_path / "cut.avrec"
    data = encode_recording(four_sensor_header(), small_samples(3))
    path.write_bytes(data[:-5])
    with pytest.warns(RecordingWarning, match="truncated"):
        rec = read_recording(path)
    offsets = record_offsets(data)
    assert len(rec.samples) == 2 and rec.dropped_bytes == offsets[-1] - offsets[-2] - 5


@pytest.mark.parametrize("flip", [0xFF, 0x01, 0x80])
def test_a_damaged_record_loses_only_itself(flip):
    samples = small_samples(7)
    data = encode_recording(four_sensor_header(), samples)
    offsets = record_offsets(data)
    k = 3  # the fourth sample's frame
    start, end = offsets[1 + k], offsets[2 + k]
    for i in range(start, end):
        bad = bytearray(data)
        bad[i] ^= flip
        rec = decode_recording(bytes(bad))
        assert same_samples(rec.samples, samples[:k] + samples[k + 1:]), i
        assert rec.dropped_bytes == end - start and len(rec.warnings) == 1, i


def test_garbage_between_records_is_skipped():
    samples = small_samples(4)
    data = encode_recording(four_sensor_header(), samples)
    cut = record_offsets(data)[3]
    garbage = b"\xc1\x01\x05\x00\x00\x00hello\x00\x00\x00\x00\xc1\xc1" + bytes(range(256))
    rec = decode_recording(data[:cut] + garbage + data[cut:])
    assert same_samples(rec.samples, samples)
    assert rec.dropped_bytes == len(garbage) and "damaged" in rec.warnings[0]


def test_length_field_pointing_past_the_end_does_not_lose_later_records():
    samples = small_samples(5)
    data = bytearray(encode_recording(four_sensor_header(), samples))
    start = record_offsets(bytes(data))[2]
    data[start + 2:start + 6] = struct.pack("<I", 10_000)
    rec = decode_recording(bytes(data))
    assert same_samples(rec.samples, samples[:1] + samples[2:])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_any_bytes_after_the_header_decode_without_raising(tail):
    head = encode_recording(four_sensor_header(), small_samples(2))
    rec = decode_recording(head + tail)
    assert len(rec.samples) >= 2


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_decode_or_raise_recording_error(data):
    try:
        decode_recording(MAGIC + b"\x01" + data)
        decode_recording(data)
    except RecordingError:
        pass


def test_unknown_record_kinds_and_malformed_samples_are_skipped_with_warnings():
    samples = small_samples(3)
    header = four_sensor_header()
    by_id = header.roles_by_id()
    data = encode_recording(header, samples[:1])
    data += encode_frame(7, b"future record")
    data += encode_frame(1, msgpack.packb("not a sample"))
    data += encode_frame(1, msgpack.packb([0.0, 99, 1, [0.0] * 3, [1.0, 0, 0, 0], None, None]))  # unknown id
    data += encode_frame(1, msgpack.packb([0.0, 0, 1, [float("nan")] * 3, [1.0, 0, 0, 0], None, None]))
    from avatar_server.recording.format import encode_sample

    data += encode_sample(samples[1], by_id) + encode_sample(samples[2], by_id)
    rec = decode_recording(data)
    assert same_samples(rec.samples, samples)
    assert len(rec.warnings) == 4 and "unknown kind 7" in rec.warnings[0]
    assert all("malformed" in w for w in rec.warnings[1:])


def test_extra_trailing_sample_fields_are_ignored():
    header = four_sensor_header()
    data = encode_recording(header, [])
    fields = [1.5, 2, 0, [1.0, 2.0, 3.0], [0.0, 1.0, 0, 0], 0.25, b"r", "a later field"]
    data += encode_frame(1, msgpack.packb(fields))
    rec = decode_recording(data)
    assert rec.warnings == [] and rec.raw == [b"r"]
    assert same_samples(rec.samples, [sample(Role.LEFT_HAND, 1.5, (1, 2, 3), (0, 1, 0, 0), False, 0.25)])


# --- header damage ----------------------------------------------------------------------


def test_every_damaged_header_byte_is_rejected():
    data = encode_recording(four_sensor_header(), small_samples(2))
    header_end = record_offsets(data)[1]
    for i in range(header_end):
        bad = bytearray(data)
        bad[i] ^= 0x01
        with pytest.raises(RecordingError):
            decode_recording(bytes(bad))


@pytest.mark.parametrize("data, message", [
    (b"", "not an avatar-server recording"),
    (b"PK\x03\x04 a zip file", "not an avatar-server recording"),
    (b"AVR", "truncated"),
    (b"AVREC\x01", "header is truncated or damaged: no header frame"),
    (b"AVREC\x01\xc1\x00\x50\x00\x00\x00\x80", "header is truncated"),
])
def test_bad_starts_are_rejected_with_a_message(data, message):
    with pytest.raises(RecordingError, match=message):
        decode_recording(data, name="x.avrec")


def header_file(header_map: dict) -> bytes:
    return MAGIC + b"\x01" + encode_frame(KIND_HEADER, msgpack.packb(header_map))


@pytest.mark.parametrize("change, message", [
    ({"units": {"position": "mm", "orientation": "wxyz", "time": "s"}}, "units"),
    ({"sensors": [{"id": 0, "role": "tail", "name": ""}]}, "unknown sensor role"),
    ({"sensors": [{"id": 0, "role": "head"}, {"id": 0, "role": "pelvis"}]}, "distinct"),
    ({"body": {"height": -1.0}}, "plausible"),
    ({"format_version": 2}, VERSION_MESSAGE.format(2)),
    ({"floor_y_m": "low"}, "floor_y_m"),
    ({"mounts": {"head": {"segment_in_sensor_m": [0, 0], "sensor_from_segment_wxyz": [1, 0, 0, 0]}}},
     "mount"),
])
def test_bad_header_contents_are_rejected(change, message):
    good = four_sensor_header().to_dict()
    with pytest.raises(RecordingError, match=message):
        decode_recording(header_file({**good, **change}))
    bad = dict(good)
    del bad["sensors"]
    with pytest.raises(RecordingError, match="missing key"):
        decode_recording(header_file(bad))
    with pytest.raises(RecordingError, match="not a map"):
        decode_recording(header_file([1, 2]))


def test_header_crc_mismatch_is_named():
    data = bytearray(encode_recording(four_sensor_header(), []))
    data[20] ^= 0x20
    with pytest.raises(RecordingError, match="CRC mismatch"):
        decode_recording(bytes(data))


# --- the writer -------------------------------------------------------------------------


def test_writer_flushes_every_record(tmp_path):
    path = tmp_path / "live.avrec"
    samples = small_samples(4)
    with RecordingWriter.open(path, four_sensor_header()) as w:
        assert read_recording(path).samples == []
        for n, s in enumerate(samples, start=1):
            w.write(s, raw=b"\x00\x01")
            rec = read_recording(path)  # a second reader while the writer is open
            assert same_samples(rec.samples, samples[:n]) and rec.warnings == []
        assert w.samples_written == 4
        w.sync()
    assert same_samples(read_recording(path).samples, samples)


@pytest.mark.parametrize("bad", [
    dict(pos=(np.nan, 0.0, 0.0)), dict(quat=(1.0, np.inf, 0.0, 0.0)), dict(t=float("nan")),
    dict(quat=(0.0, 0.0, 0.0, 0.0)), dict(pos=(0.0, 1.0)), dict(grip=1.5), dict(sid=9),
    dict(role=Role.PELVIS, sid=0),
])
def test_writer_refuses_a_corrupt_sample_and_writes_nothing(tmp_path, bad):
    path = tmp_path / "x.avrec"
    with RecordingWriter.open(path, four_sensor_header()) as w:
        w.write(sample())
        size = path.stat().st_size
        with pytest.raises(ValueError):
            w.write(sample(**bad))
        assert path.stat().st_size == size
    assert len(read_recording(path).samples) == 1


def test_writer_misuse(tmp_path):
    w = RecordingWriter.open(tmp_path / "x.avrec", four_sensor_header())
    w.close()
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.write(sample())
    dup = RecordingHeader(sensors=[SensorInfo(0, Role.HEAD), SensorInfo(0, Role.PELVIS)])
    with pytest.raises(ValueError, match="distinct"):
        RecordingWriter.open(tmp_path / "y.avrec", dup)
    assert not (tmp_path / "y.avrec").exists()


def test_frame_layout_is_as_documented():
    header = RecordingHeader(sensors=[SensorInfo(5, Role.PELVIS)], created_utc="t")
    data = encode_recording(header, [sample(Role.PELVIS, 2.0, sid=5, grip=None)])
    assert data[:6] == b"AVREC\x01"
    start = record_offsets(data)[1]
    frame = data[start:]
    assert frame[0] == 0xC1 and frame[1] == 1
    (length,) = struct.unpack_from("<I", frame, 2)
    assert len(frame) == FRAME_OVERHEAD + length
    assert struct.unpack_from("<I", frame, 6 + length)[0] == zlib.crc32(frame[1:6 + length])
    expected = [2.0, 5, 1, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], None, None]
    assert msgpack.unpackb(frame[6:6 + length]) == expected
    assert length == 79  # 89 bytes a sample without grip or raw


# --- frames from samples ----------------------------------------------------------------


def staggered() -> list[SensorSample]:
    """Head at 90 Hz, hands at 60 Hz from t=0.05 s, pelvis at 30 Hz; one invalid pelvis sample."""
    out = []
    for role, rate, t0 in ((Role.HEAD, 90, 0.0), (Role.PELVIS, 30, 0.0), (Role.LEFT_HAND, 60, 0.05),
                           (Role.RIGHT_HAND, 60, 0.05)):
        for k in range(int(rate * 0.3)):
            t = t0 + k / rate
            grip = 0.1 * k % 1 if role == Role.RIGHT_HAND else None
            out.append(sample(role, t, (float(role), t, float(k)), valid=not (role == Role.PELVIS and k == 3),
                              grip=grip))
    return out


def reference_frames(samples, clock):
    """A slow, obvious sample-and-hold, for checking the vectorized one."""
    times = sorted(s.t_s for s in samples if s.role == clock)
    rows = []
    for t in times:
        row = {}
        for r in Role:
            before = [s for s in samples if s.role == r and s.t_s <= t]
            row[r] = max(before, key=lambda s: s.t_s) if before else None
        rows.append(row)
    return times, rows


def test_frames_from_staggered_samples():
    samples = staggered()
    rng = np.random.default_rng(1)
    shuffled = [samples[i] for i in rng.permutation(len(samples))]
    fr = frames_from_samples(shuffled)
    times, rows = reference_frames(samples, Role.HEAD)
    assert np.array_equal(fr.t_s, times) and len(fr) == 27
    for f, row in enumerate(rows):
        for r in Role:
            s = row[r]
            if s is None:
                assert not fr.valid[f, r] and np.array_equal(fr.orientation_wxyz[f, r], [1, 0, 0, 0])
            else:
                assert fr.valid[f, r] == s.valid
                assert np.array_equal(fr.position_m[f, r], s.position_m)
        right = row[Role.RIGHT_HAND]
        assert fr.grip[f, 1] == (right.grip if right else 0.0) and fr.grip[f, 0] == 0.0
    # the invalid pelvis sample (k=3, t=0.1 s) holds until the next pelvis sample
    pelvis_invalid = ~fr.valid[:, Role.PELVIS]
    assert np.array_equal(fr.t_s[pelvis_invalid], [t for t in times if 0.1 <= t < 4 / 30])
    left = fr.valid[:, Role.LEFT_HAND]
    assert not left[fr.t_s < 0.05].any() and left[fr.t_s >= 0.05].all()


def test_frames_clock_ties_go_to_pelvis_and_roles_can_be_limited():
    samples = [sample(Role.HEAD, 0.0), sample(Role.HEAD, 1.0),
               sample(Role.PELVIS, 0.5), sample(Role.PELVIS, 1.5)]
    assert frames_from_samples(samples).t_s.tolist() == [0.5, 1.5]
    only_head = frames_from_samples(samples, roles=[Role.HEAD])
    assert only_head.t_s.tolist() == [0.0, 1.0] and not only_head.valid[:, Role.PELVIS].any()
    assert len(frames_from_samples([])) == 0
    rec = decode_recording(encode_recording(four_sensor_header(), samples))
    assert np.array_equal(rec.frames().position_m, frames_from_samples(samples).position_m)
