"""The daemon's counters and histograms, and their Prometheus text rendering. Pure.

One :class:`Metrics` object per server; the loop, the broadcaster and the connection
handlers bump its fields, ``/metrics`` renders them (Prometheus text exposition format
0.0.4). Per-client series are labelled by the client's id and dropped when it leaves.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

LATENCY_BUCKETS_S = (0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128, 0.256, 0.512, 1.024)
SOLVE_BUCKETS_S = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128)


@dataclass
class Histogram:
    """A cumulative histogram with fixed upper bounds (seconds)."""

    bounds: tuple[float, ...]
    counts: list[int] = field(default_factory=list)
    total: float = 0.0
    n: int = 0

    def __post_init__(self) -> None:
        if not self.counts:
            self.counts = [0] * (len(self.bounds) + 1)

    def observe(self, v: float) -> None:
        self.counts[bisect.bisect_left(self.bounds, v)] += 1
        self.total += v
        self.n += 1

    def render(self, name: str, help_: str) -> list[str]:
        out = [f"# HELP {name} {help_}", f"# TYPE {name} histogram"]
        acc = 0
        for b, c in zip(self.bounds, self.counts, strict=False):
            acc += c
            out.append(f'{name}_bucket{{le="{b:g}"}} {acc}')
        out.append(f'{name}_bucket{{le="+Inf"}} {self.n}')
        out.append(f"{name}_sum {self.total:.6f}")
        out.append(f"{name}_count {self.n}")
        return out


@dataclass
class ClientStats:
    frames_sent: int = 0
    bytes_sent: int = 0
    drops: int = 0  # frames replaced in the slot before they could be sent (the client was slow)
    rate_skips: int = 0  # frames skipped because the client asked for a lower rate


@dataclass
class Metrics:
    ticks: int = 0
    ticks_skipped: int = 0  # fixed policy: ticks missed because a solve overran
    ticks_failed: int = 0  # ticks whose solve or encode raised (logged; the loop goes on)
    frames_solved: int = 0  # avatar frames (one avatar, one tick)
    frames_sent: int = 0  # frame messages written to clients
    bytes_sent: int = 0
    samples_received: int = 0
    samples_recorded: int = 0
    malformed_messages: int = 0
    error_replies: int = 0
    connections_total: int = 0
    connections_refused: int = 0
    reloads: int = 0
    solve_s: Histogram = field(default_factory=lambda: Histogram(SOLVE_BUCKETS_S))
    latency_s: Histogram = field(default_factory=lambda: Histogram(LATENCY_BUCKETS_S))
    clients: dict[int, ClientStats] = field(default_factory=dict)
    avatars: int = 0

    def render(self) -> str:
        """The Prometheus text exposition of every metric."""
        lines: list[str] = []

        def counter(name: str, value: float, help_: str) -> None:
            lines.extend([f"# HELP {name} {help_}", f"# TYPE {name} counter", f"{name} {value}"])

        def gauge(name: str, value: float, help_: str) -> None:
            lines.extend([f"# HELP {name} {help_}", f"# TYPE {name} gauge", f"{name} {value}"])

        gauge("avatar_server_clients", len(self.clients), "Connected websocket clients.")
        gauge("avatar_server_avatars", self.avatars, "Avatars in the scene.")
        counter("avatar_server_ticks_total", self.ticks, "Solve ticks run.")
        counter("avatar_server_ticks_skipped_total", self.ticks_skipped,
                "Ticks skipped because a solve overran the tick period.")
        counter("avatar_server_ticks_failed_total", self.ticks_failed,
                "Ticks whose solve or encode failed (a bug: see the log).")
        counter("avatar_server_frames_solved_total", self.frames_solved, "Avatar frames solved.")
        counter("avatar_server_frames_sent_total", self.frames_sent, "Frame messages sent to clients.")
        counter("avatar_server_bytes_sent_total", self.bytes_sent, "Bytes of frame messages sent to clients.")
        counter("avatar_server_samples_received_total", self.samples_received, "Sensor samples received.")
        counter("avatar_server_samples_recorded_total", self.samples_recorded, "Sensor samples recorded.")
        counter("avatar_server_malformed_messages_total", self.malformed_messages,
                "Client messages that could not be parsed or were refused.")
        counter("avatar_server_error_replies_total", self.error_replies, "Error messages sent to clients.")
        counter("avatar_server_connections_total", self.connections_total, "Websocket connections accepted.")
        counter("avatar_server_connections_refused_total", self.connections_refused,
                "Connections refused (client limit or shutting down).")
        counter("avatar_server_reloads_total", self.reloads, "Config reloads (SIGHUP).")
        lines += self.solve_s.render("avatar_server_solve_seconds", "Time to solve and encode one tick.")
        lines += self.latency_s.render(
            "avatar_server_latency_seconds",
            "Newest sensor sample of a frame to its message handed to the socket, per client frame.")
        for name, attr, help_ in (("avatar_server_client_frames_sent_total", "frames_sent", "Frames sent."),
                                  ("avatar_server_client_drops_total", "drops",
                                   "Frames dropped because the client was slow."),
                                  ("avatar_server_client_rate_skips_total", "rate_skips",
                                   "Frames skipped for the client's requested rate.")):
            lines.extend([f"# HELP {name} {help_}", f"# TYPE {name} counter"])
            for cid, st in sorted(self.clients.items()):
                lines.append(f'{name}{{client="{cid}"}} {getattr(st, attr)}')
        return "\n".join(lines) + "\n"
