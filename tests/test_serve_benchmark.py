"""benchmarks/serve.py's light probe against a real daemon on loopback: it speaks the protocol
(handshake, hello, every frame decoded by its first client) and times what it reads."""

from __future__ import annotations

import asyncio
import importlib.util
from dataclasses import replace
from pathlib import Path

import numpy as np

from avatar_server.daemon.server import running

SERVE = Path(__file__).resolve().parent.parent / "benchmarks" / "serve.py"


def _serve_module():
    spec = importlib.util.spec_from_file_location("serve_benchmark", SERVE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_select_probe_reads_every_frame_of_every_client_in_order():
    serve = _serve_module()
    cfg = serve.make_config(3, 60.0, "paper")
    cfg = replace(cfg, server=replace(cfg.server, log_level="warning"))
    serve.SETTLE_S = 0.3

    async def main():
        async with running(cfg) as srv:
            loop = asyncio.get_running_loop()
            probe = loop.run_in_executor(None, serve._select_clients, srv.port, 4, 1.5)
            while len(srv.broadcaster.clients) < 4 and not probe.done():
                await asyncio.sleep(0.01)
            stats = [c.stats for c in srv.broadcaster.clients.values()]  # kept after the clients leave
            return await probe, stats

    res, stats = asyncio.run(main())
    assert len(res) == 4 and len(stats) == 4
    for lat, nbytes, nmsg, _ in res:
        assert nmsg > 30  # about 60 frames a second
        assert nmsg <= len(lat) <= 3 * nmsg  # a section per avatar solved in the tick
        assert 0 < np.median(lat) < 0.5 and nbytes > nmsg * 3 * 50
    # the probe's gaps in the sequence numbers are frames the daemon dropped for a slow reader
    # (none on an idle machine), never more
    assert sum(r[3] for r in res) <= sum(s.drops for s in stats)
