"""The "input" policy's rate cap: a stream at the cap is never held back, faster input is
capped on average, a quiet spell buys at most ``burst`` back-to-back ticks."""

from __future__ import annotations

import numpy as np
import pytest

from avatar_server.daemon.pacing import TickPacer


def _run(pacer: TickPacer, arrivals) -> tuple[list[float], list[float]]:
    """Tick starts and each tick's wait, the loop starting a tick at each arrival as soon as allowed
    (arrivals during a wait are merged into that tick, as the loop's input event does)."""
    starts, waits = [], []
    t_free = -np.inf
    for a in arrivals:
        if a < t_free:
            continue  # merged into the tick that was waiting
        wait = pacer.wait_s(a)
        start = a + wait
        pacer.started(start)
        starts.append(start)
        waits.append(wait)
        t_free = start
    return starts, waits


def test_a_stream_at_the_cap_with_jitter_never_waits():
    rng = np.random.default_rng(4)
    arrivals = np.arange(5000) / 120.0 + rng.uniform(0.0, 0.5e-3, 5000)  # 120 records/s, +-0.25 ms
    starts, waits = _run(TickPacer(120.0), arrivals)
    assert len(starts) == 5000 and max(waits) == 0.0


def test_faster_input_is_capped_on_average():
    arrivals = np.arange(20000) / 960.0  # a 4-sensor LIBERTY
    starts, _ = _run(TickPacer(120.0), arrivals)
    span = starts[-1] - starts[0]
    assert span * 120.0 - 2 <= len(starts) <= span * 120.0 + 2 + 1e-6  # burst 2
    assert np.diff(starts).min() >= 0.0
    # any window of one second holds at most rate + burst ticks
    s = np.asarray(starts)
    assert max(np.searchsorted(s, t + 1.0) - k for k, t in enumerate(s)) <= 122


def test_a_quiet_spell_allows_burst_ticks_then_the_period():
    p = TickPacer(100.0, burst=2)
    assert p.wait_s(5.0) == 0.0
    p.started(5.0)
    assert p.wait_s(5.0) == 0.0  # the second of the burst
    p.started(5.0)
    assert p.wait_s(5.0) == pytest.approx(0.01)
    p.started(5.01)
    assert p.wait_s(5.01) == pytest.approx(0.01)
    one = TickPacer(100.0, burst=1)  # burst 1: a full period after each start
    one.started(0.0)
    assert one.wait_s(0.004) == pytest.approx(0.006)
    with pytest.raises(ValueError):
        TickPacer(0.0)
