"""The asyncio transports: the serial link against the pty emulators (startup, stamping,
raw records, watchdog, reconnect with backoff, a port that vanishes or fails mid-read),
the HID link against a fake hidapi device (mode switch, reports, watchdog, reconnect),
the device source that turns both into samples, and the ``devices`` / ``emulate`` commands."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import sys
import time
import tty
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from avatar_server.cli import main as cli_main
from avatar_server.daemon.config import config_from_dict
from avatar_server.daemon.devices import DeviceSource
from avatar_server.devices import fastrak, flock, hydra, liberty
from avatar_server.devices.common import transmitter_frame
from avatar_server.devices.emulators import (
    FastrakEmulator,
    FlockEmulator,
    LibertyEmulator,
    RecordingSource,
    SyntheticSource,
)
from avatar_server.devices.hid_transport import HidLink
from avatar_server.devices.transport import CONNECTING, LOST, STREAMING, Backoff, SerialLink
from avatar_server.errors import DeviceError
from avatar_server.recording.format import read_recording
from avatar_server.sensors import Role

REC = Path(__file__).resolve().parent.parent / "recordings" / "cmu_75_17_sit.avrec"
OVERHEAD = transmitter_frame(origin_m=(0.0, 2.2, 0.0))
SCALE = 0.05


async def until(cond, timeout: float, step: float = 0.01) -> float:
    """Wait until cond() holds; the seconds it took (fails after timeout)."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"condition not met within {timeout} s")
        await asyncio.sleep(step)
    return time.monotonic() - t0


@contextlib.asynccontextmanager
async def running_link(link):
    task = asyncio.create_task(link.run())
    try:
        yield link
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def test_backoff_doubles_up_to_the_cap_and_resets():
    b = Backoff(0.5, 3.0)
    assert [b.next() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    b.reset()
    assert b.next() == 0.5
    with pytest.raises(ValueError):
        Backoff(0.0, 1.0)


def fastrak_link(port, out, states, **kw):
    cfg = fastrak.FastrakConfig(frame=OVERHEAD)
    return SerialLink(port, 115200, lambda: fastrak.FastrakParser(cfg, keep_raw=True),
                      lambda attempt: fastrak.startup_steps(cfg, attempt), out.extend,
                      lambda s, why: states.append(s), time_scale=SCALE, backoff=Backoff(0.05, 0.2), **kw)


def test_serial_link_starts_the_fastrak_stamps_arrival_and_keeps_raw_records():
    recording = read_recording(REC)
    out, states = [], []

    async def main():
        with FastrakEmulator(RecordingSource(recording), OVERHEAD) as emu:
            link = fastrak_link(emu.port, out, states)
            async with running_link(link):
                await until(lambda: len(out) >= 40, 3.0)
                t_after = time.monotonic()
                seen = len(out)  # the records stamped before t_after (more arrive until the link stops)
        # read after the emulator stopped: it notes a record once its write returned, which
        # can be after the driver already parsed it
        return link, list(emu.sent), t_after, seen

    link, sent, t_after, seen = asyncio.run(main())
    assert states[:2] == [CONNECTING, STREAMING] and link.stats.failures == 0
    assert [r.station for r in out[:8]] == [1, 2, 3, 4, 1, 2, 3, 4]
    by_raw = {s.data: s for s in sent}
    for r in out[:40]:
        s = by_raw[r.raw]  # the raw bytes are exactly what the device sent
        assert np.abs(r.position_m - s.position_m).max() < 1e-5
    ts = [r.t_s for r in out[:seen]]
    assert ts == sorted(ts) and ts[-1] <= t_after
    assert 0.004 < (ts[-1] - ts[0]) / (len(ts) - 1) < 0.02  # about one record per 8.3 ms FASTRAK cycle


def test_silent_device_fails_startup_then_backs_off_until_it_powers_on():
    out, states = [], []

    async def main():
        emu = FastrakEmulator(SyntheticSource(), OVERHEAD)  # plugged in, powered off
        try:
            link = fastrak_link(emu.port, out, states)
            link.steps = lambda attempt: fastrak.startup_steps(fastrak.FastrakConfig(frame=OVERHEAD), 1)
            link.reply_margin_s = 0.05
            async with running_link(link):
                await until(lambda: link.stats.failures >= 2, 3.0)
                assert link.state == CONNECTING and not out
                emu.start()
                took = await until(lambda: len(out) >= 4, 3.0)
        finally:
            emu.close()
        return link, took

    link, took = asyncio.run(main())
    assert link.stats.connects == 1 and took < 2.0


def test_watchdog_marks_lost_and_the_link_reconnects_when_the_device_returns():
    out, states = [], []

    async def main():
        with FastrakEmulator(SyntheticSource(), OVERHEAD) as emu:
            link = fastrak_link(emu.port, out, states, watchdog_s=0.5)
            async with running_link(link):
                await until(lambda: link.state == STREAMING and len(out) > 4, 3.0)
                emu.stop()
                lost_after = await until(lambda: link.state != STREAMING, 2.0)
                assert LOST in states
                emu.start()
                n = len(out)
                back_after = await until(lambda: link.state == STREAMING and len(out) > n + 4, 3.0)
        return link, lost_after, back_after

    link, lost_after, back_after = asyncio.run(main())
    assert 0.45 < lost_after < 0.8
    assert back_after < 2.0
    assert link.stats.losses == 1 and link.stats.connects == 2


class FlakyPort:
    """A pyserial port wrapper whose reads fail after ``fail_after`` reads (a USB unplug)."""

    def __init__(self, port, fail_after: int | None) -> None:
        self.port, self.fail_after, self.reads = port, fail_after, 0

    def read(self, n):
        self.reads += 1
        if self.fail_after is not None and self.reads > self.fail_after:
            raise OSError(5, "Input/output error")
        return self.port.read(n)

    def __getattr__(self, name):
        return getattr(self.port, name)

    def __setattr__(self, name, value):
        if name in ("port", "fail_after", "reads"):
            object.__setattr__(self, name, value)
        else:
            setattr(self.port, name, value)


def test_a_vanished_port_is_retried_and_a_read_error_is_a_loss():
    import serial

    out, states = [], []
    opened = []

    def opener(port, **kw):
        opened.append(time.monotonic())
        if len(opened) <= 2:
            raise serial.SerialException(f"could not open port {port}: No such file or directory")
        return FlakyPort(serial.serial_for_url(port, **kw), fail_after=200 if len(opened) == 3 else None)

    async def main():
        with FastrakEmulator(SyntheticSource(), OVERHEAD) as emu:
            link = fastrak_link(emu.port, out, states, opener=opener)
            async with running_link(link):
                await until(lambda: link.stats.losses == 1, 5.0)
                await until(lambda: link.state == STREAMING and link.stats.connects == 2, 3.0)
        return link

    link = asyncio.run(main())
    assert link.stats.failures == 2
    assert opened[1] - opened[0] >= 0.04 and opened[2] - opened[1] >= 0.09  # 0.05 s, then 0.1 s backoff
    assert states.count(LOST) == 1


@pytest.mark.parametrize("kind", ["flock", "liberty"])
def test_serial_link_starts_the_flock_and_the_liberty(kind):
    out = []
    if kind == "flock":
        cfg = flock.FlockConfig(frame=OVERHEAD, hemisphere="lower")
        emu_cls, make, steps = FlockEmulator, lambda: flock.FlockParser(cfg), lambda a: flock.startup_steps(cfg)
    else:
        cfg = liberty.LibertyConfig(frame=OVERHEAD)
        emu_cls, make = LibertyEmulator, lambda: liberty.LibertyParser(cfg)
        steps = lambda a: liberty.startup_steps(cfg, a)  # noqa: E731

    async def main():
        with emu_cls(SyntheticSource(), OVERHEAD) as emu:
            link = SerialLink(emu.port, 115200, make, steps, out.extend, time_scale=SCALE)
            async with running_link(link):
                await until(lambda: len(out) >= 12, 5.0)
        return link

    link = asyncio.run(main())
    assert link.stats.failures == 0
    assert sorted({r.station for r in out}) == [1, 2, 3, 4]
    assert link.parser.bad_records == 0


# --- HID ---------------------------------------------------------------------------------------


class FakeHydra:
    """The hidapi ``device`` surface the HID link uses: read(size, timeout_ms), send_feature_report, close.
    Silent (gamepad mode) until it gets the motion feature report; then one report per read."""

    def __init__(self, silent_after: int | None = None) -> None:
        self.features: list[bytes] = []
        self.motion = False
        self.seq = 0
        self.silent_after = silent_after
        self.closed = False

    def read(self, size, timeout_ms):
        if not self.motion or (self.silent_after is not None and self.seq >= self.silent_after):
            time.sleep(timeout_ms / 1000)
            return []
        time.sleep(0.004)
        self.seq += 1
        c = [dict(position_mm=(100 + self.seq, -50, 300), quat=(1.0, 0.0, 0.0, 0.0), trigger=0.5),
             dict(position_mm=(-100, -50, 300), quat=(0.0, 1.0, 0.0, 0.0), buttons=hydra.BUTTONS["start"])]
        return list(hydra.encode_report(self.seq, c))

    def send_feature_report(self, data):
        self.features.append(bytes(data))
        if hydra.parse_feature_report(bytes(data)) == "motion":
            self.motion = True
        return len(data)

    def close(self):
        self.closed = True


def test_hid_link_switches_to_motion_mode_parses_reports_and_restores_gamepad_mode():
    devices, out, states = [], [], []

    def opener():
        devices.append(FakeHydra())
        return devices[-1]

    async def main():
        link = HidLink(out.extend, lambda s, w: states.append(s), opener=opener, listen_s=0.1, retry_s=0.5,
                       keep_raw=True)
        async with running_link(link):
            await until(lambda: len(out) >= 10 and link.state == STREAMING, 3.0)
        return link

    link = asyncio.run(main())
    dev = devices[0]
    assert [hydra.parse_feature_report(f) for f in dev.features] == ["motion", "gamepad"] and dev.closed
    assert states[:2] == [CONNECTING, STREAMING]
    rep = out[0]
    assert isinstance(rep, hydra.HydraReport) and len(rep.raw) == hydra.REPORT_LEN
    left, right = rep.controllers
    assert np.allclose(left.position_m, [(100 + rep.sequence) / 1000, -0.05, 0.3])
    assert right.pressed("start") and left.trigger == pytest.approx(0.5, abs=0.01)
    assert link.parser.lost_reports == 0


def test_hid_link_watchdog_and_reconnect_after_unplug():
    plugged = {"on": True}
    devices, out, states = [], [], []

    def opener():
        if not plugged["on"]:
            raise DeviceError("no Razer Hydra found by hidapi")
        devices.append(FakeHydra(silent_after=20 if not devices else None))
        return devices[-1]

    async def main():
        link = HidLink(out.extend, lambda s, w: states.append(s), opener=opener, listen_s=0.05, watchdog_s=0.3,
                       backoff=Backoff(0.05, 0.1))
        async with running_link(link):
            await until(lambda: len(out) >= 20, 3.0)
            plugged["on"] = False
            await until(lambda: link.state != STREAMING, 2.0)
            await until(lambda: link.stats.failures >= 2, 2.0)
            plugged["on"] = True
            n = len(out)
            await until(lambda: len(out) > n + 5 and link.state == STREAMING, 3.0)
        return link

    link = asyncio.run(main())
    assert LOST in states and link.stats.connects == 2 and link.stats.losses == 1


def test_the_event_loop_watches_a_posix_port_and_a_vanished_one_is_a_loss():
    pytest.importorskip("serial")
    master, slave = os.openpty()
    tty.setraw(slave)
    out, states = [], []
    record = fastrak.encode_record(1, (2, 11, 1), (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), binary=True)

    async def main():
        link = SerialLink(os.ttyname(slave), 115200, fastrak.FastrakParser, lambda attempt: [], out.extend,
                          lambda state, why: states.append(state), watchdog_s=5.0)
        async with running_link(link):
            await until(lambda: link.state == STREAMING, 2.0)
            assert link._thread is None and link._reader_fd is not None  # no reader thread
            os.write(master, record * 3)
            await until(lambda: len(out) == 3, 2.0)
            os.close(master)  # the device goes away: the port turns readable with nothing (or EIO)
            await until(lambda: link.stats.losses == 1, 2.0)
        return link

    try:
        link = asyncio.run(main())
    finally:
        os.close(slave)
        with contextlib.suppress(OSError):
            os.close(master)
    assert [r.raw for r in out] == [None] * 3 and len({r.t_s for r in out}) == 1  # one chunk, one stamp
    assert LOST in states and link.stats.records == 3


def test_device_sources_shorten_the_gil_switch_interval_while_they_run():
    from avatar_server.daemon import devices as daemon_devices

    cfg = config_from_dict({"avatar": [{"name": "x", "source": {"devices": [
        {"kind": "fastrak", "port": "/dev/null/none",
         "stations": {"1": "head", "2": "pelvis", "3": "left_hand", "4": "right_hand"}}]}}]}).avatars[0].source
    before = sys.getswitchinterval()
    seen = []

    async def main():
        a = DeviceSource("a", cfg, lambda s, r: None)
        b = DeviceSource("b", cfg, lambda s, r: None)
        ta, tb = asyncio.create_task(a.run()), asyncio.create_task(b.run())
        await asyncio.sleep(0.05)
        seen.append(sys.getswitchinterval())
        ta.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await ta
        seen.append(sys.getswitchinterval())  # b still runs
        tb.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await tb
        seen.append(sys.getswitchinterval())

    asyncio.run(main())
    short = min(before, daemon_devices.SWITCH_INTERVAL_S)
    assert seen == [short, short, before]


def test_device_source_gives_one_avatar_samples_from_a_hydra_and_a_fastrak():
    cfg = config_from_dict({"avatar": [{"name": "x", "source": {"devices": [
        {"kind": "hydra", "stations": {"1": "left_hand", "2": "right_hand"}, "filter": False},
        {"kind": "fastrak", "port": "PORT", "stations": {"1": "head", "2": "pelvis"}, "origin_m": [0, 2.2, 0],
         "startup_time_scale": SCALE}]}}]}).avatars[0].source
    got = []

    async def main():
        with FastrakEmulator(SyntheticSource(stations=(1, 2)), OVERHEAD) as emu:
            src_cfg = replace(cfg, devices=(cfg.devices[0], replace(cfg.devices[1], port=emu.port)))
            src = DeviceSource("x", src_cfg, lambda s, r: got.extend(zip(s, r, strict=True)), keep_raw=True,
                               hid_opener=lambda: FakeHydra())
            task = asyncio.create_task(src.run())
            try:
                await until(lambda: {s.role for s, _ in got} == set(Role), 3.0)
                await until(lambda: set(src.states.values()) == {STREAMING}, 1.0)
                states = src.states
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        return states

    states = asyncio.run(main())
    assert set(states.values()) == {STREAMING}
    for s, raw in got:
        assert s.sensor_id == int(s.role) and raw is not None
    hand = next(s for s, _ in got if s.role == Role.LEFT_HAND)
    assert hand.grip == pytest.approx(0.5, abs=0.01)


# --- commands -----------------------------------------------------------------------------------


def test_devices_command_lists_what_pyserial_and_hidapi_see(capsys):
    assert cli_main(["devices", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert isinstance(listed["serial"], list) and isinstance(listed["hid"], list)
    assert cli_main(["devices"]) == 0
    assert "serial ports (pyserial)" in capsys.readouterr().out


def test_emulate_command_prints_the_pty_path(capsys):
    assert cli_main(["emulate", "fastrak", "--from", str(REC), "--seconds", "0.2"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out and out[0].startswith("/dev/")
