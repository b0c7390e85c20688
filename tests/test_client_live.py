"""The Python client and ``avatar-server watch`` against a real daemon on loopback.

One daemon for the module, on port 0 (docs/style.md section 7), runs in its own
thread and event loop, as another process would; each test runs its client in
``asyncio.run`` on the test thread, bounded by a timeout. The server's solved poses
are taken from the solve loop's observers (as tests/test_daemon_server.py does) and
compared with what the client's own FK makes of the decoded frames.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest
from avatar_client import AvatarClient, Frame, ProtocolMismatch, ServerError
from daemon_thread import Daemon
from websockets.asyncio.server import serve

from avatar_server.cli import main
from avatar_server.daemon.config import (
    AuthConfig,
    AvatarConfig,
    Config,
    LimitsConfig,
    ServerConfig,
    SourceConfig,
    TickConfig,
)
from avatar_server.offline import bundled_recordings_dir
from avatar_server.skeleton import forward_kinematics
from avatar_server.wire import ErrorCode, MsgType

REC = bundled_recordings_dir()
TOKEN = "client-test-token"
TEST_TIMEOUT_S = 20.0


@pytest.fixture(scope="module")
def daemon():
    cfg = Config(
        server=ServerConfig(port=0, shutdown_timeout_s=2.0),
        avatars=(AvatarConfig("walker", SourceConfig("recording", REC / "cmu_131_01_walk_kneel.avrec"), "natural"),
                 AvatarConfig("sitter", SourceConfig("recording", REC / "cmu_75_17_sit.avrec"), "paper")),
        tick=TickConfig(rate_hz=60.0),
        limits=LimitsConfig(ping_interval_s=30.0, ping_timeout_s=30.0),
        auth=AuthConfig(token=TOKEN),
    )
    d = Daemon(cfg).start()
    yield d
    d.close()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TEST_TIMEOUT_S))


async def take(c: AvatarClient, n: int, cond=lambda f: True) -> list[Frame]:
    out = []
    async for f in c.frames():
        if cond(f):
            out.append(f)
            if len(out) == n:
                return out
    raise AssertionError("the stream ended")


def test_connect_read_the_hello_and_get_every_avatar_in_order(daemon):
    async def go():
        async with AvatarClient.connect(daemon.url) as c:
            assert c.hello.protocol == 1 and c.hello.server.startswith("avatar-server/")
            names = {a.name: a.avatar_id for a in c.hello.avatars}
            assert set(names) == {"walker", "sitter"}
            assert c.avatar_id("sitter") == names["sitter"]
            assert c.clock_shared  # loopback: the daemon's monotonic clock is ours
            await c.subscribe()
            frames = await take(c, 40)
            return names, frames, c.stats

    names, frames, stats = run(go())
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs)), "frames out of order or repeated"
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a loopback client missed a tick"
    for name, aid in names.items():
        poses = [f.avatars[aid] for f in frames if aid in f.avatars]
        assert len(poses) > 5, name
        nums = [p.frame for p in poses]
        assert nums == list(range(nums[0], nums[0] + len(nums))), name
        assert poses[0].is_keyframe and not poses[-1].is_keyframe
        p = poses[-1]
        assert p.name == name and p.local_quat.shape == (87, 4) and p.world_positions().shape == (87, 3)
        np.testing.assert_allclose(np.linalg.norm(p.local_quat, axis=1), 1.0, atol=1e-12)
        assert p.posture_name in ("standing", "knee_bending", "knee_on_ground")
        assert 0 <= p.pipeline_latency_s < 1.0 and p.latency_s >= p.pipeline_latency_s - 1e-6
        assert p.t_solve_s >= p.t_sensor_s
    sizes = frames[-1].section_bytes()
    assert set(sizes) == set(frames[-1].avatars) and sum(sizes.values()) < frames[-1].nbytes
    assert stats.decode_errors == 0 and stats.resyncs == 0 and stats.frames_dropped == 0


def test_subscribe_to_one_avatar(daemon):
    async def go():
        async with AvatarClient.connect(daemon.url) as c:
            sitter = c.avatar_id("sitter")
            await c.subscribe(["sitter"])
            # frames already on their way may carry both; the subscription's keyframe starts the new stream
            await take(c, 1, lambda f: set(f.avatars) == {sitter} and f.avatars[sitter].is_keyframe)
            return sitter, await take(c, 15)

    sitter, frames = run(go())
    assert all(set(f.avatars) == {sitter} for f in frames)
    nums = [f.avatars[sitter].frame for f in frames]
    assert nums == list(range(nums[0], nums[0] + len(nums)))


def test_world_positions_from_the_clients_fk_match_the_servers_solve_within_1mm(daemon):
    server: dict[tuple[int, int], tuple] = {}

    def observe(tick, solved):
        for f, s in zip(tick.frames, solved, strict=True):
            server[(f.avatar_id, f.section.frame)] = (s.pose.local_rot[0], s.pose.root_pos_m[0], s.avatar.skeleton)

    daemon.call(daemon.srv.loop.observers.append, observe)
    try:
        async def go():
            async with AvatarClient.connect(daemon.url) as c:
                return await take(c, 60)

        frames = run(go())
    finally:
        daemon.call(daemon.srv.loop.observers.remove, observe)
    bounds = {aid: enc.error_bound_m for aid, enc in daemon.srv.loop.encoders.items()}
    worst, compared = 0.0, 0
    for f in frames:
        for aid, pose in f.avatars.items():
            if (aid, pose.frame) not in server:
                continue  # solved before the observer was in place
            rot, root, skel = server[(aid, pose.frame)]
            np.testing.assert_allclose(pose.rig.offsets_m, skel.offsets_m, atol=1e-12)  # the hello's skeleton
            _, want = forward_kinematics(skel, rot, root)
            err = float(np.linalg.norm(pose.world_positions() - want, axis=-1).max())
            assert err <= min(1e-3, bounds[aid] + 1e-9), (aid, pose.frame, err)
            worst, compared = max(worst, err), compared + 1
    assert compared >= 40 and worst > 0  # really compared, and quantized


def test_a_bad_token_gets_a_server_error(daemon):
    async def go():
        async with AvatarClient.connect(daemon.url, token="not-the-token") as c:
            walker = c.avatar_id("walker")
            with pytest.raises(ServerError) as waited:
                await c.set_context(walker, weapon_drawn=True, wait_s=5.0)
            with pytest.raises(ServerError) as calib:
                await c.calibrate(walker, timeout_s=5.0)
            await c.set_context(walker, casualty_nearby=True)  # not waited for: frames() raises it
            with pytest.raises(ServerError) as streamed:
                await take(c, 10_000)
            await take(c, 3)  # not fatal: the stream goes on
            return waited.value, calib.value, streamed.value

    for e in run(go()):
        assert e.code == ErrorCode.UNAUTHORIZED and e.code_name == "unauthorized" and not e.fatal
        assert e.message and "unauthorized" in str(e)


def test_control_messages_with_the_token(daemon):
    async def go():
        async with AvatarClient.connect(daemon.url, token=TOKEN) as c:
            walker, sitter = c.avatar_id("walker"), c.avatar_id("sitter")
            await c.set_context("walker", casualty_nearby=True, wait_s=0.3)  # accepted: no error comes
            with pytest.raises(ServerError) as e:  # the paper solver takes no context
                await c.set_context(sitter, weapon_drawn=True, wait_s=5.0)
            assert e.value.code == ErrorCode.NOT_AVAILABLE
            assert e.value.request in (None, MsgType.CONTEXT)
            old = c.avatars[walker]
            await c.calibrate(walker)
            f = (await take(c, 1, lambda f: walker in f.avatars and f.avatars[walker].info is not old))[0]
            return f.avatars[walker], c.avatars[walker]

    pose, info = run(go())
    assert pose.is_keyframe and pose.info is info
    skel = next(a.skeleton for a in daemon.srv.scene.avatars.values() if a.name == "walker")
    np.testing.assert_allclose(np.array(info.offsets_m), skel.offsets_m, atol=1e-12)
    assert daemon.srv.scene.by_name("walker").context["casualty_nearby"] is True


def test_watch_frames_json_prints_a_summary(daemon, capsys):
    code = main(["watch", daemon.url, "--frames", "20", "--json", "--timeout", str(TEST_TIMEOUT_S)])
    out = capsys.readouterr()
    assert code == 0, out.err
    s = json.loads(out.out)
    assert s["complete"] and s["clock"] == "shared" and s["protocol"] == 1
    assert s["decode_errors"] == 0 and s["resyncs"] == 0 and s["server_errors"] == 0
    assert s["messages"] >= 20 and s["bytes_per_message"] > 15
    assert {a["name"] for a in s["avatars"]} == {"walker", "sitter"}
    for a in s["avatars"]:
        assert a["frames"] >= 20 and a["keyframes"] >= 1
        assert 5 < a["rate_hz"] < 200
        for key in ("latency_ms", "pipeline_ms", "solve_ms"):
            assert 0 <= a[key]["p50"] <= a[key]["p99"] < 1000, (key, a[key])
        assert a["latency_ms"]["p50"] >= a["pipeline_ms"]["p50"] >= a["solve_ms"]["p50"]
        assert 30 < a["bytes_per_frame"] < 600
        assert a["posture"] in ("standing", "knee_bending", "knee_on_ground")
        assert isinstance(a["stale_sensors"], list)


def test_watch_prints_a_live_line_per_avatar_and_one_avatar_on_request(daemon, capsys):
    assert main(["watch", daemon.url, "--frames", "10"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line]
    assert {line.split()[0] for line in lines} == {"walker", "sitter"}
    assert all(" Hz " in line and "latency" in line and "B/frame" in line for line in lines)
    assert main(["watch", daemon.url, "--frames", "10", "--json", "--avatar", "sitter"]) == 0
    assert [a["name"] for a in json.loads(capsys.readouterr().out)["avatars"]] == ["sitter"]


def test_watch_errors_are_one_line_messages(daemon, capsys):
    assert main(["watch", daemon.url, "--frames", "1", "--avatar", "nobody"]) == 2
    assert "no avatar named 'nobody'" in capsys.readouterr().err
    assert main(["watch", "ws://127.0.0.1:1", "--frames", "1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("avatar-server: error: cannot watch ws://127.0.0.1:1") and err.count("\n") == 1


def test_watch_as_a_command(daemon):
    r = subprocess.run([sys.executable, "-m", "avatar_server.cli", "watch", daemon.url, "--frames", "5", "--json",
                        "--timeout", str(TEST_TIMEOUT_S)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert all(a["frames"] >= 5 for a in json.loads(r.stdout)["avatars"])


@pytest.mark.parametrize("first, why", [
    (msgpack.packb([0, {"protocol": 2, "server": "future", "t_s": 0.0, "quantization":
                        {"rot_bits": 14, "root_step_m": 1e-4}, "max_client_message": 65536, "avatars": []}]),
     "protocol 2"),
    ("hello", "text message"),
    (msgpack.packb([2, {"event": 1, "avatar": 0, "t_s": 0.0}]), "Event, not a hello"),
])
def test_the_client_closes_on_a_server_that_does_not_open_with_a_v1_hello(first, why):
    async def go():
        async def handler(ws):
            await ws.send(first)
            await ws.wait_closed()

        async with serve(handler, "127.0.0.1", 0) as fake:
            port = fake.sockets[0].getsockname()[1]
            with pytest.raises(ProtocolMismatch, match=why):
                await AvatarClient.open(f"ws://127.0.0.1:{port}", hello_timeout_s=5.0)

    run(go())
