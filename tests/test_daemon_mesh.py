"""GET /avatars/<id>/body.glb through a real daemon on loopback: each avatar's own
skeleton, cached per skeleton, rebuilt after a calibration, 404 for unknown avatars."""

from __future__ import annotations

import asyncio
import json

import numpy as np
from test_daemon_server import TOKEN, make_config, recv_until, url
from test_mesh import gltf_json, node_graph
from websockets.asyncio.client import connect

from avatar_server.daemon.server import running
from avatar_server.wire import Calibrate, ClientDecoder, Event, EventKind, FrameMessage, Hello, encode_client_message


async def http_get_bytes(port: int, path: str, headers: str = "") -> tuple[int, dict, bytes]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}\r\n".encode())
    await writer.drain()
    data = await reader.read()
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    return int(lines[0].split()[1]), dict(line.split(": ", 1) for line in lines[1:]), body


def assert_glb_is_skeleton(body: bytes, skeleton, joint_names: list[str]) -> None:
    names, _, trans = node_graph(gltf_json(body))
    assert sorted(names) == sorted(joint_names)
    order = [names.index(n) for n in skeleton.names]
    assert np.abs(trans[order] - skeleton.offsets_m).max() < 1e-6


def test_body_glb_per_avatar_cached_rebuilt_after_calibration_and_404():
    async def main():
        async with running(make_config()) as srv:
            async with connect(url(srv), compression=None) as ws:
                dec = ClientDecoder()
                hello = await recv_until(ws, dec, lambda m: isinstance(m, Hello))
                ids = {a.name: a.avatar_id for a in hello.avatars}
                joints = {a.avatar_id: list(a.joints) for a in hello.avatars}
                etags = {}
                for name, aid in ids.items():
                    status, headers, body = await http_get_bytes(srv.port, f"/avatars/{aid}/body.glb")
                    assert status == 200 and headers["Content-Type"] == "model/gltf-binary"
                    assert int(headers["Content-Length"]) == len(body)
                    assert_glb_is_skeleton(body, srv.scene.avatars[aid].skeleton, joints[aid])
                    etags[name] = headers["ETag"]
                assert etags["walker"] != etags["sitter"]  # each avatar has its own body
                assert srv.body_meshes.builds == 2
                walker = ids["walker"]
                status, _, again = await http_get_bytes(srv.port, f"/avatars/{walker}/body.glb")
                assert status == 200 and srv.body_meshes.builds == 2  # cached
                status, headers, empty = await http_get_bytes(
                    srv.port, f"/avatars/{walker}/body.glb", f"If-None-Match: {etags['walker']}\r\n")
                assert status == 304 and empty == b""
                for bad in ("/avatars/99/body.glb", "/avatars/x/body.glb", "/avatars/-1/body.glb"):
                    status, headers, body = await http_get_bytes(srv.port, bad)
                    assert status == 404 and headers["Content-Type"] == "application/json", bad
                    assert "no avatar" in json.loads(body)["error"]
                # a calibration changes the skeleton: the next request gets the new body
                await recv_until(ws, dec, lambda m: isinstance(m, FrameMessage) and len(m.avatars) == 2)
                before = srv.scene.avatars[walker].skeleton
                await ws.send(encode_client_message(Calibrate(TOKEN, walker)))
                ev = await recv_until(ws, dec, lambda m: isinstance(m, Event) and m.kind == EventKind.SKELETON_CHANGED)
                after = srv.scene.avatars[walker].skeleton
                assert after is not before and np.abs(after.offsets_m - before.offsets_m).max() > 1e-4
                status, headers, body = await http_get_bytes(srv.port, f"/avatars/{walker}/body.glb")
                assert status == 200 and headers["ETag"] != etags["walker"]
                assert_glb_is_skeleton(body, after, list(ev.info.joints))
                assert srv.body_meshes.builds == 3
            assert srv.health()["ok"]

    asyncio.run(main())


def test_a_mesh_request_in_flight_when_the_daemon_stops_is_ended_not_left_hanging(monkeypatch):
    """A browser whose body.glb request is still being built when the daemon stops must see
    the connection end (and retry against the next daemon), not wait on it forever."""
    import threading

    from avatar_server.daemon import bodymesh

    release = threading.Event()
    real_build = bodymesh._build

    def slow_build(skeleton):
        release.wait(10.0)
        return real_build(skeleton)

    monkeypatch.setattr(bodymesh, "_build", slow_build)

    async def main():
        cfg = make_config()
        async with running(cfg) as srv:
            reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
            writer.write(b"GET /avatars/0/body.glb HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            await writer.drain()
            for _ in range(200):  # until the build started
                if srv.body_meshes.builds:
                    break
                await asyncio.sleep(0.01)
            assert srv.body_meshes.builds == 1
            stop = asyncio.ensure_future(srv.stop())
            t0 = asyncio.get_running_loop().time()
            try:
                got = await asyncio.wait_for(reader.read(), cfg.server.shutdown_timeout_s + 2.0)
            except ConnectionResetError:
                got = b""
            waited = asyncio.get_running_loop().time() - t0
            await stop
            writer.close()
            release.set()
        return got, waited

    got, waited = asyncio.run(main())
    assert got == b"" or not got.startswith(b"HTTP/1.1 200"), got[:80]
    assert waited < make_config().server.shutdown_timeout_s + 1.0, waited
