"""Parse throughput of each tracker parser, one core, against the device's full record rate.

    python benchmarks/trackers.py [--records 20000] [--chunk 64]

Streams of valid records (four sensors, changing poses) are built with the protocol
encoders, then fed to a fresh parser in ``--chunk``-byte reads (a typical serial read);
the Hydra parser gets one 52-byte report per call, as HID delivers them. Printed: records
parsed per second per core, the device's full record rate (all sensors together), and the
ratio (how many such devices one core could parse).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--records", type=int, default=20000)
    ap.add_argument("--chunk", type=int, default=64)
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


if __name__ == "__main__":
    main()
