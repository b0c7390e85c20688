"""Tracker devices in the daemon, end to end through real pseudo-terminals and websockets:
emulator -> pty -> serial transport -> parser -> device source -> scene -> solver ->
broadcaster -> websocket client, compared with solving the recording's samples directly;
then a device unplugged (emulator stopped) and plugged back in while another user's
device and a replayed avatar keep streaming. Also the config schema and the examples."""

from __future__ import annotations

import asyncio
import contextlib
import copy
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.asyncio.client import connect

from avatar_server.daemon.config import ConfigError, config_from_dict, load_config
from avatar_server.daemon.scene import avatar_body_inputs
from avatar_server.daemon.server import running
from avatar_server.daemon.sources import load_source
from avatar_server.devices.common import transmitter_frame
from avatar_server.devices.emulators import FastrakEmulator, RecordingSource
from avatar_server.recording.format import read_recording
from avatar_server.sensors import Role, SensorFrames
from avatar_server.skeleton import forward_kinematics
from avatar_server.solvers import make_solver
from avatar_server.wire import ClientDecoder, Event, EventKind, FrameMessage, Hello

ROOT = Path(__file__).resolve().parent.parent
SIT = ROOT / "recordings" / "cmu_75_17_sit.avrec"
WALK = ROOT / "recordings" / "cmu_131_01_walk_kneel.avrec"
ORIGIN = (0.0, 2.2, 0.0)  # overhead: every sensor in the transmitter's lower hemisphere
STATIONS = {"1": "head", "2": "pelvis", "3": "left_hand", "4": "right_hand"}


class LoggedFastrak(FastrakEmulator):
    """Remembers (host time the write finished, station, recording index) of every record it sends."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.log: list[tuple[float, int, int]] = []

    def _send_record(self, station, index, position_m, orientation_wxyz, data) -> None:
        super()._send_record(station, index, position_m, orientation_wxyz, data)
        self.log.append((time.monotonic(), station, index))


def fastrak_device(port: str, **extra) -> dict:
    return {"kind": "fastrak", "port": port, "stations": STATIONS, "origin_m": list(ORIGIN),
            "startup_time_scale": 0.05, "reconnect_s": [0.1, 0.4], **extra}


def device_avatar(name: str, port: str, **source) -> dict:
    return {"name": name, "solver": "paper", "source": {"devices": [fastrak_device(port)], **source}}


def server_config(avatars: list[dict], rate_hz: float = 480.0):
    return config_from_dict({"server": {"port": 0, "shutdown_timeout_s": 1.0},
                             "tick": {"rate_hz": rate_hz}, "avatar": avatars}, None)


async def collect(ws, dec, seconds: float, into: list, enough=None) -> None:
    """Decode messages for ``seconds`` (or until ``enough(into)``), with their arrival times."""
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0 and not (enough and enough(into)):
        with contextlib.suppress(asyncio.TimeoutError):
            into.append((time.monotonic(), dec.decode(await asyncio.wait_for(ws.recv(), left))))


# The tests' clients share the event loop with the daemon and read in bursts: websockets'
# closing handshake waits out close_timeout behind a full receive queue, so it is short. (An
# unbounded queue would hide the backpressure that makes the daemon drop frames for a slow
# reader: a client on a loaded machine would fall seconds behind.)
CLOSE_TIMEOUT_S = 1.0


def n_frames(msgs, avatar_id: int) -> int:
    return sum(a.avatar_id == avatar_id for _, m in msgs if isinstance(m, FrameMessage) for a in m.avatars)


def test_client_pose_matches_solving_the_recording_directly():
    recording = read_recording(SIT)
    emu = LoggedFastrak(RecordingSource(recording), transmitter_frame(origin_m=ORIGIN)).start()
    cfg = server_config([device_avatar("tracked", emu.port, calibration=str(SIT)),
                         {"name": "walker", "solver": "paper", "source": {"recording": str(WALK)}}])

    async def main():
        async with running(cfg) as srv:
            async with connect(f"ws://127.0.0.1:{srv.port}", compression=None, close_timeout=CLOSE_TIMEOUT_S) as ws:
                dec = ClientDecoder()
                got: list = []
                tracked = srv.scene.by_name("tracked")
                # the solve time decides the frame rate; a loaded machine solves less often
                await collect(ws, dec, 8.0, got, lambda m: n_frames(m, tracked.id) >= 40)
                health = srv.health()
            return got, tracked.id, tracked.skeleton, health

    try:
        got, aid, skeleton, health = asyncio.run(main())
    finally:
        emu.close()
    assert health["devices"] == {"tracked": {"fastrak " + emu.port: "streaming"}}
    assert isinstance(got[0][1], Hello)
    states = [a for _, m in got if isinstance(m, FrameMessage) for a in m.avatars if a.avatar_id == aid]
    assert len(states) >= 20, len(states)
    assert sum(a.avatar_id != aid for _, m in got if isinstance(m, FrameMessage) for a in m.avatars) >= 20

    # The reference: the same solver, built from the recording alone, fed the recording's
    # samples that the emulator had sent by each frame's newest sample (sample-and-hold).
    ref_cfg = config_from_dict({"avatar": [{"name": "r", "source": {"recording": str(SIT)}}]}).avatars[0]
    data = load_source(ref_cfg.source)
    ref_skel, mounts = avatar_body_inputs(ref_cfg, data)
    assert np.allclose(ref_skel.offsets_m, skeleton.offsets_m)
    solver = make_solver("paper", ref_skel, mounts, data.floor_y_m)
    a = recording.arrays
    log = sorted(emu.log)
    times = np.array([t for t, _, _ in log])
    role_of = {1: Role.HEAD, 2: Role.PELVIS, 3: Role.LEFT_HAND, 4: Role.RIGHT_HAND}
    worst = 0.0
    for st in states:
        # The frame's newest record arrived at t_sensor_s; which records had been written by
        # then is only known to a few ms on a loaded machine, so try the neighbours too (more
        # after than before: the emulator notes a record once its write returned, which on a
        # busy machine can be after the daemon read it, and a station cycle is 4 records).
        k = int(np.searchsorted(times, st.t_sensor_s, side="right"))
        best = None
        for kk in range(max(k - 3, 1), min(k + 8, len(log)) + 1):
            newest: dict[Role, int] = {}
            for _, station, i in log[:kk]:
                newest[role_of[station]] = i
            if len(newest) < 4:
                continue
            idx = [newest[r] for r in Role]
            trial = copy.deepcopy(solver)
            frames = SensorFrames(np.array([st.t_sensor_s]), a.position_m[idx][None], a.orientation_wxyz[idx][None],
                                  np.ones((1, 4), bool), np.zeros((1, 2)))
            pose = trial.solve(frames)
            _, want = forward_kinematics(ref_skel, pose.local_rot[0], pose.root_pos_m[0])
            _, have = forward_kinematics(skeleton, st.local_quat, st.root_pos_m)
            err = float(np.linalg.norm(have - want, axis=-1).max())
            if best is None or err < best[0]:
                best = (err, trial)
        assert best is not None
        err, solver = best
        worst = max(worst, err)
        assert all(st.sensor_valid)
    assert 0 < worst < 0.01, worst  # wire quantization (about 1 mm) plus float32 on the wire


def test_unplugging_one_device_flags_it_stale_and_it_reconnects_while_others_stream():
    rec = read_recording(SIT)
    frame = transmitter_frame(origin_m=ORIGIN)
    emu_a = FastrakEmulator(RecordingSource(rec), frame).start()
    emu_b = FastrakEmulator(RecordingSource(rec), frame).start()
    # 120 Hz ticks: the client here shares the daemon's event loop, which must leave it time to read
    cfg = server_config([device_avatar("alice", emu_a.port), device_avatar("bob", emu_b.port),
                         {"name": "walker", "solver": "paper", "source": {"recording": str(WALK)}}], rate_hz=120.0)

    def alice_events(msgs, kind):
        return [(t, e) for t, e in msgs if isinstance(e, Event) and e.kind == kind and e.avatar_id == ids["alice"]]

    def alice_lost(msgs) -> bool:
        return len(alice_events(msgs, EventKind.SOURCE_LOST)) == 4 and any(
            not any(a.sensor_valid) for _, a in frames_of(msgs, "alice"))

    def alice_back(msgs) -> bool:
        return len(alice_events(msgs, EventKind.SOURCE_BACK)) == 4 and any(
            all(a.sensor_valid) for _, a in frames_of(msgs, "alice"))

    def frames_of(msgs, name):
        """(the server's send time, the avatar's state) of every frame holding the avatar: a
        client that reads late on a loaded machine must not make the server look late."""
        return [(m.t_send_s, a) for _, m in msgs if isinstance(m, FrameMessage)
                for a in m.avatars if a.avatar_id == ids[name]]

    ids: dict[str, int] = {}

    async def main():
        async with running(cfg) as srv:
            ids.update({n: srv.scene.by_name(n).id for n in ("alice", "bob", "walker")})
            async with connect(f"ws://127.0.0.1:{srv.port}", compression=None, close_timeout=CLOSE_TIMEOUT_S) as ws:
                dec = ClientDecoder()
                before: list = []
                await collect(ws, dec, 0.8, before)
                t_unplug = time.monotonic()
                emu_a.stop()
                during: list = []
                # the watchdog (2 s) notices; a client on a loaded machine reads late, so read on
                # until the events and a stale frame are in (the times checked are the server's)
                await collect(ws, dec, 10.0, during, alice_lost)
                t_replug = time.monotonic()
                emu_a.start()
                after: list = []
                await collect(ws, dec, 8.0, after, alice_back)
                stats = srv.device_sources[ids["alice"]].devices[0].link.stats
            return before, during, after, t_unplug, t_replug, stats

    try:
        before, during, after, t_unplug, t_replug, stats = asyncio.run(main())
    finally:
        emu_a.close()
        emu_b.close()

    assert frames_of(before, "alice") and all(all(a.sensor_valid) for _, a in frames_of(before, "alice")[-5:])
    lost = alice_events(during, EventKind.SOURCE_LOST)
    assert sorted(e.sensor for _, e in lost) == [0, 1, 2, 3]
    stale = [(t, a) for t, a in frames_of(during, "alice") if not any(a.sensor_valid)]
    assert stale, "the frames flag alice's sensors as stale"
    assert stale[0][0] - t_unplug < 2.5, stale[0][0] - t_unplug  # the 2 s watchdog, on the server's clock
    assert all(s == 255 for s in stale[-1][1].sensor_age_ms)
    # the held pose: the stale frames repeat the last pose
    assert np.allclose(stale[0][1].root_pos_m, stale[-1][1].root_pos_m)
    # bob and the replayed walker never stopped
    for name in ("bob", "walker"):
        ts = [t for t, _ in frames_of(during, name) if t > t_unplug]
        assert len(ts) > 5 and max(np.diff([t_unplug, *ts])) < 1.0, name
    back = alice_events(after, EventKind.SOURCE_BACK)
    assert sorted(e.sensor for _, e in back) == [0, 1, 2, 3]
    valid = [t for t, a in frames_of(after, "alice") if all(a.sensor_valid)]
    # reconnect: a backoff of at most 0.4 s, maybe an attempt begun before the replug that times
    # out (0.6 s), then the startup sequence (about 20 commands, scaled for the emulator)
    assert valid and valid[0] - t_replug < 3.0, valid[0] - t_replug if valid else None
    assert stats.connects == 2 and stats.losses == 1


# --- config --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["fastrak-user", "flock-four-birds", "team-of-four"])
def test_the_examples_load(name):
    cfg = load_config(ROOT / "examples" / f"{name}.toml")
    for a in cfg.avatars:
        assert a.source.kind == "devices"
        assert sorted(r for d in a.source.devices for _, r in d.stations) == list(Role)


def test_a_hydra_and_a_fastrak_share_an_avatar_and_liberty_takes_vectors():
    cfg = config_from_dict({"avatar": [{"name": "x", "source": {"devices": [
        {"kind": "hydra", "stations": {"1": "left_hand", "2": "right_hand"}},
        {"kind": "liberty", "port": "/dev/ttyUSB0", "stations": {"1": "head", "2": "pelvis"},
         "hemisphere": [0, 0, 1], "model": "patriot", "unit": "cm"}]}}]})
    hydra, lib = cfg.avatars[0].source.devices
    assert hydra.port is None and lib.hemisphere == (0.0, 0.0, 1.0) and lib.model == "patriot"


@pytest.mark.parametrize("devices, key, expected", [
    ("vive", "avatar[0].source.devices", "an array of tables"),
    ([{"kind": "vive", "port": "/dev/x", "stations": STATIONS}], "devices[0].kind", "one of fastrak"),
    ([{"kind": "fastrak", "stations": STATIONS}], "devices[0].port", "the serial port"),
    ([{"kind": "fastrak", "port": "/dev/x"}], "devices[0].stations", "a table of station -> role"),
    ([{"kind": "fastrak", "port": "/dev/x", "stations": {**STATIONS, "1": "tail"}}], "stations.1",
     "unknown sensor role"),
    ([{"kind": "fastrak", "port": "/dev/x", "stations": {**STATIONS, "5": "head"}}], "stations.5",
     "station number from 1 to 4"),
    ([{"kind": "fastrak", "port": "/dev/x", "stations": {"1": "head", "2": "pelvis"}}], "source.devices",
     "no station is the left_hand, right_hand sensor"),
    ([{"kind": "fastrak", "port": "/dev/x", "stations": {"1": "head", "2": "head", "3": "left_hand",
                                                           "4": "right_hand"}}], "stations.2", "already given"),
    ([{"kind": "flock", "port": "/dev/x", "stations": STATIONS, "hemisphere": [0, 0, 1]}], "hemisphere",
     "a Flock hemisphere name"),
    ([{"kind": "fastrak", "port": "/dev/x", "stations": STATIONS, "speed": 3}], "devices[0].speed", "unknown key"),
    ([{"kind": "flock", "port": "/dev/x", "stations": STATIONS, "range_in": 50}], "range_in", "36, 72 or 144"),
])
def test_device_mistakes_are_named_precisely(devices, key, expected):
    with pytest.raises(ConfigError) as e:
        config_from_dict({"avatar": [{"name": "x", "source": {"devices": devices}}]})
    msg = str(e.value)
    assert key in msg and expected in msg, msg


def test_one_port_serves_one_avatar():
    with pytest.raises(ConfigError, match="port /dev/ttyUSB0 is also used by avatar 'a'"):
        config_from_dict({"avatar": [device_avatar("a", "/dev/ttyUSB0"), device_avatar("b", "/dev/ttyUSB0")]})
