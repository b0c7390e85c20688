"""Sensor input hygiene shared by the solvers: invalid or non-finite samples are
replaced by the last good one of the same sensor, never fed to the math."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..sensors import Role, SensorFrames


def hold_invalid(frames: SensorFrames) -> SensorFrames:
    """Replace invalid or non-finite samples by the last good one of the same sensor
    (before the first good one, by the first good one). Raises ValueError when a
    sensor never has a good sample."""
    pos = frames.position_m.copy()
    ori = frames.orientation_wxyz.copy()
    good = frames.valid & np.all(np.isfinite(pos), axis=-1) & np.all(np.isfinite(ori), axis=-1)
    good &= np.linalg.norm(np.nan_to_num(ori), axis=-1) > 1e-6
    n = len(frames)
    for r in Role:
        g = good[:, r]
        if g.all():
            continue
        if not g.any():
            raise ValueError(f"the {r.label} sensor has no valid sample")
        idx = np.where(g, np.arange(n), -1)
        idx = np.maximum.accumulate(idx)
        idx[idx < 0] = np.argmax(g)
        pos[:, r] = pos[idx, r]
        ori[:, r] = ori[idx, r]
    return SensorFrames(frames.t_s, pos, ori, good, np.nan_to_num(frames.grip))


def _merge_valid(new: SensorFrames, last: SensorFrames) -> SensorFrames:
    """Per sensor: the new sample where it is good, else the last good one."""
    good = new.valid & np.all(np.isfinite(new.position_m), axis=-1) & np.all(np.isfinite(new.orientation_wxyz), axis=-1)
    pos = np.where(good[..., None], new.position_m, last.position_m)
    ori = np.where(good[..., None], new.orientation_wxyz, last.orientation_wxyz)
    grip = np.where(np.isfinite(new.grip), new.grip, last.grip)
    return SensorFrames(new.t_s, pos, ori, np.ones_like(new.valid), grip)


@dataclass
class HeldSamples:
    """The last good sample of every sensor of B avatars, for a live (tick by tick) stream."""

    last: SensorFrames | None = None

    def reset(self) -> None:
        self.last = None

    def update(self, frames: SensorFrames) -> SensorFrames:
        """This tick's frames with every bad sample replaced by that sensor's last good one."""
        if self.last is not None and len(self.last) == len(frames):
            frames = _merge_valid(frames, self.last)
            # merged samples are finite (the last ones were held): what hold_invalid would
            # still replace is a (near) zero quaternion; without one it changes nothing
            ori = frames.orientation_wxyz
            good = np.sqrt(np.add.reduce(ori * ori, axis=-1)) > 1e-6
            if good.all():
                self.last = SensorFrames(frames.t_s, frames.position_m, ori, good, frames.grip)
                return self.last
        self.last = hold_invalid(frames)
        return self.last
