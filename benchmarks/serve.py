"""End-to-end benchmark of the daemon: latency, CPU and bytes per frame.

    python benchmarks/serve.py [--clients 1 10 100] [--avatars 8] [--rate 120] [--seconds 8] [--solver natural]

The daemon runs in this process on 127.0.0.1 (a free port); the clients run in a
separate process (multiprocessing), all on loopback. Scene: N avatars replaying the
bundled 120 Hz walk recording at different offsets, so they share a skeleton and are
solved in one batch per tick.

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

WALK = bundled_recordings_dir() / "cmu_131_01_walk_kneel.avrec"


# --- clients (separate process) --------------------------------------------------------------


def _client_process(port: int, n: int, seconds: float, out: mp.Queue) -> None:
    from websockets.asyncio.client import connect

    from avatar_server.wire import ClientDecoder, FrameMessage

    async def one(i: int, stop_at: float) -> tuple[list[float], int, int, int]:
        lat, nbytes, nmsg, lost = [], 0, 0, 0
        dec = ClientDecoder() if i == 0 else None  # decode fully on one client; others read headers
        last_seq = None
        async with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
            while (left := stop_at - time.monotonic()) > 0:
                try:
                    data = await asyncio.wait_for(ws.recv(), left)
                except TimeoutError:
                    break
                now = time.monotonic()
                m = msgpack.unpackb(data)
                if m[0] != 1:
                    if dec is not None:
                        dec.decode(data)
                    continue
                nmsg += 1
                nbytes += len(data)
                if last_seq is not None and m[1] != last_seq + 1:
                    lost += m[1] - last_seq - 1
                last_seq = m[1]
                for sec in m[3]:
                    lat.append(now - sec[3])  # section field 3: t_sensor_s
                if dec is not None:
                    f = dec.decode(data)
                    assert isinstance(f, FrameMessage) and not f.resync
        return lat, nbytes, nmsg, lost

    async def main():
        start = time.monotonic()
        res = await asyncio.gather(*(one(i, start + seconds) for i in range(n)))
        lat = np.concatenate([np.array(r[0]) for r in res]) if res else np.zeros(0)
        out.put({"lat": lat, "bytes": sum(r[1] for r in res), "msgs": sum(r[2] for r in res),
                 "lost": sum(r[3] for r in res)})

    asyncio.run(main())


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


async def run_one(cfg: Config, n_clients: int, seconds: float, warmup_s: float = 1.5) -> dict:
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
        proc = ctx.Process(target=_client_process, args=(srv.port, n_clients, seconds, q))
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
    args = p.parse_args(argv)
    if max(args.clients) > 500 or args.seconds > 60:
        p.error("bounded: at most 500 clients and 60 s per run")
    cfg = make_config(args.avatars, args.rate, args.solver, args.solve_on)
    cfg = replace(cfg, server=replace(cfg.server, log_level="warning"))
    print(f"{args.avatars} avatars ({args.solver}, one batch, solved on the {args.solve_on}), "
          f"tick rate asked {args.rate:g} Hz, "
          f"{args.seconds:g} s per run, clients in a separate process, loopback\n")
    print(f"{'clients':>7} {'p50 ms':>8} {'p99 ms':>8} {'ticks/s':>8} {'lost':>6} {'drops':>6} "
          f"{'cpu ms/avatar-frame':>20} {'solve ms/tick':>14}")
    rows = []
    for n in args.clients:
        r = asyncio.run(run_one(cfg, n, args.seconds))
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
