"""Parse throughput of each tracker parser, one core, against the device's full record rate;
and the latency from a record's last byte to the solved frame handed to the broadcaster.

    python benchmarks/trackers.py [--records 20000] [--chunk 64] [--repeat 5]
                                  [--latency-s 10] [--solvers paper,natural] [--rate-hz 120] [--record-hz 120]

Streams of valid records (four sensors, changing poses) are built with the protocol
encoders, then fed to a fresh parser in ``--chunk``-byte reads (a typical serial read);
the Hydra parser gets one 52-byte report per call, as HID delivers them. Printed, best of
``--repeat`` runs: records parsed per second of the parsing thread's CPU time (per core:
other processes and the hypervisor taking the core away do not count), the device's full
record rate (all sensors together), and the ratio (how many such devices one core could
parse), by CPU time and by wall-clock time.

Latency (``--latency-s`` per solver, 0 to skip): a FASTRAK emulator in a child process
(as a real tracker is outside the daemon's interpreter) streams a recording over a pty
into the daemon: serial transport -> parser -> device source -> scene -> solve loop with
tick policy "input" at ``--rate-hz`` (the daemon's default 120). Per solved frame, from the
moment the emulator's write of the frame's newest record returned (its last byte was in
the pty): *transport* = until the reader thread's read of it returned; *parse* = until the
parser on the event loop had the record (the hop to the loop and the parse); *to solve* =
until the worker thread started the solve (filter, sample sink, waking the loop, snapshot,
hand-off); *solve* = the worker's solve and encode; *publish* = back on the loop and handed
to the broadcaster; *total* = their sum. *in-flight* = how much of the time before the solve
the worker was still busy with an older solve (the loop skips, never queues, so at most
one): solver time, which the first three stages overlap. *added* = total - solve -
in-flight: what the device path and the loop add around solving. ``--record-hz`` below the
FASTRAK's 120 leaves the worker idle between records (where a solve takes longer than a
record period, nearly every record otherwise meets a solve in flight).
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


def _best_rate(run, repeat: int) -> tuple[float, float]:
    """(records per CPU second, records per wall second) of ``run() -> records``, best of ``repeat``."""
    cpu = wall = 0.0
    for _ in range(repeat):
        c0, w0 = time.thread_time(), time.perf_counter()
        n = run()
        c1, w1 = time.thread_time(), time.perf_counter()
        cpu, wall = max(cpu, n / max(c1 - c0, 1e-9)), max(wall, n / (w1 - w0))
    return cpu, wall


def bench_stream(make, data: bytes, chunk: int, repeat: int = 1) -> tuple[float, float]:
    chunks = [data[k:k + chunk] for k in range(0, len(data), chunk)]

    def run() -> int:
        parser = make()
        for i, c in enumerate(chunks):
            parser.feed(c, float(i))
        assert parser.bad_records == 0 and parser.dropped_bytes == 0, parser.counters
        return parser.records

    return _best_rate(run, repeat)


def bench_hydra(n: int, repeat: int = 1) -> tuple[float, float]:
    reports = [hydra.encode_report(k, [dict(position_mm=(int(p[0]), int(p[1]), 100), quat=q)] * 2)
               for k, (_, p, q) in enumerate(_poses(n))]

    def run() -> int:
        parser = hydra.HydraParser()
        for i, r in enumerate(reports):
            parser.feed(r, float(i))
        return parser.records

    return _best_rate(run, repeat)


# --- latency --------------------------------------------------------------------------------------

REC_PATH = Path(__file__).resolve().parent.parent / "recordings" / "cmu_75_17_sit.avrec"
ORIGIN = (0.0, 2.2, 0.0)


def _emulate(conn, record_hz: float) -> None:
    """Child process: a FASTRAK emulator on a pty; sends the port, then (when told to stop) the
    monotonic time at which each record's write returned (CLOCK_MONOTONIC is system-wide)."""
    from avatar_server.devices.common import transmitter_frame
    from avatar_server.devices.emulators import FastrakEmulator, RecordingSource
    from avatar_server.recording.format import read_recording

    written: list[float] = []

    class Emu(FastrakEmulator):
        def _send_record(self, station, index, position_m, orientation_wxyz, data) -> None:
            if self._send(data):
                written.append(time.monotonic())

    emu = Emu(RecordingSource(read_recording(REC_PATH)), transmitter_frame(origin_m=ORIGIN), rate_hz=record_hz).start()
    conn.send(emu.port)
    conn.recv()
    emu.close()
    conn.send(np.array(written))


STAGES = ("transport", "parse", "to solve", "solve", "publish", "total", "in-flight", "added")


def bench_latency(seconds: float, solver: str, rate_hz: float, record_hz: float = 120.0,
                  solve_on: str = "loop") -> dict[str, np.ndarray]:
    """Per solved frame, the stages of :data:`STAGES` in ms (see the module docstring)."""
    import asyncio
    import multiprocessing

    from avatar_server.daemon.config import config_from_dict
    from avatar_server.daemon.server import running
    from avatar_server.devices.common import StreamParser

    ctx = multiprocessing.get_context("spawn")
    conn, child_conn = ctx.Pipe()
    child = ctx.Process(target=_emulate, args=(child_conn, record_hz), daemon=True)
    child.start()
    port = conn.recv()
    cfg = config_from_dict({
        "server": {"port": 0, "shutdown_timeout_s": 1.0},
        "tick": {"rate_hz": rate_hz, "policy": "input", "solve_on": solve_on},
        "avatar": [{"name": "bench", "solver": solver, "source": {"calibration": str(REC_PATH), "devices": [{
            "kind": "fastrak", "port": port, "origin_m": list(ORIGIN), "startup_time_scale": 0.05,
            "stations": {"1": "head", "2": "pelvis", "3": "left_hand", "4": "right_hand"}}]}}]}, None)
    parsed: dict[float, float] = {}  # a record's t_s (its first byte's chunk) -> the parser gave it
    solves: list[tuple[float, float]] = []
    published: list[tuple[float, float, int]] = []  # (newest sample t_s, handed to the broadcaster, solve index)
    feed = StreamParser.feed

    def timed_feed(self, data, t_arrival_s):
        out = feed(self, data, t_arrival_s)
        now = time.monotonic()
        for r in out:
            parsed.setdefault(r.t_s, now)
        return out

    async def main():
        async with running(cfg) as srv:
            solve = srv.loop._solve_and_encode

            def timed_solve(inputs):
                t0 = time.monotonic()
                out = solve(inputs)
                solves.append((t0, time.monotonic()))
                return out

            srv.loop._solve_and_encode = timed_solve
            srv.loop.observers.append(
                lambda tick, solved: published.append((solved[0].t_sample_s, time.monotonic(), len(solves) - 1)))
            await asyncio.sleep(seconds)

    StreamParser.feed = timed_feed
    try:
        asyncio.run(main())
    finally:
        StreamParser.feed = feed
        conn.send("stop")
        written = conn.recv()
        child.join(5)
    rows: dict[str, list[float]] = {k: [] for k in STAGES}
    for t_sample, t_pub, k in published[10:]:  # skip the start (connect, first solves)
        w = int(np.searchsorted(written, t_sample, side="right")) - 1
        if w < 0 or t_sample not in parsed or k < 1:
            continue
        s0, s1 = solves[k]
        in_flight = max(0.0, solves[k - 1][1] - written[w])
        total = t_pub - written[w]
        for name, v in (("transport", t_sample - written[w]), ("parse", parsed[t_sample] - t_sample),
                        ("to solve", s0 - parsed[t_sample]), ("solve", s1 - s0), ("publish", t_pub - s1),
                        ("total", total), ("in-flight", in_flight), ("added", total - (s1 - s0) - in_flight)):
            rows[name].append(v)
    return {k: np.array(v) * 1e3 for k, v in rows.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--records", type=int, default=20000)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5, help="parse runs per parser; the best is printed")
    ap.add_argument("--latency-s", type=float, default=10.0, help="seconds of latency per solver (0: skip)")
    ap.add_argument("--solvers", default="paper,natural")
    ap.add_argument("--rate-hz", type=float, default=120.0, help="the daemon's tick rate cap (its default: 120)")
    ap.add_argument("--solve-on", default="loop", choices=("thread", "loop"),
                    help="where the daemon solves ([tick] solve_on)")
    ap.add_argument("--record-hz", type=float, default=120.0,
                    help="the emulated FASTRAK's records per second (the device: 120); lower leaves the solver idle "
                         "between records, to see the device path without solves in flight")
    args = ap.parse_args()
    n = args.records
    rows = []
    for name, (make, data, rate) in [("FASTRAK binary", _fastrak(n, True)), ("FASTRAK ASCII", _fastrak(n, False)),
                                     ("Flock of Birds", _flock(n)), ("LIBERTY binary", _liberty(n))]:
        rows.append((name, *bench_stream(make, data, args.chunk, args.repeat), rate))
    rows.append(("Razer Hydra (report)", *bench_hydra(n, args.repeat), hydra.RATE_HZ))
    print(f"{'parser':<22} {'records/s/core':>15} {'device rate/s':>14} {'ratio':>8} {'(wall)':>8}")
    for name, cpu, wall, rate in rows:
        print(f"{name:<22} {cpu:>15,.0f} {rate:>14,.0f} {cpu / rate:>7,.0f}x {wall / rate:>7,.0f}x")
    print(f"(chunk {args.chunk} bytes; best of {args.repeat}; device rate = all four sensors: FASTRAK 120 Hz "
          "system cycle, Flock 4 x 100 Hz, Liberty 4 x 240 Hz, Hydra 250 reports/s)")
    if args.latency_s <= 0:
        return
    for solver in args.solvers.split(","):
        lat = bench_latency(args.latency_s, solver, args.rate_hz, args.record_hz, args.solve_on)
        print(f"\nrecord last byte -> frame handed to the broadcaster ({solver} solver, FASTRAK in a child "
              f"process on a pty at {args.record_hz:g} records/s, tick rate {args.rate_hz:g} Hz, "
              f"solved on the {args.solve_on}, "
              f"{len(lat['total'])} frames)")
        print(f"{'ms':<14} {'p50':>8} {'p90':>8} {'p99':>8} {'max':>8}")
        for name, v in lat.items():
            if len(v):
                p50, p90, p99 = np.percentile(v, [50, 90, 99])
                print(f"{name:<14} {p50:>8.3f} {p90:>8.3f} {p99:>8.3f} {v.max():>8.3f}")


if __name__ == "__main__":
    main()
