"""The rate cap of the solve loop's "input" policy: at most ``rate_hz`` ticks a second on
average, without holding back an input that arrives a little before its slot. Pure (the
times are passed in).

The rule is the generic cell rate algorithm (a token bucket holding ``burst`` ticks): a tick
may start when ``now`` is at most ``burst - 1`` periods before the theoretical start ``due``,
and each tick moves ``due`` to one period after the later of ``due`` and its own start. Over
any T seconds there are at most ``T * rate_hz + burst`` ticks.

Why not "one full period after the previous start": a tracker that streams at the cap (a
FASTRAK's 120 records/s against the default 120 Hz) jitters around its slots, and every
record that came early waited for its slot (a sleep that the event loop rounds up to a
whole millisecond), which pushed the next slot later still. That ratchet held the newest
record back by up to a period, 4 ms on average at 120 Hz, until two records merged into one
tick. Here such a stream never waits.
"""

from __future__ import annotations

import math


class TickPacer:
    """``wait_s(now)``: how long to wait before a tick may start; ``started(now)`` when one did."""

    def __init__(self, rate_hz: float, burst: int = 2) -> None:
        if not rate_hz > 0 or burst < 1:
            raise ValueError(f"a tick pacer needs rate_hz > 0 and burst >= 1, got {rate_hz}, {burst}")
        self.period_s = 1.0 / float(rate_hz)
        self.tolerance_s = (int(burst) - 1) * self.period_s
        self._due = -math.inf

    def wait_s(self, now: float) -> float:
        """Seconds until a tick may start (0.0: at once)."""
        return max(0.0, self._due - self.tolerance_s - now)

    def started(self, now: float) -> None:
        """A tick started at ``now`` (it uses up one period of the budget)."""
        self._due = max(self._due, now) + self.period_s
