"""End to end through a real pseudo-terminal: emulator -> pty -> open the port -> send the
driver's startup sequence -> parse what comes back -> the samples equal the recording's
within the device's quantisation. Also the emulators' replies, polled modes and restart."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from avatar_server.devices import fastrak, flock, liberty
from avatar_server.devices.common import transmitter_frame
from avatar_server.devices.emulators import (
    FastrakEmulator,
    FlockEmulator,
    LibertyEmulator,
    RecordingSource,
    SerialHost,
    SyntheticSource,
)
from avatar_server.devices.emulators.runner import main as runner_main
from avatar_server.errors import DeviceError
from avatar_server.recording.format import read_recording
from avatar_server.transforms import quat_angle

REC = Path(__file__).resolve().parent.parent / "recordings" / "cmu_75_17_sit.avrec"
OVERHEAD = transmitter_frame(origin_m=(0.0, 2.2, 0.0))  # every sensor in the lower (+Z) hemisphere
SCALE = 0.05  # startup waits shrink: the emulators answer at once


@pytest.fixture(scope="module")
def recording():
    return read_recording(REC)


def collect(host, parser, seconds=0.4, want=None):
    out = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and (want is None or len(out) < want):
        out += parser.feed(host.read_available(0.02), time.monotonic())
    return out


def assert_matches_recording(records, sent, recording, pos_tol_m, angle_tol_rad, station_to_sensor):
    assert len(records) >= 8
    a = recording.arrays
    for r, s in zip(records, sent, strict=False):
        assert r.station == s.station
        assert a.sensor_id[s.index] == station_to_sensor[r.station]
        assert np.abs(r.position_m - a.position_m[s.index]).max() <= pos_tol_m
        assert quat_angle(r.orientation_wxyz, a.orientation_wxyz[s.index]) <= angle_tol_rad
        assert r.valid


@pytest.mark.parametrize("binary,pos_tol,ang_tol", [(True, 2e-6, 1e-5), (False, 0.0051 * 0.0254, 4e-4)])
def test_fastrak_end_to_end(recording, binary, pos_tol, ang_tol):
    cfg = fastrak.FastrakConfig(binary=binary, frame=OVERHEAD)
    source = RecordingSource(recording)
    with FastrakEmulator(source, OVERHEAD) as emu, SerialHost(emu.port) as host:
        n0 = start_streaming(emu, host, fastrak.startup_steps(cfg))
        t0 = time.monotonic()
        parser = fastrak.FastrakParser(cfg)
        records = collect(host, parser, 0.4)
        elapsed = time.monotonic() - t0
        sent = list(emu.sent)[n0:]
    assert parser.dropped_bytes == 0 and parser.bad_records == 0
    assert [r.station for r in records[:8]] == [1, 2, 3, 4, 1, 2, 3, 4]
    assert 0.5 * 120 * elapsed < len(records) < 1.5 * 120 * elapsed + 8  # 120 records/s in all
    assert_matches_recording(records, sent, recording, pos_tol, ang_tol, source.mapping)


def test_fastrak_replies_queries_polling_and_errors():
    with FastrakEmulator(SyntheticSource(stations=(1, 2)), OVERHEAD) as emu, SerialHost(emu.port) as host:
        host.write(b"S")
        info = fastrak.parse_status_record(host.read_exactly(55, 1.0))
        assert info is not None and not info["binary"] and not info["continuous"]
        host.write(b"l1\r")
        assert host.read_exactly(9, 1.0) == b"21l1100\r\n"
        host.write(b"O2\r")
        assert host.read_exactly(16, 1.0) == b"22O  2,  4,  1\r\n"
        host.write(b"H1,0,0,1\rH1\r")
        assert host.read_exactly(26, 1.0) == b"21H   0.00   0.00   1.00\r\n"
        host.write(b"O1,999\r")
        assert host.read_exactly(32, 0.5) == b"2 E*ERROR*O1,999 *ERROR* EC -3\r\n"
        host.write(b"O1,2,11,1\rO2,2,11,1\rfP")
        parser = fastrak.FastrakParser(fastrak.FastrakConfig(stations=(1, 2)))
        recs = collect(host, parser, 0.3, want=2)
        assert [r.station for r in recs] == [1, 2]
        assert collect(host, parser, 0.1) == []  # polled: nothing more
        host.write(b"Su")
        assert fastrak.parse_status_record(host.read_exactly(55, 1.0))["binary"]


def test_fastrak_stop_is_power_off_and_start_is_power_on(recording):
    cfg = fastrak.FastrakConfig(frame=OVERHEAD)
    emu = FastrakEmulator(RecordingSource(recording), OVERHEAD)
    try:
        emu.start()
        with SerialHost(emu.port) as host:
            host.run(fastrak.startup_steps(cfg), time_scale=SCALE)
            assert collect(host, fastrak.FastrakParser(cfg), 0.15)
            emu.stop()
            host.flush_input()
            assert host.read_available(0.15) == b""  # off: silent
            with pytest.raises(DeviceError):
                host.run([fastrak.startup_steps(cfg)[1]], time_scale=SCALE, reply_margin_s=0.1)
        emu.start()  # a driver reconnects and runs its startup again
        with SerialHost(emu.port) as host:
            host.write(b"S")
            assert not fastrak.parse_status_record(host.read_exactly(55, 1.0))["binary"]  # defaults again
            host.run(fastrak.startup_steps(cfg), time_scale=SCALE)
            assert len(collect(host, fastrak.FastrakParser(cfg), 0.2)) >= 4
    finally:
        emu.close()


def test_fastrak_through_pyserial(recording):
    serial = pytest.importorskip("serial")
    cfg = fastrak.FastrakConfig(frame=OVERHEAD)
    with FastrakEmulator(RecordingSource(recording), OVERHEAD) as emu:
        port = serial.Serial(emu.port, 115200, timeout=0.05)
        try:
            port.write(b"c")
            port.reset_input_buffer()
            port.write(b"S")
            assert len(port.read(55)) == 55
            for step in fastrak.startup_steps(cfg)[2:]:
                port.write(step.send)
            parser = fastrak.FastrakParser(cfg)
            records = []
            deadline = time.monotonic() + 0.3
            while time.monotonic() < deadline:
                records += parser.feed(port.read(256), time.monotonic())
        finally:
            port.close()
    assert len(records) >= 8 and parser.bad_records == 0


def start_streaming(emu, host, steps):
    """Run the startup up to its last step (the stream command), then send that: the records
    the emulator sends from then on are the ones the parser must give."""
    host.run(steps[:-1], time_scale=SCALE)
    n0 = len(emu.sent)
    host.run(steps[-1:], time_scale=SCALE)
    return n0


def test_flock_end_to_end_group_stream_and_point_mode(recording):
    cfg = flock.FlockConfig(receivers=(1, 2, 3, 4), hemisphere="lower", range_in=144, frame=OVERHEAD)
    source = RecordingSource(recording)
    with FlockEmulator(source, OVERHEAD, ert=True) as emu, SerialHost(emu.port) as host:
        n0 = start_streaming(emu, host, flock.startup_steps(cfg))
        parser = flock.FlockParser(cfg)
        records = collect(host, parser, 0.3)
        sent = list(emu.sent)[n0:]
        host.write(b"B")  # stop streaming
        time.sleep(0.05)
        host.flush_input()
        host.write(b"B")
        point = collect(host, flock.FlockParser(cfg), 0.3, want=4)
        assert collect(host, parser, 0.1) == []
    assert parser.bad_records == 0 and parser.dropped_bytes == 0
    assert [r.station for r in records[:8]] == [1, 2, 3, 4, 1, 2, 3, 4]
    assert [r.station for r in point] == [1, 2, 3, 4]
    step_m = 4 * 144 / 32768 * 0.0254
    assert_matches_recording(records, sent, recording, step_m / 2 + 1e-9, 4e-4, source.mapping)


def test_flock_replies():
    with FlockEmulator(SyntheticSource(stations=(1, 2)), OVERHEAD) as emu, SerialHost(emu.port) as host:
        host.write(b"O\x24")
        assert host.read_exactly(14, 1.0)[:2] == b"\xa0\xa0"  # accessible, not running yet
        host.write(b"P\x32\x02")
        time.sleep(0.1)
        host.write(b"O\x24O\x02O\x06O\x23")
        reply = host.read_exactly(14 + 4 + 1, 1.0)
        assert reply[:2] == b"\xe0\xe0"
        assert flock.measurement_rate_hz(reply[14:18]) == pytest.approx(100.0)
        assert reply[18] == 0
        host.write(b"\xf2\x5c")  # bird 2: QUATERNION; bird 1 stays POSITION/ANGLES (the default)
        host.write(b"B")
        assert len(host.read_exactly(12, 1.0)) == 12  # master only, no address byte outside group mode
        assert host.read_available(0.1) == b""


def test_liberty_end_to_end(recording):
    cfg = liberty.LibertyConfig(frame=OVERHEAD)
    source = RecordingSource(recording)
    with LibertyEmulator(source, OVERHEAD) as emu, SerialHost(emu.port) as host:
        n0 = start_streaming(emu, host, liberty.startup_steps(cfg))
        parser = liberty.LibertyParser(cfg)
        records = collect(host, parser, 0.3)
        sent = list(emu.sent)[n0:]
        host.write(b"P")  # stop streaming
        time.sleep(0.05)
        host.flush_input()
        host.write(b"P")
        polled = collect(host, liberty.LibertyParser(cfg), 0.3, want=4)
    assert parser.bad_records == 0 and parser.dropped_bytes == 0
    assert [r.station for r in records[:8]] == [1, 2, 3, 4, 1, 2, 3, 4]
    frames = [r.frame_count for r in records]
    assert frames[:8] == [frames[0]] * 4 + [frames[0] + 1] * 4
    assert [r.station for r in polled] == [1, 2, 3, 4]
    assert_matches_recording(records, sent, recording, 2e-6, 1e-5, source.mapping)


def test_runner_smoke(capsys):
    assert runner_main(["liberty", "--synthetic", "--seconds", "0.1"]) == 0
    assert "liberty emulator on /dev/" in capsys.readouterr().out
