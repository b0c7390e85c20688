"""The live source: an avatar's tracker devices, each on its own link (serial or HID),
delivering samples to the avatar's sink as records arrive.

Per device (a :class:`~..daemon.config.DeviceConfig`): the driver config and startup
steps are built from the config, a :class:`~..devices.transport.SerialLink` or
:class:`~..devices.hid_transport.HidLink` runs it (watchdog, reconnect with backoff), each
record of a configured station becomes a :class:`SensorSample` of its role (sensor id =
the role's value), run through the hemisphere/jump filter, and is handed on with its raw
bytes (for the session recording).

When a device is lost its sensors are marked stale: one invalid sample per affected
sensor, stamped with that sensor's last good time, goes to the sink, so the next tick
solves with those sensors invalid (the solver holds their last good reading, so the
affected chains hold their pose) and the frame's valid bits say so; the sample is
repeated every ``STALE_REFRESH_S`` while the device stays lost, so clients that join
meanwhile also get a frame. ``on_event(EventKind.SOURCE_LOST, role)`` is called per
sensor; ``SOURCE_BACK`` when the device streams again. Other devices and avatars are
untouched: each link is its own task and never raises. While any device source runs, the
GIL switch interval is :data:`SWITCH_INTERVAL_S` (records reach the parser without waiting
milliseconds for the solve thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
import time
from collections.abc import Callable

import numpy as np

from ..devices import fastrak, flock, liberty
from ..devices.common import SampleFilter, transmitter_frame
from ..devices.hid_transport import HidLink
from ..devices.hydra import HydraParser, HydraReport, hydra_frame
from ..devices.transport import LOST, STREAMING, Backoff, DeviceLink, SerialLink
from ..sensors import Role, SensorSample
from ..wire import EventKind
from .config import HEMISPHERE_NAMES, DeviceConfig, SourceConfig
from .sources import SampleSink

log = logging.getLogger("avatar_server.daemon.devices")

STALE_REFRESH_S = 0.5
EventSink = Callable[[EventKind, Role], None]
SWITCH_INTERVAL_S = 0.0005
"""The interpreter's GIL switch interval while device sources run (CPython's default is 5 ms).
The solve runs Python on a worker thread; a device's reader thread and the event loop win
the GIL back from it after every system call, waiting up to this long each time, so at 5 ms
a record could wait several of them on its way to the parser."""

_HEMI_VECTOR = {"forward": (1.0, 0.0, 0.0), "aft": (-1.0, 0.0, 0.0), "right": (0.0, 1.0, 0.0),
                "left": (0.0, -1.0, 0.0), "lower": (0.0, 0.0, 1.0), "upper": (0.0, 0.0, -1.0)}
assert set(_HEMI_VECTOR) == set(HEMISPHERE_NAMES)


def _hemi_vector(h) -> tuple[float, float, float]:
    return _HEMI_VECTOR[h] if isinstance(h, str) else tuple(h)


def driver_config(d: DeviceConfig):
    """The pure driver's config (FastrakConfig, FlockConfig, LibertyConfig) for a device; None for the Hydra."""
    stations = tuple(st for st, _ in d.stations)
    if d.kind == "fastrak":
        frame = transmitter_frame(d.origin_m, d.unit, d.turned_deg)
        return fastrak.FastrakConfig(stations=stations, binary=d.binary, unit=d.unit,
                                     hemisphere=_hemi_vector(d.hemisphere), frame=frame)
    if d.kind == "liberty":
        frame = transmitter_frame(d.origin_m, d.unit, d.turned_deg)
        return liberty.LibertyConfig(model=d.model, stations=stations, unit=d.unit,
                                     hemisphere=_hemi_vector(d.hemisphere), frame=frame)
    if d.kind == "flock":
        frame = transmitter_frame(d.origin_m, "in", d.turned_deg)
        return flock.FlockConfig(receivers=stations, group=True, range_in=d.range_in, hemisphere=d.hemisphere,
                                 frame=frame)
    return None


def record_period_s(d: DeviceConfig) -> float:
    """The nominal time between two records of one sensor of the device."""
    if d.kind == "fastrak":
        return len(d.stations) / fastrak.SYSTEM_RATE_HZ
    if d.kind == "flock":
        return 1.0 / flock.STREAM_RATE_HZ
    if d.kind == "liberty":
        return 1.0 / liberty.RATE_HZ[d.model]
    return 1.0 / 250.0  # Hydra


def make_link(d: DeviceConfig, on_records, on_state, *, keep_raw: bool = False, hid_opener=None,
              serial_opener=None) -> DeviceLink:
    """The transport for one device (not started: ``await link.run()``)."""
    backoff = Backoff(*d.reconnect_s)
    if d.kind == "hydra":
        def parser() -> HydraParser:
            frame = hydra_frame()
            frame = type(frame)(frame.world_from_device, np.asarray(d.origin_m, float), frame.receiver_from_sensor,
                                frame.unit)
            return HydraParser(frame, keep_raw=keep_raw)

        return HidLink(on_records, on_state, path=d.port, opener=hid_opener, parser_factory=parser,
                       watchdog_s=d.watchdog_s, backoff=backoff, name=d.label)
    cfg = driver_config(d)
    if d.kind == "fastrak":
        def make_parser():
            return fastrak.FastrakParser(cfg, keep_raw=keep_raw)

        def steps(attempt: int):
            return fastrak.startup_steps(cfg, attempt=min(attempt, 6))
    elif d.kind == "liberty":
        def make_parser():
            return liberty.LibertyParser(cfg, keep_raw=keep_raw)

        def steps(attempt: int):
            return liberty.startup_steps(cfg, attempt=min(attempt, 2))
    else:
        def make_parser():
            return flock.FlockParser(cfg, keep_raw=keep_raw)

        def steps(attempt: int):
            return flock.startup_steps(cfg)
    return SerialLink(d.port, d.baud, make_parser, steps, on_records, on_state, name=d.label,
                      time_scale=d.startup_time_scale, watchdog_s=d.watchdog_s, backoff=backoff,
                      opener=serial_opener)


class _Device:
    """One device of the avatar: its link, role map, filter and per-sensor last good time."""

    def __init__(self, owner: DeviceSource, cfg: DeviceConfig, keep_raw: bool, **openers) -> None:
        self.owner, self.cfg = owner, cfg
        self.roles: dict[int, Role] = dict(cfg.stations)
        centre = np.asarray(cfg.origin_m, float)
        self.filter = (SampleFilter(center_m=centre, max_speed_m_s=cfg.max_speed_m_s, min_dt_s=record_period_s(cfg))
                       if cfg.filter else None)
        self.last_good: dict[Role, SensorSample] = {}
        self.lost = False
        self.link = make_link(cfg, self.on_records, self.on_state, keep_raw=keep_raw, **openers)

    def on_records(self, records) -> None:
        samples: list[SensorSample] = []
        raws: list[bytes | None] = []
        if records and isinstance(records[0], HydraReport):
            for rep in records:
                for k, c in enumerate(rep.controllers):
                    role = self.roles.get(k + 1)
                    if role is not None:
                        samples.append(SensorSample(role, c.position_m, c.orientation_wxyz, rep.t_s, c.valid,
                                                    c.trigger, int(role)))
                        raws.append(rep.raw)
        else:
            for r in records:
                role = self.roles.get(r.station)
                if role is not None:
                    samples.append(r.to_sample(role, int(role)))
                    raws.append(r.raw)
        if not samples:
            return
        if self.filter is not None:
            samples = [self.filter(s) for s in samples]
        for s in samples:
            if s.valid:
                self.last_good[s.role] = s
        self.owner.deliver(samples, raws)

    def on_state(self, state: str, why: str) -> None:
        if state == LOST and not self.lost:
            self.lost = True
            self.owner.device_lost(self, why)
        elif state == STREAMING and self.lost:
            self.lost = False
            self.owner.device_back(self)

    def stale_samples(self) -> list[SensorSample]:
        out = []
        for _, role in self.cfg.stations:
            last = self.last_good.get(role)
            if last is not None:
                out.append(SensorSample(role, last.position_m, last.orientation_wxyz, last.t_s, False, last.grip,
                                        int(role)))
        return out


class DeviceSource:
    """An avatar's devices as one source: ``await run()`` (cancel to stop)."""

    def __init__(self, name: str, cfg: SourceConfig, sink: SampleSink, on_event: EventSink | None = None, *,
                 keep_raw: bool = False, clock: Callable[[], float] = time.monotonic, **openers) -> None:
        self.name, self.cfg, self.sink, self.on_event, self.clock = name, cfg, sink, on_event, clock
        self.devices = [_Device(self, d, keep_raw, **openers) for d in cfg.devices]

    def deliver(self, samples: list[SensorSample], raws: list[bytes | None]) -> None:
        self.sink(samples, raws)

    def _event(self, kind: EventKind, dev: _Device) -> None:
        if self.on_event is None:
            return
        for _, role in dev.cfg.stations:
            try:
                self.on_event(kind, role)
            except Exception:
                log.exception("device event callback failed", extra={"avatar": self.name})

    def device_lost(self, dev: _Device, why: str) -> None:
        log.warning("sensors stale: device lost", extra={"avatar": self.name, "device": dev.cfg.label, "why": why,
                                                         "sensors": [r.label for _, r in dev.cfg.stations]})
        self._mark_stale(dev)
        self._event(EventKind.SOURCE_LOST, dev)

    def device_back(self, dev: _Device) -> None:
        log.info("device back", extra={"avatar": self.name, "device": dev.cfg.label})
        self._event(EventKind.SOURCE_BACK, dev)

    def _mark_stale(self, dev: _Device) -> None:
        stale = dev.stale_samples()
        if stale:
            self.sink(stale, [None] * len(stale))

    @property
    def states(self) -> dict[str, str]:
        return {d.cfg.label: d.link.state for d in self.devices}

    async def run(self) -> None:
        log.info("devices started", extra={"avatar": self.name, "devices": [d.cfg.label for d in self.devices]})
        tasks = [asyncio.create_task(d.link.run(), name=f"device-{d.cfg.label}") for d in self.devices]
        try:
            with _short_gil_switch():
                await self._watch(tasks)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t

    async def _watch(self, tasks: list[asyncio.Task]) -> None:
        while True:
            await asyncio.sleep(STALE_REFRESH_S)
            for d in self.devices:
                if d.lost:
                    self._mark_stale(d)
            for t in tasks:
                if t.done() and not t.cancelled() and t.exception() is not None:
                    log.error("device link crashed", exc_info=t.exception(), extra={"avatar": self.name})


_switch_users = 0
_switch_saved_s = 0.0


@contextlib.contextmanager
def _short_gil_switch():
    """:data:`SWITCH_INTERVAL_S` while any device source runs; the interpreter's own value after."""
    global _switch_users, _switch_saved_s
    if _switch_users == 0:
        _switch_saved_s = sys.getswitchinterval()
        sys.setswitchinterval(min(_switch_saved_s, SWITCH_INTERVAL_S))
    _switch_users += 1
    try:
        yield
    finally:
        _switch_users -= 1
        if _switch_users == 0:
            sys.setswitchinterval(_switch_saved_s)
