"""Recording every raw sensor sample received while serving (``record`` / ``[record]``).

A recording holds one wearer's four sensors (docs/recording-format.md), so the
session recorder keeps one :class:`~avatar_server.recording.format.RecordingWriter` per
avatar. With one avatar the file is the configured path; with several, or when the
path contains ``{avatar}``, each avatar gets its own file (``{avatar}`` replaced by its
name, else ``STEM.AVATAR.avrec`` beside the path). Every record is flushed as written
(a killed daemon leaves whole records); :meth:`SessionRecorder.tick` fsyncs at the
configured interval and :meth:`close` flushes, fsyncs and closes every file.

The samples carry the host-clock timestamps they arrived with, and the header the
body, mounts and floor the avatar was solved with, so ``avatar-server solve`` or a
replay source reproduces the session exactly.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from ..recording.format import RecordingHeader, RecordingWriter, SensorInfo
from ..sensors import SensorSample
from ..timestamps import utc_now_iso
from .config import RecordConfig
from .scene import Avatar

log = logging.getLogger("avatar_server.daemon.recorder")


def recording_path(cfg: RecordConfig, avatar: str, n_avatars: int) -> Path:
    """The file an avatar's samples go to (see the module docstring)."""
    p = cfg.path
    if "{avatar}" in str(p):
        return Path(str(p).replace("{avatar}", avatar))
    if n_avatars <= 1:
        return p
    return p.with_name(f"{p.stem}.{avatar}{p.suffix or '.avrec'}")


def header_for(avatar: Avatar) -> RecordingHeader:
    d = avatar.data
    return RecordingHeader(
        sensors=[SensorInfo(s.id, s.role, s.name) for s in d.sensors],
        body=avatar.cfg.body or d.body,
        mounts=dict(avatar.mounts),
        floor_y_m=avatar.floor_y_m,
        source={"kind": "avatar-server", "avatar": avatar.name, "from": d.label,
                "clock": "host monotonic seconds"},
        created_utc=utc_now_iso(),
    )


class SessionRecorder:
    def __init__(self, cfg: RecordConfig, clock=time.monotonic) -> None:
        self.cfg = cfg
        self.clock = clock
        self.writers: dict[int, RecordingWriter] = {}
        self.paths: dict[int, Path] = {}
        self._last_sync = clock()
        self.samples_written = 0

    def start(self, avatars: list[Avatar]) -> None:
        for a in avatars:
            self.add(a, len(avatars))

    def add(self, avatar: Avatar, n_avatars: int) -> None:
        path = recording_path(self.cfg, avatar.name, n_avatars)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.writers[avatar.id] = RecordingWriter.open(path, header_for(avatar))
        self.paths[avatar.id] = path
        log.info("recording", extra={"avatar": avatar.name, "path": str(path)})

    def remove(self, avatar_id: int) -> None:
        w = self.writers.pop(avatar_id, None)
        if w is not None:
            w.sync()
            w.close()

    def write(self, avatar_id: int, samples: list[SensorSample], raws: list[bytes | None]) -> None:
        w = self.writers.get(avatar_id)
        if w is None:
            return
        for s, r in zip(samples, raws, strict=True):
            w.write(s, r)
        self.samples_written += len(samples)
        if self.cfg.fsync_interval_s and self.clock() - self._last_sync >= self.cfg.fsync_interval_s:
            self.sync()

    def sync(self) -> None:
        for w in self.writers.values():
            w.sync()
        self._last_sync = self.clock()

    def close(self) -> None:
        for aid in list(self.writers):
            self.remove(aid)
