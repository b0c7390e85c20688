"""Parse throughput of each tracker parser, one core, against the device's full record rate;
and the latency from a record's last byte to the solved frame handed to the broadcaster.

    python benchmarks/trackers.py [--records 20000] [--chunk 64] [--latency-s 10] [--solver paper]

Streams of valid records (four sensors, changing poses) are built with the protocol
encoders, then fed to a fresh parser in ``--chunk``-byte reads (a typical serial read);
the Hydra parser gets one 52-byte report per call, as HID delivers them. Printed: records
parsed per second per core, the device's full record rate (all sensors together), and the
ratio (how many such devices one core could parse).

Latency (``--latency-s``, 0 to skip): a FASTRAK emulator on a pty streams a recording
into the daemon (serial transport -> parser -> device source -> scene -> solve loop, tick
policy "input" at up to 1000 Hz). Per solved frame: *total* = handed to the broadcaster
minus the moment the emulator's write of the frame's newest record returned (its last
byte was in the pty); *transport* = until that record's samples reached the avatar's sink
(reader thread, hop to the loop, parse, filter); *queue* = sink to the tick's solve start
(the loop waking up, or a solve still running: ticks are skipped, never queued);
*solve+encode* = the worker thread's solve and encode; *publish* = back on the loop and
handed to the broadcaster; *added* = total minus solve+encode minus queue: what the
device path itself adds (transport + publish).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from avatar_server.devices import fastrak, flock, hydra, liberty  # noqa: E402


def _poses(n: int):
    for k in range(n):
        a = 0.001 * k
        yield 1 + k % 4, (10 * math.cos(a), 5 * math.sin(a), 20.0), (math.cos(a), 0.0, math.sin(a), 0.0)


def _fastrak(n: int, binary: bool):
    cfg = fastrak.FastrakConfig(binary=binary)
    data = b"".join(fastrak.encode_record(s, cfg.items, p, q, binary=binary) for s, p, q in _poses(n))
    return lambda: fastrak.FastrakParser(cfg), data, fastrak.SYSTEM_RATE_HZ


def _flock(n: int):
    cfg = flock.FlockConfig()
    data = b"".join(flock.encode_record(cfg, p, q, address=s) for s, p, q in _poses(n))
    return lambda: flock.FlockParser(cfg), data, flock.STREAM_RATE_HZ * len(cfg.receivers)


def _liberty(n: int):
    cfg = liberty.LibertyConfig()
    data = b"".join(liberty.encode_record(s, cfg.items, p, q, timestamp_ms=k, frame=k // 4)
                    for k, (s, p, q) in enumerate(_poses(n)))
    return lambda: liberty.LibertyParser(cfg), data, cfg.rate_hz * len(cfg.stations)


def bench_stream(make, data: bytes, chunk: int) -> float:
    parser = make()
    chunks = [data[k:k + chunk] for k in range(0, len(data), chunk)]
    t0 = time.perf_counter()
    for i, c in enumerate(chunks):
        parser.feed(c, float(i))
    dt = time.perf_counter() - t0
    assert parser.bad_records == 0 and parser.dropped_bytes == 0, parser.counters
    return parser.records / dt


def bench_hydra(n: int) -> float:
    reports = [hydra.encode_report(k, [dict(position_mm=(int(p[0]), int(p[1]), 100), quat=q)] * 2)
               for k, (_, p, q) in enumerate(_poses(n))]
    parser = hydra.HydraParser()
    t0 = time.perf_counter()
    for i, r in enumerate(reports):
        parser.feed(r, float(i))
    return parser.records / (time.perf_counter() - t0)


def bench_latency(seconds: float, solver: str) -> dict[str, np.ndarray]:
    import asyncio

    from avatar_server.daemon.config import config_from_dict
    from avatar_server.daemon.server import running
    from avatar_server.devices.common import transmitter_frame
    from avatar_server.devices.emulators import FastrakEmulator, RecordingSource
    from avatar_server.recording.format import read_recording

    rec_path = Path(__file__).resolve().parent.parent / "recordings" / "cmu_75_17_sit.avrec"
    origin = (0.0, 2.2, 0.0)

    class Emu(FastrakEmulator):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.written: list[float] = []

        def _send_record(self, *args) -> None:
            super()._send_record(*args)
            self.written.append(time.monotonic())

    emu = Emu(RecordingSource(read_recording(rec_path)), transmitter_frame(origin_m=origin)).start()
    cfg = config_from_dict({
        "server": {"port": 0, "shutdown_timeout_s": 1.0}, "tick": {"rate_hz": 1000.0, "policy": "input"},
        "avatar": [{"name": "bench", "solver": solver, "source": {"calibration": str(rec_path), "devices": [{
            "kind": "fastrak", "port": emu.port, "origin_m": list(origin), "startup_time_scale": 0.05,
            "stations": {"1": "head", "2": "pelvis", "3": "left_hand", "4": "right_hand"}}]}}]}, None)
    delivered: dict[float, float] = {}  # newest sample t_s of a batch -> when it reached the sink
    solves: list[tuple[float, float]] = []
    published: list[tuple[float, float]] = []  # (t_sample_s, handed to the broadcaster)

    async def main():
        async with running(cfg) as srv:
            src = next(iter(srv.device_sources.values()))
            deliver = src.deliver

            def timed_deliver(samples, raws):
                deliver(samples, raws)
                delivered[max(s.t_s for s in samples)] = time.monotonic()

            src.deliver = timed_deliver
            solve = srv.loop._solve_and_encode

            def timed_solve(inputs):
                t0 = time.monotonic()
                out = solve(inputs)
                solves.append((t0, time.monotonic()))
                return out

            srv.loop._solve_and_encode = timed_solve
            srv.loop.observers.append(lambda tick, solved: published.append((solved[0].t_sample_s, time.monotonic())))
            await asyncio.sleep(seconds)

    try:
        asyncio.run(main())
    finally:
        emu.close()
    written = np.array(emu.written)
    rows = {"total": [], "transport": [], "queue": [], "solve+encode": [], "publish": [], "added": []}
    for (t_sample, t_pub), (s0, s1) in zip(published[5:], solves[5:], strict=False):
        k = int(np.searchsorted(written, t_sample, side="right")) - 1
        if k < 0 or t_sample not in delivered:
            continue
        total = t_pub - written[k]
        rows["total"].append(total)
        rows["transport"].append(delivered[t_sample] - written[k])
        rows["queue"].append(s0 - delivered[t_sample])
        rows["solve+encode"].append(s1 - s0)
        rows["publish"].append(t_pub - s1)
        rows["added"].append(total - (s1 - s0) - max(0.0, s0 - delivered[t_sample]))
    return {k: np.array(v) * 1e3 for k, v in rows.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--records", type=int, default=20000)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--latency-s", type=float, default=10.0, help="seconds of record-to-broadcast latency (0: skip)")
    ap.add_argument("--solver", default="paper")
    args = ap.parse_args()
    n = args.records
    rows = []
    for name, (make, data, rate) in [("FASTRAK binary", _fastrak(n, True)), ("FASTRAK ASCII", _fastrak(n, False)),
                                     ("Flock of Birds", _flock(n)), ("LIBERTY binary", _liberty(n))]:
        rows.append((name, bench_stream(make, data, args.chunk), rate))
    rows.append(("Razer Hydra (report)", bench_hydra(n), hydra.RATE_HZ))
    print(f"{'parser':<22} {'records/s/core':>15} {'device rate/s':>14} {'ratio':>8}")
    for name, rps, rate in rows:
        print(f"{name:<22} {rps:>15,.0f} {rate:>14,.0f} {rps / rate:>8,.0f}x")
    print(f"(chunk {args.chunk} bytes; device rate = all four sensors: FASTRAK 120 Hz system cycle, "
          "Flock 4 x 100 Hz, Liberty 4 x 240 Hz, Hydra 250 reports/s)")
    if args.latency_s > 0:
        lat = bench_latency(args.latency_s, args.solver)
        n = len(lat["total"])
        print(f"\nrecord last byte -> frame handed to the broadcaster ({args.solver} solver, FASTRAK on a pty, "
              f"{n} frames)")
        print(f"{'ms':<14} {'p50':>8} {'p90':>8} {'p99':>8} {'max':>8}")
        for name, v in lat.items():
            if len(v):
                p50, p90, p99 = np.percentile(v, [50, 90, 99])
                print(f"{name:<14} {p50:>8.3f} {p90:>8.3f} {p99:>8.3f} {v.max():>8.3f}")


if __name__ == "__main__":
    main()
