"""The daemon in-process on port 0, with real websocket clients on loopback.

Fan-out (50 clients get every frame and decode the server's pose; a stalled client
loses frames, the others none, and its buffers stay bounded), client errors, HTTP
routes, subscriptions and rates, control messages, reload and graceful stop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from avatar_server.daemon.config import (
    AuthConfig,
    AvatarConfig,
    Config,
    LimitsConfig,
    ServerConfig,
    SourceConfig,
    TickConfig,
)
from avatar_server.daemon.server import running
from avatar_server.offline import bundled_recordings_dir
from avatar_server.skeleton import forward_kinematics
from avatar_server.wire import (
    Calibrate,
    ClientDecoder,
    Context,
    Error,
    ErrorCode,
    Event,
    EventKind,
    FrameMessage,
    Hello,
    SetRate,
    Subscribe,
    encode_client_message,
)

REC = bundled_recordings_dir()
WALK = REC / "cmu_131_01_walk_kneel.avrec"
SIT = REC / "cmu_75_17_sit.avrec"
TOKEN = "test-token-0123"


def make_config(**limits) -> Config:
    return Config(
        server=ServerConfig(port=0, shutdown_timeout_s=2.0),
        avatars=(AvatarConfig("walker", SourceConfig("recording", WALK), "paper"),
                 AvatarConfig("sitter", SourceConfig("recording", SIT), "paper")),
        tick=TickConfig(rate_hz=60.0),
        limits=LimitsConfig(**{"ping_interval_s": 30.0, "ping_timeout_s": 30.0, **limits}),
        auth=AuthConfig(token=TOKEN),
    )


def url(srv) -> str:
    return f"ws://127.0.0.1:{srv.port}"


async def recv_until(ws, dec: ClientDecoder, cond, timeout: float = 5.0):
    """Decode messages until cond(message) holds; that message."""
    deadline = time.monotonic() + timeout
    while True:
        m = dec.decode(await asyncio.wait_for(ws.recv(), deadline - time.monotonic()))
        if cond(m):
            return m


def stalled_client(port: int) -> socket.socket:
    """A websocket client that completes the handshake and then never reads (tiny receive buffer)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    s.connect(("127.0.0.1", port))
    s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    s.setblocking(False)
    return s


def test_fifty_clients_get_every_frame_and_a_stalled_one_does_not_slow_them():
    n_clients, stream_s = 50, 3.0
    cfg = make_config(write_limit_bytes=4096, send_buffer_bytes=4096)
    server_poses: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    async def main():
        async with running(cfg) as srv:
            skeletons = {a.id: a.skeleton for a in srv.scene.avatars.values()}

            def observe(tick, solved):
                for f, s in zip(tick.frames, solved, strict=True):
                    server_poses[(f.avatar_id, f.section.frame)] = (s.pose.local_rot[0], s.pose.root_pos_m[0])

            srv.loop.observers.append(observe)
            stop = asyncio.Event()
            received: list[list[bytes]] = [[] for _ in range(n_clients)]

            async def client(i: int):
                async with connect(url(srv), compression=None, close_timeout=1.0) as ws:
                    while not stop.is_set():
                        with contextlib.suppress(asyncio.TimeoutError):
                            received[i].append(await asyncio.wait_for(ws.recv(), 0.2))

            tasks = [asyncio.create_task(client(i)) for i in range(n_clients)]
            stalled = stalled_client(srv.port)
            await asyncio.sleep(stream_s)
            clients = list(srv.broadcaster.clients.values())
            # the counts now: frames offered while the clients close count as drops too
            drops = {c.id: c.stats.drops for c in clients}
            conns = dict(srv._connections)
            stop.set()
            await asyncio.gather(*tasks)
            by_drops = sorted(clients, key=lambda c: drops[c.id])
            worst = by_drops[-1]
            stalled_conn = conns[worst.id]
            buffered = stalled_conn.transport.get_write_buffer_size()
            stalled.close()
            encoders = {aid: enc.error_bound_m for aid, enc in srv.loop.encoders.items()}
            return skeletons, [drops[c.id] for c in by_drops], worst, buffered, encoders, received

    skeletons, by_drops, worst, buffered, bounds, received = asyncio.run(main())

    # the stalled client lost frames, its send buffer and slot stayed bounded; nobody else lost any
    assert by_drops[-1] > 0
    assert len(worst.slot) <= 2
    assert buffered <= 4096 + 4096, buffered  # write limit plus at most one message
    assert by_drops[:-1] == [0] * n_clients

    worst_err = 0.0
    for msgs in received:
        dec = ClientDecoder()
        assert isinstance(dec.decode(msgs[0]), Hello)
        decoded = [dec.decode(m) for m in msgs[1:]]
        # a looping replay starting over tells every client (replay_state); all else are frames
        frames = [m for m in decoded if not (isinstance(m, Event) and m.kind == EventKind.REPLAY_STATE)]
        assert all(isinstance(f, FrameMessage) and not f.resync for f in frames)
        seqs = [f.seq for f in frames]
        assert len(seqs) > 20
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a fast client missed or reordered a frame"
        assert frames[0].avatars[0].is_keyframe and not frames[-1].avatars[0].is_keyframe
        for aid in skeletons:
            nums = [a.frame for f in frames for a in f.avatars if a.avatar_id == aid]
            assert nums == list(range(nums[0], nums[0] + len(nums)))
        # decoded pose == the server's pose, within the encoder's stated bound
        states = [a for f in frames for a in f.avatars][:: max(1, len(frames) // 10)]
        for st in states:
            rot, root = server_poses[(st.avatar_id, st.frame)]
            skel = skeletons[st.avatar_id]
            _, want = forward_kinematics(skel, rot, root)
            _, got = forward_kinematics(skel, st.local_quat, st.root_pos_m)
            err = float(np.linalg.norm(got - want, axis=-1).max())
            worst_err = max(worst_err, err)
            assert err <= bounds[st.avatar_id] + 1e-9
    assert worst_err > 0  # it was really compared


def test_bad_messages_get_error_replies_and_the_daemon_keeps_serving():
    cfg = make_config(max_message_bytes=512)

    async def main():
        async with running(cfg) as srv:
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                hello = await recv_until(ws, dec, lambda m: isinstance(m, Hello))
                walker = next(a.avatar_id for a in hello.avatars if a.name == "walker")
                is_error = lambda m: isinstance(m, Error)  # noqa: E731
                cases = [
                    (b"\xc1garbage", ErrorCode.MALFORMED),
                    ("a text message", ErrorCode.MALFORMED),
                    (b"\x92\x7f\x80", ErrorCode.UNKNOWN_TYPE),
                    (b"\x00" * 600, ErrorCode.TOO_LARGE),
                    (encode_client_message(Context("wrong-token", walker, weapon_drawn=True)), ErrorCode.UNAUTHORIZED),
                    (encode_client_message(Calibrate("", walker)), ErrorCode.UNAUTHORIZED),
                    (encode_client_message(Subscribe((99,))), ErrorCode.UNKNOWN_AVATAR),
                    (encode_client_message(SetRate(10_000.0)), ErrorCode.BAD_FIELD),
                ]
                for data, code in cases:
                    await ws.send(data)
                    err = await recv_until(ws, dec, is_error)
                    assert err.code == code, (data[:20], err)
                    assert not err.fatal
                # still streaming to this client
                await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage) and m.avatars)
                assert srv.metrics.malformed_messages == len(cases)
                # a fatal error (another protocol version) closes with 1008 after the error reply
                async with connect(url(srv), compression=None) as other:
                    await other.send(encode_client_message(Subscribe(protocol=2)))
                    dec_o = ClientDecoder()
                    err = await recv_until(other, dec_o, lambda m: isinstance(m, Error))
                    assert err.code == ErrorCode.UNSUPPORTED_VERSION and err.fatal
                    with pytest.raises(ConnectionClosed):
                        await recv_until(other, dec_o, lambda m: False)
                    assert other.close_code == 1008
                # a message over websockets' own hard cap closes that connection with 1009 ...
                await ws.send(b"\x00" * (512 * 16 + 1))
                with pytest.raises(ConnectionClosed) as e:
                    while True:
                        await ws.recv()
                assert e.value.rcvd.code == 1009
            # ... and the daemon keeps serving everyone else
            async with connect(url(srv), compression=None) as ws2:
                dec2 = ClientDecoder()
                await recv_until(ws2, dec2, lambda m: isinstance(m, FrameMessage))
            assert srv.health()["ok"]

    asyncio.run(main())


async def http_get(port: int, path: str) -> tuple[int, dict, str]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
    await writer.drain()
    data = await reader.read()
    writer.close()
    head, _, body = data.decode().partition("\r\n\r\n")
    lines = head.split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), headers, body


def test_healthz_and_metrics_on_the_websocket_port():
    async def main():
        async with running(make_config()) as srv:
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                for _ in range(5):
                    await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage))
                status, headers, body = await http_get(srv.port, "/healthz")
                assert status == 200 and headers["Content-Type"] == "application/json"
                assert '"ok": true' in body and '"walker"' in body
                status, headers, body = await http_get(srv.port, "/metrics")
                assert status == 200 and headers["Content-Type"].startswith("text/plain; version=0.0.4")
                for name in ("avatar_server_clients 1", "avatar_server_frames_solved_total",
                             "avatar_server_frames_sent_total", "avatar_server_client_drops_total{client=",
                             "avatar_server_solve_seconds_bucket", "avatar_server_latency_seconds_count"):
                    assert name in body, name

    asyncio.run(main())


def test_a_failing_tick_is_counted_logged_once_and_the_daemon_recovers(caplog):
    async def main():
        async with running(make_config()) as srv:
            real = srv.loop.codec.encode
            broken = True

            def encode(solved, t):
                if broken:
                    raise RuntimeError("an encoder bug")
                return real(solved, t)

            srv.loop.codec.encode = encode
            t0 = time.monotonic()
            while srv.metrics.ticks_failed < 20:
                assert time.monotonic() - t0 < 10.0, srv.metrics.ticks_failed
                await asyncio.sleep(0.02)
            assert not srv.health()["ok"] and srv.health()["ticks_failed"] >= 20
            status, _, body = await http_get(srv.port, "/metrics")
            assert status == 200 and "avatar_server_ticks_failed_total" in body
            status, _, _ = await http_get(srv.port, "/healthz")
            assert status == 503
            ticks = srv.metrics.ticks
            broken = False
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                for _ in range(3):
                    await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage))
            assert srv.metrics.ticks > ticks and srv.health()["ok"] and srv.loop.failing == 0

    caplog.set_level(logging.INFO, logger="avatar_server.daemon.loop")
    asyncio.run(main())
    failed = [r for r in caplog.records if r.getMessage() == "solve tick failed"]
    assert len(failed) == 1 and failed[0].exc_info is not None  # one traceback, not one per tick
    assert any(r.getMessage() == "solve ticks succeed again" for r in caplog.records)


def test_solving_on_a_worker_thread_serves_the_same_stream():
    """[tick] solve_on = "thread" (the default is "loop"): the solve runs on a worker thread
    and clients get every avatar's frames in order."""
    async def main():
        cfg = make_config()
        cfg = replace(cfg, tick=replace(cfg.tick, solve_on="thread"))
        async with running(cfg) as srv:
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                seqs, frames = [], {}
                for _ in range(10):
                    m = await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage))
                    seqs.append(m.seq)
                    for a in m.avatars:
                        frames.setdefault(a.avatar_id, []).append(a.frame)
                assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
                assert set(frames) == {0, 1}
                assert all(f == sorted(f) and len(set(f)) == len(f) for f in frames.values())
                assert srv.loop.cfg.solve_on == "thread"

    asyncio.run(main())


def test_subscribe_to_some_avatars_at_a_lower_rate():
    async def main():
        async with running(make_config()) as srv:
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                hello = await recv_until(ws, dec, lambda m: isinstance(m, Hello))
                sitter = next(a.avatar_id for a in hello.avatars if a.name == "sitter")
                await ws.send(encode_client_message(Subscribe((sitter,), rate_hz=10.0)))
                client = next(iter(srv.broadcaster.clients.values()))
                t0 = time.monotonic()
                while client.subscription != {sitter}:
                    assert time.monotonic() - t0 < 5.0, "the server never applied the subscription"
                    await asyncio.sleep(0.01)
                # frames of ticks up to now may still be queued for us (or in our socket)
                applied_at = srv.loop.seq
                t0, got = time.monotonic(), []
                while time.monotonic() - t0 < 1.5:
                    m = dec.decode(await ws.recv())
                    if isinstance(m, FrameMessage) and m.seq > applied_at:
                        got.append(m)
                assert {a.avatar_id for f in got for a in f.avatars} == {sitter}
                sent = [f.t_send_s for f in got[3:]]  # paced from here on
                rate = (len(sent) - 1) / (sent[-1] - sent[0])
                assert 8.0 <= rate <= 11.0, rate
                assert client.stats.rate_skips > 0 and client.stats.drops == 0
                await ws.send(encode_client_message(SetRate(None)))  # back to every tick
                await asyncio.sleep(0.2)
                assert client.rate_hz is None

    asyncio.run(main())


def test_control_messages_with_the_token_context_and_calibrate():
    async def main():
        cfg = make_config()
        cfg = replace(cfg, avatars=(replace(cfg.avatars[0], solver="natural"), cfg.avatars[1]))
        async with running(cfg) as srv:
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                hello = await recv_until(ws, dec, lambda m: isinstance(m, Hello))
                ids = {a.name: a.avatar_id for a in hello.avatars}
                await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage) and len(m.avatars) == 2)
                await ws.send(encode_client_message(Context(TOKEN, ids["walker"], casualty_nearby=True)))
                await ws.send(encode_client_message(Context(TOKEN, ids["sitter"], weapon_drawn=True)))
                err = await recv_until(ws, dec, lambda m: isinstance(m, Error))
                assert err.code == ErrorCode.NOT_AVAILABLE and "takes no context" in err.message
                assert srv.scene.by_name("walker").context["casualty_nearby"] is True
                await ws.send(encode_client_message(Calibrate(TOKEN, ids["walker"])))
                ev = await recv_until(ws, dec, lambda m: isinstance(m, Event))
                assert ev.kind == EventKind.CALIBRATION_CHANGED and ev.avatar_id == ids["walker"]
                ev = await recv_until(ws, dec, lambda m: isinstance(m, Event))
                assert ev.kind == EventKind.SKELETON_CHANGED and ev.avatar_id == ids["walker"]
                f = await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage)
                                     and any(a.avatar_id == ids["walker"] for a in m.avatars))
                assert not f.resync
                assert next(a for a in f.avatars if a.avatar_id == ids["walker"]).is_keyframe

    asyncio.run(main())


def test_reload_changes_avatars_without_dropping_clients(tmp_path: Path):
    path = tmp_path / "s.toml"
    text = """
[server]
port = 0
[tick]
rate_hz = 60
[[avatar]]
name = "walker"
solver = "paper"
[avatar.source]
recording = "{walk}"
[[avatar]]
name = "{second}"
solver = "paper"
[avatar.source]
recording = "{sit}"
"""
    path.write_text(text.format(walk=WALK, sit=SIT, second="sitter"))
    from avatar_server.daemon.config import load_config

    async def main():
        async with running(load_config(path)) as srv:
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                hello = await recv_until(ws, dec, lambda m: isinstance(m, Hello))
                old = {a.name: a.avatar_id for a in hello.avatars}
                await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage))
                walker_task = srv._sources[old["walker"]]
                path.write_text(text.format(walk=WALK, sit=SIT, second="sitter2"))
                await srv.reload()
                # everything up to the new avatar's first frame, in the order it came
                seen = []
                while not (seen and isinstance(seen[-1], FrameMessage)
                           and any(a.avatar_id not in old.values() for a in seen[-1].avatars)):
                    seen.append(dec.decode(await asyncio.wait_for(ws.recv(), 10)))
                events = [(i, m) for i, m in enumerate(seen) if isinstance(m, Event)
                          and m.kind in (EventKind.AVATAR_LEFT, EventKind.AVATAR_JOINED)]
                (i_left, left), (i_joined, joined) = events
                assert (left.kind, left.avatar_id) == (EventKind.AVATAR_LEFT, old["sitter"])
                assert joined.kind == EventKind.AVATAR_JOINED and joined.info.name == "sitter2"
                frames = [(i, m) for i, m in enumerate(seen) if isinstance(m, FrameMessage)]
                # no frame of the removed avatar after it left; none of the new one before it joined,
                # and the new one's first section is a keyframe
                assert all(old["sitter"] not in {a.avatar_id for a in m.avatars} for i, m in frames if i > i_left)
                assert i_joined < len(seen) - 1
                f = seen[-1]
                new = next(a for a in f.avatars if a.avatar_id == joined.avatar_id)
                assert not f.resync and new.is_keyframe
                assert srv._sources[old["walker"]] is walker_task  # untouched avatars keep running
                # a broken file is logged and the running scene kept
                path.write_text("[[avatar]]\nname = 3\n")
                await srv.reload()
                assert sorted(a.name for a in srv.scene.avatars.values()) == ["sitter2", "walker"]
                assert srv.metrics.reloads == 1

    asyncio.run(main())


def test_graceful_stop_tells_clients_and_closes_with_going_away():
    async def main():
        async with running(make_config()) as srv:
            ws = await connect(url(srv), compression=None)
            dec = ClientDecoder()
            await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage))
            t0 = time.monotonic()
            await srv.stop()
            assert time.monotonic() - t0 < srv.config.server.shutdown_timeout_s + 1
            msgs = []
            with contextlib.suppress(ConnectionClosed):
                while True:
                    msgs.append(dec.decode(await ws.recv()))
            errors = [m for m in msgs if isinstance(m, Error)]
            assert errors and errors[-1].code == ErrorCode.NOT_AVAILABLE and errors[-1].fatal
            assert ws.close_code == 1001

    asyncio.run(main())


def test_a_client_that_reads_nothing_is_cut_off_by_events_and_the_others_get_every_event_in_order():
    from avatar_server.daemon.broadcast import MAX_QUEUED_EVENTS

    cfg = make_config(write_limit_bytes=4096, send_buffer_bytes=4096)
    n_events = MAX_QUEUED_EVENTS + 60

    async def main():
        async with running(cfg) as srv:
            async with connect(url(srv), compression=None, close_timeout=1.0) as ws:
                dec = ClientDecoder()
                hello = await recv_until(ws, dec, lambda m: isinstance(m, Hello))
                stalled = stalled_client(srv.port)
                try:
                    # its socket fills with frames until they wait in user space
                    deadline = time.monotonic() + 10
                    while True:
                        conns = {c.id: srv._connections[c.id] for c in srv.broadcaster.clients.values()}
                        stuck = [cid for cid, conn in conns.items() if conn.transport.get_write_buffer_size() > 0]
                        if stuck or time.monotonic() > deadline:
                            break
                        await asyncio.sleep(0.05)
                    assert stuck, "the stalled client's socket never filled"
                    aid = hello.avatars[0].avatar_id
                    for _ in range(n_events):
                        srv._replay_event(aid)
                        await asyncio.sleep(0)
                    got = 0
                    while got < n_events:
                        m = dec.decode(await asyncio.wait_for(ws.recv(), 5))
                        if isinstance(m, Event) and m.kind == EventKind.REPLAY_STATE:
                            got += 1
                    await asyncio.sleep(0.3)
                    # the reader got all of them; the stalled client was cut off, not buffered for
                    assert stuck[0] not in srv.broadcaster.clients and stuck[0] not in srv._connections
                    assert len(srv.broadcaster.clients) == 1
                    f = await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage))
                    assert not f.resync
                finally:
                    stalled.close()

    asyncio.run(main())
