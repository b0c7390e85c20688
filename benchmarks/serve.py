"""End-to-end benchmark of the daemon: latency, CPU and bytes per frame.

    python benchmarks/serve.py [--clients 1 10 100] [--avatars 8] [--rate 120] [--seconds 8] [--solver natural]
                               [--solve-on loop|thread] [--probe select|asyncio]

The daemon runs in this process on 127.0.0.1 (a free port); the clients run in a
separate process (multiprocessing), all on loopback. Scene: N avatars replaying the
bundled 120 Hz walk recording at different offsets, so they share a skeleton and are
solved in one batch per tick.

The clients (``--probe``): by default plain sockets in one selector loop, speaking the
protocol through websockets' sans-I/O client, each message timed when select() reports
its socket readable. ``asyncio`` uses websockets' asyncio client instead, as an
application would; one Python process reading 100 of those spends tens of microseconds
on each message, so the last client of a tick reads it milliseconds after it arrived,
and that time is the probe's, not the daemon's.

Reported per client count:
- end-to-end latency, sensor timestamp to client receipt (both on the host's
  monotonic clock, which is system-wide on Linux), p50 and p99 over every avatar
  section received;
- achieved tick rate, frames lost by clients, server CPU (process time) per avatar frame,
  and the solve+encode time per tick;
- bytes per avatar frame (keyframe, delta as sent) against two reference encodings of
  the same poses: a msgpack map of float lists, and a positional msgpack array with the
  rotations as int16 x 4 bytes (docs: ../shared/docs/skeleton-and-wire.md 6.2).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import multiprocessing as mp
import sys
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from avatar_server.daemon.config import (  # noqa: E402
    AvatarConfig,
    Config,
    LimitsConfig,
    ServerConfig,
    SourceConfig,
    TickConfig,
)
from avatar_server.daemon.server import running  # noqa: E402
from avatar_server.offline import bundled_recordings_dir  # noqa: E402
from avatar_server.wire import ClientDecoder, FrameMessage  # noqa: E402

WALK = bundled_recordings_dir() / "cmu_131_01_walk_kneel.avrec"


# --- clients (separate process) --------------------------------------------------------------


def _client_process(port: int, n: int, seconds: float, out: mp.Queue, probe: str = "select") -> None:
    """n clients for ``seconds``; puts {lat, bytes, msgs, lost} on ``out``."""
    run = _select_clients if probe == "select" else _asyncio_clients
    res = run(port, n, seconds)
    lat = np.concatenate([np.array(r[0]) for r in res]) if res else np.zeros(0)
    out.put({"lat": lat, "bytes": sum(r[1] for r in res), "msgs": sum(r[2] for r in res),
             "lost": sum(r[3] for r in res)})


class _Reader:
    """What one client counts of the frames it reads (receipt times are the caller's)."""

    def __init__(self, decode: bool) -> None:
        self.lat: list[float] = []
        self.nbytes = self.nmsg = self.lost = 0
        self.last_seq = None
        self.dec = ClientDecoder() if decode else None  # one client decodes fully; others read headers

    def message(self, data: bytes, now: float, count: bool = True) -> None:
        """One message received at ``now``; ``count=False`` decodes it without counting it."""
        m = msgpack.unpackb(data)
        if m[0] != 1 or not count:
            if self.dec is not None:
                self.dec.decode(data)
            return
        self.nmsg += 1
        self.nbytes += len(data)
        if self.last_seq is not None and m[1] != self.last_seq + 1:
            self.lost += m[1] - self.last_seq - 1
        self.last_seq = m[1]
        for sec in m[3]:
            self.lat.append(now - sec[3])  # section field 3: t_sensor_s
        if self.dec is not None:
            f = self.dec.decode(data)
            assert isinstance(f, FrameMessage) and not f.resync

    def result(self) -> tuple[list[float], int, int, int]:
        return self.lat, self.nbytes, self.nmsg, self.lost


SETTLE_S = 1.0
"""The select probe reads this long, uncounted, once all its clients are connected."""


def _select_clients(port: int, n: int, seconds: float) -> list[tuple]:
    """The light probe: plain sockets and websockets' sans-I/O client protocol in one
    selector loop. A message's receipt time is when select() reported its socket
    readable, so the latency is the server's and the kernel's, not the time this one
    process takes to read the other clients' copies of the same tick."""
    import selectors
    import socket

    from websockets.client import ClientProtocol
    from websockets.frames import Opcode
    from websockets.http11 import Response
    from websockets.uri import parse_uri

    sel = selectors.DefaultSelector()
    clients = []
    for i in range(n):
        proto = ClientProtocol(parse_uri(f"ws://127.0.0.1:{port}/"), max_size=None)
        proto.send_request(proto.connect())
        sock = socket.create_connection(("127.0.0.1", port), timeout=10.0)
        sock.sendall(b"".join(proto.data_to_send()))
        while True:  # the opening handshake, blocking
            data = sock.recv(65536)
            if not data:
                raise ConnectionError(f"client {i}: the server closed the connection during the handshake")
            proto.receive_data(data)
            events = proto.events_received()
            if any(isinstance(e, Response) for e in events):
                break
        if proto.handshake_exc is not None:
            raise proto.handshake_exc
        sock.setblocking(False)
        reader = _Reader(i == 0)
        for frame in events[1:]:  # the hello may come in the same read as the handshake's response
            if frame.opcode is Opcode.BINARY:
                reader.message(frame.data, 0.0, count=False)
        clients.append((sock, proto, reader))
        sel.register(sock, selectors.EVENT_READ, (sock, proto, reader))
    def read_for(seconds: float, count: bool) -> None:
        stop_at = time.monotonic() + seconds
        while (left := stop_at - time.monotonic()) > 0:
            ready = sel.select(left)
            now = time.monotonic()
            for key, _ in ready:
                sock, proto, reader = key.data
                data = sock.recv(1 << 20)
                if not data:
                    sel.unregister(sock)
                    continue
                proto.receive_data(data)
                for frame in proto.events_received():
                    if frame.opcode is Opcode.BINARY:
                        reader.message(frame.data, now, count)
                pending = proto.data_to_send()  # pongs to the server's pings
                if pending:
                    sock.sendall(b"".join(pending))

    # The first clients were not read while the others connected, one after another: read
    # what piled up meanwhile before counting.
    read_for(SETTLE_S, count=False)
    for _, _, reader in clients:
        reader.last_seq = None
    read_for(seconds, count=True)
    for sock, proto, _ in clients:
        proto.send_close()
        with contextlib.suppress(OSError):
            sock.setblocking(True)
            sock.sendall(b"".join(proto.data_to_send()))
        sock.close()
    return [r.result() for _, _, r in clients]


def _asyncio_clients(port: int, n: int, seconds: float) -> list[tuple]:
    """n clients of the websockets asyncio API in one event loop (what an application would
    write); on one core each message costs tens of microseconds, so with many clients the
    receipt times include reading the other clients' copies first."""
    from websockets.asyncio.client import connect

    async def one(i: int, stop_at: float) -> tuple[list[float], int, int, int]:
        reader = _Reader(i == 0)
        async with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
            while (left := stop_at - time.monotonic()) > 0:
                try:
                    data = await asyncio.wait_for(ws.recv(), left)
                except TimeoutError:
                    break
                reader.message(data, time.monotonic())
        return reader.result()

    async def main():
        start = time.monotonic()
        return await asyncio.gather(*(one(i, start + seconds) for i in range(n)))

    return asyncio.run(main())


# --- reference encodings ---------------------------------------------------------------------


def reference_sizes(quats: np.ndarray, roots: np.ndarray) -> tuple[float, float]:
    """Mean bytes per avatar frame: msgpack map of float lists; positional array + int16 x 4."""
    a, b = [], []
    for q, r in zip(quats, roots, strict=True):
        a.append(len(msgpack.packb({"t": 0.0, "root": r.tolist(), "rot": q.tolist()})))
        qi = np.round(np.clip(q, -1, 1) * 32767).astype("<i2")
        b.append(len(msgpack.packb([0, 0.0, np.round(r * 1e4).astype(int).tolist(), qi.tobytes()])))
    return float(np.mean(a)), float(np.mean(b))


# --- one run -----------------------------------------------------------------------------------


def make_config(n_avatars: int, rate_hz: float, solver: str, solve_on: str = "loop") -> Config:
    avatars = tuple(AvatarConfig(f"walker{i}", SourceConfig("recording", WALK, seek_s=i * 0.9), solver)
                    for i in range(n_avatars))
    return Config(server=ServerConfig(host="127.0.0.1", port=0), avatars=avatars,
                  tick=TickConfig(rate_hz=rate_hz, solve_on=solve_on), limits=LimitsConfig(max_clients=1000))


async def run_one(cfg: Config, n_clients: int, seconds: float, warmup_s: float = 1.5, probe: str = "select") -> dict:
    keys, deltas, quats, roots = [], [], [], []
    async with running(cfg) as srv:
        def observe(tick, solved):
            if len(quats) < 2000:
                for f, s in zip(tick.frames, solved, strict=True):
                    keys.append(len(f.section.key))
                    if f.section.delta is not None:
                        deltas.append(len(f.section.delta))
                    quats.append(s.pose.local_quat()[0])
                    roots.append(s.pose.root_pos_m[0])

        srv.loop.observers.append(observe)
        await asyncio.sleep(warmup_s)
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        proc = ctx.Process(target=_client_process, args=(srv.port, n_clients, seconds, q, probe))
        m0 = (srv.metrics.ticks, srv.metrics.frames_solved, srv.metrics.solve_s.total, srv.metrics.solve_s.n)
        cpu0, wall0 = time.process_time(), time.monotonic()
        proc.start()
        loop = asyncio.get_running_loop()
        res = await loop.run_in_executor(None, q.get, True, seconds + 60)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        await loop.run_in_executor(None, proc.join, 10)
        ticks = srv.metrics.ticks - m0[0]
        frames = srv.metrics.frames_solved - m0[1]
        solve_s = (srv.metrics.solve_s.total - m0[2]) / max(srv.metrics.solve_s.n - m0[3], 1)
        drops = sum(c.stats.drops for c in srv.broadcaster.clients.values())
    lat = res["lat"]
    ref_map, ref_i16 = reference_sizes(np.array(quats), np.array(roots))
    return {
        "clients": n_clients, "p50_ms": 1e3 * float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "p99_ms": 1e3 * float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "tick_hz": ticks / wall, "cpu_ms_per_avatar_frame": 1e3 * cpu / max(frames, 1),
        "solve_ms_per_tick": 1e3 * solve_s, "lost": res["lost"], "drops": drops,
        "key_b": float(np.mean(keys)), "delta_b": float(np.mean(deltas)) if deltas else float("nan"),
        "sent_b_per_avatar": res["bytes"] / max(res["msgs"], 1) / len(cfg.avatars),
        "ref_map_b": ref_map, "ref_i16_b": ref_i16,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, nargs="+", default=[1, 10, 100])
    p.add_argument("--avatars", type=int, default=8)
    p.add_argument("--rate", type=float, default=120.0, help="tick rate asked for (Hz)")
    p.add_argument("--seconds", type=float, default=8.0, help="measured seconds per client count")
    p.add_argument("--solver", default="natural")
    p.add_argument("--solve-on", default="loop", choices=("thread", "loop"), help="[tick] solve_on")
    p.add_argument("--probe", default="select", choices=("select", "asyncio"),
                   help="clients: plain sockets in a selector loop (default), or websockets' asyncio client")
    args = p.parse_args(argv)
    if max(args.clients) > 500 or args.seconds > 60:
        p.error("bounded: at most 500 clients and 60 s per run")
    cfg = make_config(args.avatars, args.rate, args.solver, args.solve_on)
    cfg = replace(cfg, server=replace(cfg.server, log_level="warning"))
    print(f"{args.avatars} avatars ({args.solver}, one batch, solved on the {args.solve_on}), "
          f"tick rate asked {args.rate:g} Hz, "
          f"{args.seconds:g} s per run, clients ({args.probe} probe) in a separate process, loopback\n")
    print(f"{'clients':>7} {'p50 ms':>8} {'p99 ms':>8} {'ticks/s':>8} {'lost':>6} {'drops':>6} "
          f"{'cpu ms/avatar-frame':>20} {'solve ms/tick':>14}")
    rows = []
    for n in args.clients:
        r = asyncio.run(run_one(cfg, n, args.seconds, probe=args.probe))
        rows.append(r)
        print(f"{r['clients']:>7} {r['p50_ms']:8.1f} {r['p99_ms']:8.1f} {r['tick_hz']:8.1f} {r['lost']:>6} "
              f"{r['drops']:>6} {r['cpu_ms_per_avatar_frame']:20.2f} {r['solve_ms_per_tick']:14.1f}")
    r = rows[-1]
    print(f"\nbytes per avatar frame: keyframe {r['key_b']:.0f}, delta {r['delta_b']:.0f}, "
          f"as sent (mean) {r['sent_b_per_avatar']:.0f}; "
          f"references: msgpack map of floats {r['ref_map_b']:.0f}, positional int16x4 {r['ref_i16_b']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
