"""Replay control (protocol/SPEC.md message 20, event 6) on a real daemon over loopback.

Frames keep the server's clock in ``t_sensor_s``, so where each frame is in the
recording is read back from the frame itself: standing, the paper solver puts the root
exactly on the pelvis sensor's segment, so the frame's root position (0.1 mm grid) finds
the pelvis sample it was solved from, and that sample's time in the recording is the
frame's replay position (sensor times are the samples' exact due times, so the speed
is measured to about one sample interval). The walker walks from 4.3 s to 6.6 s of its
recording: the position checks run there, where the root moves and the figure stands.
Pause stops the frames (the replay delivers no samples, so no solve ticks for that
avatar) and so their sensor times; seek jumps the position; rate 2 doubles its speed.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import replace

import numpy as np
import pytest
from test_daemon_server import TOKEN, WALK, recv_until, url
from test_devices_daemon import fastrak_device
from websockets.asyncio.client import connect

from avatar_server.calibration import segment_frames
from avatar_server.daemon.config import config_from_dict
from avatar_server.daemon.scene import avatar_body_inputs
from avatar_server.daemon.server import running
from avatar_server.daemon.sources import ReplayCursor, load_source
from avatar_server.recording.frames import frames_from_samples
from avatar_server.sensors import Role
from avatar_server.wire import (
    ClientDecoder,
    Error,
    ErrorCode,
    Event,
    EventKind,
    FrameMessage,
    Hello,
    Replay,
    encode_client_message,
)


def replay_config(**walker_source):
    return config_from_dict({
        "server": {"port": 0, "shutdown_timeout_s": 1.0},
        "tick": {"rate_hz": 60.0},
        "limits": {"ping_interval_s": 30.0, "ping_timeout_s": 30.0},
        "auth": {"token": TOKEN},
        "avatar": [
            {"name": "walker", "solver": "paper", "source": {"recording": str(WALK), **walker_source}},
            {"name": "live", "solver": "paper",
             "source": {"devices": [fastrak_device("/dev/no-such-tracker-port")]}},
        ]}, None)


class Timeline:
    """Recording time of a root position: the walker's pelvis segment over its recording."""

    def __init__(self, cfg) -> None:
        a_cfg = cfg.avatars[0]
        data = load_source(a_cfg.source)
        _, mounts = avatar_body_inputs(a_cfg, data)
        frames = frames_from_samples(data.arrays)
        _, pos = segment_frames(frames, mounts)
        self.root = pos[:, Role.PELVIS]
        self.t_s = frames.t_s - data.arrays.t_s[0]
        self.duration_s = data.period_s

    def position_s(self, root_pos_m: np.ndarray) -> float:
        d = np.linalg.norm(self.root - root_pos_m, axis=1)
        k = int(np.argmin(d))
        assert d[k] < 5e-4, f"no pelvis sample within 0.5 mm of the frame's root ({d[k] * 1e3:.2f} mm)"
        return float(self.t_s[k])


@pytest.fixture(scope="module")
def timeline():
    return Timeline(replay_config())


async def walker_frames(ws, dec, walker: int, seconds: float) -> list[tuple[float, float]]:
    """(t_recv, t_sensor_s, root_pos_m, posture) of every walker frame for ``seconds``."""
    out = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            m = dec.decode(await asyncio.wait_for(ws.recv(), left))
        except TimeoutError:
            break
        if isinstance(m, FrameMessage):
            for a in m.avatars:
                if a.avatar_id == walker:
                    out.append((time.monotonic(), a.t_sensor_s, a.root_pos_m.copy(), a.posture))
    return out


@contextlib.asynccontextmanager
async def daemon_and_client(cfg=None):
    """A daemon on loopback and one websocket client that has read its hello: (srv, ws, dec, hello)."""
    async with running(cfg or replay_config()) as srv:
        async with connect(url(srv), compression=None) as ws:
            dec = ClientDecoder()
            yield srv, ws, dec, await recv_until(ws, dec, lambda m: isinstance(m, Hello))


def positions(timeline: Timeline, frames: list) -> tuple[np.ndarray, np.ndarray]:
    """Recording positions and sensor times of the standing frames (most of them)."""
    standing = [f for f in frames if f[3] == 0]
    assert len(standing) >= 0.9 * len(frames)
    return np.array([timeline.position_s(f[2]) for f in standing]), np.array([f[1] for f in standing])


async def control(ws, dec, walker: int, action: str, **kw) -> Event:
    await ws.send(encode_client_message(Replay(TOKEN, walker, action, **kw)))
    return await recv_until(ws, dec, lambda m: isinstance(m, Event) and m.kind == EventKind.REPLAY_STATE)


def test_hello_carries_replay_state_and_errors_for_bad_controls():
    async def main():
        async with daemon_and_client() as (srv, ws, dec, hello):
            infos = {a.name: a for a in hello.avatars}
            assert infos["live"].replay is None
            st = infos["walker"].replay
            assert st is not None and not st.paused and st.rate == 1.0
            assert 0.0 <= st.position_s < 3.0 and st.duration_s == pytest.approx(
                srv.scene.avatars[infos["walker"].avatar_id].data.period_s)
            walker, live = infos["walker"].avatar_id, infos["live"].avatar_id
            cases = [
                (Replay("wrong-token-0000", walker, "pause"), ErrorCode.UNAUTHORIZED),
                (Replay(TOKEN, live, "pause"), ErrorCode.NOT_AVAILABLE),
                (Replay(TOKEN, 99, "pause"), ErrorCode.UNKNOWN_AVATAR),
                (Replay(TOKEN, walker, "rewind"), ErrorCode.BAD_FIELD),
                (Replay(TOKEN, walker, "seek"), ErrorCode.BAD_FIELD),
                (Replay(TOKEN, walker, "rate", rate=0.0), ErrorCode.BAD_FIELD),
                (Replay(TOKEN, walker, "rate", rate=17.0), ErrorCode.BAD_FIELD),
                (Replay(TOKEN, walker, "play", rate=2.0), ErrorCode.BAD_FIELD),
            ]
            for msg, code in cases:
                await ws.send(encode_client_message(msg))
                err = await recv_until(ws, dec, lambda m: isinstance(m, Error))
                assert (err.code, err.fatal) == (code, False) and err.request in (None, 20), (msg, err)
                if code == ErrorCode.NOT_AVAILABLE:
                    assert "live" in err.message
            assert srv.replay_state(walker).paused is False  # nothing was applied
            await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage) and m.avatars)  # still serving

    asyncio.run(main())


def test_pause_seek_and_rate_move_the_replay_position_of_the_frames(timeline):
    async def main():
        async with daemon_and_client() as (srv, ws, dec, hello):
            walker = next(a.avatar_id for a in hello.avatars if a.name == "walker")
            first = await walker_frames(ws, dec, walker, 0.5)
            assert len(first) >= 3  # frames flow (a loaded machine may deliver few)
            # pause: the walker's frames stop (no samples, no solve), the state says where it stopped
            ev = await control(ws, dec, walker, "pause")
            assert ev.replay.paused and ev.avatar_id == walker
            paused = await walker_frames(ws, dec, walker, 0.8)
            # frames solved before the pause may still be on their way; none is newer than it
            assert all(f[1] <= ev.t_s for f in paused)
            assert len(paused) <= 3, f"{len(paused)} frames while paused"
            assert srv.replay_state(walker).position_s == pytest.approx(ev.replay.position_s)
            # seek while paused: the position jumps, still no frames; play: frames from there
            ev = await control(ws, dec, walker, "seek", position_s=4.3)
            assert ev.replay.position_s == pytest.approx(4.3) and ev.replay.paused
            assert await walker_frames(ws, dec, walker, 0.3) == []
            ev = await control(ws, dec, walker, "play")
            assert not ev.replay.paused
            pos, t = positions(timeline, await walker_frames(ws, dec, walker, 0.6))
            assert len(pos) >= 4 and 4.3 <= pos[0] <= 4.35, pos[:3]
            speed = (pos[-1] - pos[0]) / (t[-1] - t[0])
            assert speed == pytest.approx(1.0, rel=0.1)
            # rate 2: twice the recording time per second of sensor (server) time
            ev = await control(ws, dec, walker, "rate", rate=2.0)
            assert ev.replay.rate == 2.0
            pos, t = positions(timeline, await walker_frames(ws, dec, walker, 0.8))
            assert len(pos) >= 4 and pos[-1] < 6.6
            speed = (pos[-1] - pos[0]) / (t[-1] - t[0])
            assert speed == pytest.approx(2.0, rel=0.1), speed
            # the state extrapolated to a frame's sensor time is that frame's position
            st = srv.replay_state(walker, t[-1])
            assert st.position_s == pytest.approx(pos[-1], abs=0.05)
            ext = ev.replay.position_s + (t[-1] - ev.t_s) * ev.replay.rate
            assert ext == pytest.approx(pos[-1], abs=0.05)

    asyncio.run(main())


def test_a_looping_replay_wrapping_around_sends_replay_state():
    async def main():
        async with daemon_and_client() as (srv, ws, dec, hello):
            walker = next(a.avatar_id for a in hello.avatars if a.name == "walker")
            duration = next(a.replay.duration_s for a in hello.avatars if a.name == "walker")
            await control(ws, dec, walker, "seek", position_s=duration - 0.3)
            ev = await recv_until(ws, dec, lambda m: isinstance(m, Event) and m.kind == EventKind.REPLAY_STATE,
                                  timeout=3.0)
            assert ev.replay.position_s < 0.2 and not ev.replay.paused

    asyncio.run(main())


def test_python_client_steers_the_replay_and_tracks_its_state():
    from avatar_client import AvatarClient, ServerError

    async def main():
        async with running(replay_config()) as srv:
            async with AvatarClient.connect(url(srv), token=TOKEN) as c:
                await c.subscribe()
                walker = c.avatar_id("walker")
                assert set(c.replays) == {walker}
                st = await c.replay("walker", "seek", position_s=5.0)
                assert st.position_s == pytest.approx(5.0, abs=0.3)  # the state is taken when the event is sent
                st = await c.replay("walker", "rate", rate=0.5)
                assert st.rate == 0.5 and c.replays[walker] == st
                frame = await anext(_frames_of(c, walker))
                pose = frame.avatars[walker]
                assert c.replay_position_s("walker", pose.t_sensor_s) == pytest.approx(
                    srv.replay_state(walker, pose.t_sensor_s).position_s, abs=1e-6)
                with pytest.raises(ServerError) as e:
                    await c.replay("live", "pause")
                assert e.value.code == ErrorCode.NOT_AVAILABLE

    asyncio.run(main())


async def _frames_of(c, avatar: int):
    async for f in c.frames():
        if avatar in f.avatars:
            yield f


def test_cursor_control_keeps_the_position_continuous_and_stamps_monotonic(timeline):
    cfg = replay_config()
    data = load_source(cfg.avatars[0].source)
    cur = ReplayCursor(data, 100.0)
    a, _ = cur.take_due(101.0)
    cur.pause(101.0)
    assert cur.position_s(105.0) == pytest.approx(1.0) and cur.take_due(105.0)[0] == []
    cur.play(105.0)
    b, _ = cur.take_due(105.5)
    assert b and b[0].t_s >= a[-1].t_s and b[0].t_s >= 105.0 - 0.01
    cur.set_rate(4.0, 105.5)
    c, _ = cur.take_due(106.0)  # 2 s of data in half a second
    assert cur.position_s(106.0) == pytest.approx(3.5)
    rel = data.arrays.t_s - data.arrays.t_s[0]
    assert len(c) == pytest.approx(np.count_nonzero((rel > 1.5) & (rel <= 3.5)), abs=4)
    cur.seek(-5.0, 106.0)
    assert cur.position_s(106.0) == 0.0
    cur.seek(1e9, 106.0)  # the end of a looping replay is its start
    assert cur.position_s(106.0) == 0.0
    with pytest.raises(ValueError):
        cur.set_rate(0.0, 106.0)
    # not looping: the end is the end, and a seek starts it again
    once = ReplayCursor(data, 0.0, loop=False)
    once.seek(1e9, 0.0)
    assert once.position_s(0.0) == pytest.approx(data.period_s) and once.next_due_s() is None
    once.seek(1.0, 10.0)
    assert once.next_due_s() == pytest.approx(10.0 + rel[rel >= 1.0][0] - 1.0)


def test_the_configured_rate_is_in_the_hello():
    cfg = replay_config(rate=2.0)
    cfg = replace(cfg, avatars=cfg.avatars[:1])

    async def main():
        async with daemon_and_client(cfg) as (srv, ws, dec, hello):
            assert hello.avatars[0].replay.rate == 2.0

    asyncio.run(main())


def test_pausing_one_of_a_batch_holds_its_sensor_time_while_the_other_plays():
    base = replay_config()
    second = replace(base.avatars[0], name="walker2", source=replace(base.avatars[0].source, seek_s=2.0))
    cfg = replace(base, avatars=(base.avatars[0], second))

    async def main():
        async with daemon_and_client(cfg) as (srv, ws, dec, hello):
            ids = {a.name: a.avatar_id for a in hello.avatars}
            a, b = (srv.scene.avatars[ids[n]] for n in ("walker", "walker2"))
            assert srv.scene.group_of(a) is srv.scene.group_of(b)  # solved in one batch
            # a batch waits until every member has had each sensor once: let both start first
            await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage) and len(m.avatars) == 2, timeout=10)
            ev = await control(ws, dec, ids["walker2"], "pause")
            got: dict[int, list[float]] = {ids["walker"]: [], ids["walker2"]: []}
            end = time.monotonic() + 1.0
            while (left := end - time.monotonic()) > 0:
                with contextlib.suppress(TimeoutError):
                    m = dec.decode(await asyncio.wait_for(ws.recv(), left))
                    if isinstance(m, FrameMessage):
                        for s in m.avatars:
                            got[s.avatar_id].append(s.t_sensor_s)
            playing, paused = got[ids["walker"]], got[ids["walker2"]]
            assert len(playing) >= 3 and playing[-1] - ev.t_s > 0.5
            # the paused one may still get frames (its batch partner ticks), never newer sensor data
            assert all(t <= ev.t_s for t in paused)

    asyncio.run(main())


def test_replays_started_together_deliver_in_step_and_meet_in_each_tick():
    # Four walkers replay one 120 Hz recording at seeks a whole number of frames apart. Each
    # replay takes a moment to set up, so before they shared a start time each ran about a
    # millisecond behind the one before, and the tick that the first one's sample woke held
    # the others' samples of the previous frame: up to a period (8 ms) of added latency.
    walkers = [{"name": f"w{i}", "solver": "paper", "source": {"recording": str(WALK), "seek_s": 0.25 * i}}
               for i in range(4)]
    cfg = config_from_dict({"server": {"port": 0, "shutdown_timeout_s": 1.0}, "tick": {"rate_hz": 120.0},
                            "avatar": walkers}, None)
    spreads = []

    async def main():
        async with running(cfg) as srv:
            def observe(tick, solved):
                if len(solved) == 4:
                    t = [s.t_sample_s for s in solved]
                    spreads.append(max(t) - min(t))

            srv.loop.observers.append(observe)
            deadline = time.monotonic() + 10.0
            while len(spreads) < 60 and time.monotonic() < deadline:
                await asyncio.sleep(0.05)

    asyncio.run(main())
    assert len(spreads) >= 60
    # 0.25 s is 30 frames at 120 Hz; the recording's frame times are rounded to 0.1 us
    assert float(np.median(spreads)) < 1e-4, f"median spread {np.median(spreads) * 1e3:.2f} ms"


def test_samples_a_tick_took_do_not_wake_another_tick_for_nothing():
    # Before, the loop cleared its wake-up before the tick gave way to the other tasks, so the
    # samples delivered meanwhile (taken by that tick's snapshot) woke it again at once: a
    # second tick found nothing new and used up the rate budget, and the next real tick had
    # to wait (with a client connected, 1 tick in 7 was empty and frames were 3 ms later).
    walkers = [{"name": f"w{i}", "solver": "paper", "source": {"recording": str(WALK), "seek_s": 0.25 * i}}
               for i in range(4)]
    cfg = config_from_dict({"server": {"port": 0, "shutdown_timeout_s": 1.0}, "tick": {"rate_hz": 120.0},
                            "avatar": walkers}, None)
    calls = {"empty": 0, "ticks": 0}

    async def main():
        async with running(cfg) as srv:
            real = srv.loop.tick_once

            async def tick_once():
                tick = await real()
                calls["ticks" if tick is not None else "empty"] += 1
                return tick

            srv.loop.tick_once = tick_once
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                await recv_until(ws, dec, lambda m: isinstance(m, Hello))
                calls.update(empty=0, ticks=0)
                deadline = time.monotonic() + 10.0
                while calls["ticks"] < 120 and time.monotonic() < deadline:
                    await walker_frames(ws, dec, 0, 0.05)

    asyncio.run(main())
    assert calls["ticks"] >= 120
    assert calls["empty"] <= calls["ticks"] // 10, calls
