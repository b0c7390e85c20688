"""Wall-clock stamps for files the I/O layers write (the pure codecs read no clock)."""

from __future__ import annotations

from datetime import UTC, datetime


def utc_now_iso() -> str:
    """The current time as ISO 8601 UTC with milliseconds, e.g. 2026-12-14T04:50:00.123Z."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
