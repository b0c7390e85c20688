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
    good = _good(frames)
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


def _good(frames: SensorFrames) -> np.ndarray:
    """(..., 4) samples flagged valid, finite, and with a usable (not near zero) quaternion."""
    ori = frames.orientation_wxyz
    good = frames.valid & np.all(np.isfinite(frames.position_m), axis=-1) & np.all(np.isfinite(ori), axis=-1)
    with np.errstate(invalid="ignore", over="ignore"):
        return good & (np.sqrt(np.add.reduce(ori * ori, axis=-1)) > 1e-6)


@dataclass
class HeldSamples:
    """The last good sample of every sensor of B avatars, for a live (tick by tick) stream."""

    last: SensorFrames | None = None

    def reset(self) -> None:
        self.last = None

    def update(self, frames: SensorFrames) -> SensorFrames:
        """This tick's frames (B avatars) with every bad sample (flagged invalid, not finite,
        or a zero quaternion) replaced by the last good one of the same avatar's same
        sensor; ``valid`` of the result says which samples were this tick's own. Raises
        ValueError when a sensor has had no good sample yet (a live source waits for one
        good sample of every sensor before its first solve)."""
        good = _good(frames)
        last = self.last
        if last is None or len(last) != len(frames):
            if not good.all():
                b, r = np.argwhere(~good)[0]
                raise ValueError(f"avatar {b} of the batch: the {Role(int(r)).label} sensor has no valid sample yet")
            pos, ori = frames.position_m, frames.orientation_wxyz
            grip = np.nan_to_num(frames.grip)
        else:
            if good.all():
                pos, ori = frames.position_m, frames.orientation_wxyz
            else:
                pos = np.where(good[..., None], frames.position_m, last.position_m)
                ori = np.where(good[..., None], frames.orientation_wxyz, last.orientation_wxyz)
            grip = np.where(np.isfinite(frames.grip), frames.grip, last.grip)
        self.last = SensorFrames(frames.t_s, pos, ori, good, grip)
        return self.last
