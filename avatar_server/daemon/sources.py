"""Sensor sources: where an avatar's samples come from, and what is due when. Pure.

:func:`load_source` reads a recording or synthesizes a BVH virtual actor into
:class:`SourceData` (samples sorted by time, plus the body, mounts and floor they
imply); :class:`ReplayCursor` maps a host-clock time to the samples due by then, with
rate, loop and seek (and play, pause, seek and rate while it runs), and stamps each
emitted sample with the host time it was due.
The asyncio task that runs a cursor in real time is :mod:`.replay`.

Emitted samples carry host monotonic timestamps, so a session recorded while serving
replays exactly later, and latency is measured from them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..calibration import Mount
from ..recording.frames import SampleArrays
from ..sensors import Role, SensorFrames, SensorSample
from ..skeleton import BodyDimensions
from .config import SourceConfig

SampleSink = Callable[[list[SensorSample], list[bytes | None]], None]
"""Receives one batch of samples (all due at the same moment) and their raw device bytes."""


@dataclass(frozen=True)
class SensorDesc:
    """One sensor of a source: the id its samples carry, its role, a label."""

    id: int
    role: Role
    name: str = ""


@dataclass
class SourceData:
    """A source's samples (sorted by time) and what they imply about the wearer.

    raw: per sample, the device bytes stored with it (or None).
    period_s: the time from the first sample to the first one of the next loop (the
    span plus one frame interval, so a loop does not repeat an instant).
    """

    label: str
    arrays: SampleArrays
    raw: list[bytes | None]
    sensors: tuple[SensorDesc, ...]
    body: BodyDimensions
    mounts: dict[Role, Mount] | None
    calibration: list[SensorSample] | None
    floor_y_m: float
    period_s: float = field(init=False)

    def __post_init__(self) -> None:
        t = self.arrays.t_s
        if len(t) == 0:
            raise ValueError(f"{self.label}: the source has no samples")
        roles = set(self.arrays.role.tolist())
        missing = [r.label for r in Role if int(r) not in roles]
        if missing:
            raise ValueError(f"{self.label}: no samples of the {', '.join(missing)} sensor(s)")
        uniq = np.unique(t)
        step = float(np.median(np.diff(uniq))) if len(uniq) > 1 else 1 / 60
        self.period_s = float(t[-1] - t[0]) + step


@dataclass
class LiveSourceData(SourceData):
    """A live source (tracker devices): no samples, only what the avatar is built with
    (body, mounts, floor) and its sensors. ``label`` is unique per avatar, so two device
    avatars never share a solve group: a group waits for all its members to be ready, and
    one user's device that never connects must not hold the others back."""

    def __post_init__(self) -> None:
        self.period_s = 0.0


def _empty_arrays() -> SampleArrays:
    return SampleArrays(np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros((0, 3)),
                        np.zeros((0, 4)), np.zeros(0, bool), np.zeros(0))


def load_live_source(avatar: str, cfg: SourceConfig, body: BodyDimensions | None) -> LiveSourceData:
    """What a devices source implies: the calibration recording's body, mounts and floor
    (``cfg.path``), else ``body`` (or default proportions), typical mounts, floor at y = 0."""
    sensors = tuple(SensorDesc(int(role), role, f"{d.label} station {st}")
                    for d in cfg.devices for st, role in d.stations)
    sensors = tuple(sorted(sensors, key=lambda s: s.id))
    label = f"devices:{avatar}"
    if cfg.path is not None:
        from ..recording.format import read_recording

        h = read_recording(cfg.path).header
        return LiveSourceData(label, _empty_arrays(), [], sensors, h.body, h.mounts, h.calibration, h.floor_y_m)
    return LiveSourceData(label, _empty_arrays(), [], sensors, body or BodyDimensions(), None, None, 0.0)


def _sorted(arrays: SampleArrays, raw: list[bytes | None]) -> tuple[SampleArrays, list[bytes | None]]:
    order = np.argsort(arrays.t_s, kind="stable")
    if np.all(order == np.arange(len(order))):
        return arrays, raw
    a = SampleArrays(*(getattr(arrays, f)[order] for f in
                       ("t_s", "sensor_id", "role", "position_m", "orientation_wxyz", "valid", "grip")))
    return a, [raw[i] for i in order.tolist()]


def load_source(cfg: SourceConfig) -> SourceData:
    """Read the recording or synthesize the BVH actor a source config names.

    Raises the package's InputError subclasses (RecordingError, BvhError, ...) or
    ValueError for data that cannot drive an avatar.
    """
    if cfg.kind == "recording":
        from ..recording.format import read_recording

        rec = read_recording(cfg.path)
        h = rec.header
        arrays, raw = _sorted(rec.arrays, list(rec.raw))
        sensors = tuple(SensorDesc(s.id, Role(s.role), s.name) for s in h.sensors)
        return SourceData(str(cfg.path), arrays, raw, sensors, h.body, h.mounts, h.calibration, h.floor_y_m)
    if cfg.kind == "bvh":
        from ..mocap.actor import actor_from_clip
        from ..mocap.bvh import load_bvh

        actor = actor_from_clip(load_bvh(cfg.path, scale_to_m=cfg.bvh_scale), name=cfg.path.stem)
        arrays = arrays_from_frames(actor.frames)
        sensors = tuple(SensorDesc(int(r), r, f"virtual {r.label} sensor") for r in Role)
        return SourceData(str(cfg.path), arrays, [None] * len(arrays), sensors, actor.body, actor.mounts, None,
                          actor.floor_y_m)
    raise ValueError(f"source kind {cfg.kind!r} is not supported by this build")


def arrays_from_frames(frames: SensorFrames) -> SampleArrays:
    """F frames of the four sensors as 4F samples (sensor id = role value), time-ordered."""
    n = len(frames)
    roles = np.tile(np.arange(4, dtype=np.int8), n)
    grip = np.full((n, 4), np.nan)
    grip[:, Role.LEFT_HAND] = frames.grip[:, 0]
    grip[:, Role.RIGHT_HAND] = frames.grip[:, 1]
    return SampleArrays(
        t_s=np.repeat(frames.t_s, 4).astype(np.float64),
        sensor_id=roles.astype(np.int64),
        role=roles,
        position_m=frames.position_m.reshape(n * 4, 3).astype(np.float64),
        orientation_wxyz=frames.orientation_wxyz.reshape(n * 4, 4).astype(np.float64),
        valid=frames.valid.reshape(n * 4).astype(bool),
        grip=grip.reshape(n * 4),
    )


def _check_rate(rate: float) -> float:
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"replay rate must be > 0, got {rate!r}")
    return float(rate)


class ReplayCursor:
    """Which samples of a source are due at a host time, for real-time replay. Pure.

    The playback position p (seconds into the data from its first sample, counting
    loops) runs at ``rate`` from an anchor: ``p = anchor_pos + (host - anchor_host) *
    rate``, or stays at ``anchor_pos`` while paused; play, pause, seek and rate move the
    anchor to the host time they happen at (``host_s``), so the position is continuous
    except at a seek. With loop it wraps every ``period_s`` (``wraps`` counts the passes
    begun again, when their first sample is taken).
    Each emitted sample is a copy stamped with the host time it was due.
    """

    def __init__(self, data: SourceData, start_host_s: float, *, rate: float = 1.0, loop: bool = True,
                 seek_s: float = 0.0) -> None:
        self.data, self.rate, self.loop = data, _check_rate(rate), bool(loop)
        a = data.arrays
        self._rel = a.t_s - a.t_s[0]  # (N,) seconds into the data
        self._rel_list = self._rel.tolist()
        # per-sample fields as Python values, once: reading numpy scalars costs per sample
        self._roles = [Role(r) for r in a.role.tolist()]
        self._valid = [bool(v) for v in a.valid.tolist()]
        self._grip = [None if g != g else float(g) for g in a.grip.tolist()]
        self._sensor_id = [int(i) for i in a.sensor_id.tolist()]
        self.paused = False
        self.emitted = 0
        self.wraps = 0
        self._start(float(seek_s) % data.period_s if loop else float(seek_s), float(start_host_s))

    def _start(self, position_s: float, host_s: float) -> None:
        self._anchor_pos, self._anchor_host = position_s, host_s
        self._lap = 0  # completed loops
        self._i = int(np.searchsorted(self._rel, position_s, side="left"))

    @property
    def duration_s(self) -> float:
        """The length of one pass (the data's span plus one frame interval)."""
        return self.data.period_s

    @property
    def finished(self) -> bool:
        return not self.loop and self._i >= len(self._rel)

    def _position(self, host_s: float) -> float:
        return self._anchor_pos if self.paused else self._anchor_pos + (host_s - self._anchor_host) * self.rate

    def position_s(self, host_s: float) -> float:
        """The playback position at a host time, in [0, duration_s]."""
        p = self._position(host_s)
        return p % self.duration_s if self.loop else min(max(p, 0.0), self.duration_s)

    def _host_time(self, lap: int, i: int) -> float:
        p = lap * self.data.period_s + self._rel_list[i]
        return self._anchor_host + (p - self._anchor_pos) / self.rate

    def next_due_s(self) -> float | None:
        """Host time of the next sample; inf while paused; None when a non-looping replay has ended."""
        if self._i >= len(self._rel):
            if not self.loop:
                return None
            self._lap += 1
            self._i = 0
        return math.inf if self.paused else self._host_time(self._lap, self._i)

    # --- control (each at the host time it happens) ---------------------------------------

    def pause(self, host_s: float) -> None:
        if not self.paused:
            self._anchor_pos, self._anchor_host = self._position(host_s), host_s
            self.paused = True

    def play(self, host_s: float) -> None:
        if self.paused:
            self._anchor_host = host_s
            self.paused = False

    def set_rate(self, rate: float, host_s: float) -> None:
        rate = _check_rate(rate)
        self._anchor_pos, self._anchor_host = self._position(host_s), host_s
        self.rate = rate

    def seek(self, position_s: float, host_s: float) -> None:
        """Jump to ``position_s`` seconds from the start (clamped to [0, duration_s]; a
        looping replay's end is its start); the next sample is the first at or after it."""
        p = min(max(float(position_s), 0.0), self.duration_s)
        self._start(p % self.duration_s if self.loop else p, host_s)

    def take_due(self, host_s: float, max_samples: int = 10_000) -> tuple[list[SensorSample], list[bytes | None]]:
        """Every sample due at or before host_s (at most max_samples), stamped with its due time."""
        a, raw = self.data.arrays, self.data.raw
        out: list[SensorSample] = []
        raws: list[bytes | None] = []
        while len(out) < max_samples:
            due = self.next_due_s()
            if due is None or due > host_s:
                break
            i = self._i
            if i == 0 and self._lap > 0:
                self.wraps += 1  # the first sample of a new pass: the replay has started over
            out.append(SensorSample(self._roles[i], a.position_m[i].copy(), a.orientation_wxyz[i].copy(), due,
                                    self._valid[i], self._grip[i], self._sensor_id[i]))
            raws.append(raw[i])
            self._i += 1
        self.emitted += len(out)
        return out, raws
