"""Per-sensor samples as arrays, and frames of all four sensors built from them.

A recording holds one sample per record, each from one sensor, at that sensor's own
rate. :func:`frames_from_samples` puts them on one clock (sample-and-hold) so the
solvers can take :class:`~avatar_server.sensors.SensorFrames`.

Units and conventions as everywhere: metres, seconds, quaternions (w, x, y, z),
``world_from_sensor``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..sensors import Role, SensorFrames, SensorSample

_HAND_GRIP_COLUMN = {Role.LEFT_HAND: 0, Role.RIGHT_HAND: 1}


@dataclass(slots=True)
class SampleArrays:
    """N samples of any sensors, column-wise (the array view of a list of samples).

    t_s: (N,) float64 seconds. sensor_id: (N,) int64. role: (N,) int8, :class:`Role` values.
    position_m: (N, 3) float64 metres. orientation_wxyz: (N, 4) float64 (w, x, y, z).
    valid: (N,) bool. grip: (N,) float64, NaN where the sample had no grip value.
    """

    t_s: np.ndarray
    sensor_id: np.ndarray
    role: np.ndarray
    position_m: np.ndarray
    orientation_wxyz: np.ndarray
    valid: np.ndarray
    grip: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def from_samples(cls, samples: Sequence[SensorSample]) -> SampleArrays:
        n = len(samples)
        return cls(
            t_s=np.fromiter((s.t_s for s in samples), np.float64, n),
            sensor_id=np.fromiter((s.sensor_id for s in samples), np.int64, n),
            role=np.fromiter((int(s.role) for s in samples), np.int8, n),
            position_m=np.array([s.position_m for s in samples], np.float64).reshape(n, 3),
            orientation_wxyz=np.array([s.orientation_wxyz for s in samples], np.float64).reshape(n, 4),
            valid=np.fromiter((bool(s.valid) for s in samples), bool, n),
            grip=np.fromiter((np.nan if s.grip is None else s.grip for s in samples), np.float64, n),
        )

    def to_samples(self) -> list[SensorSample]:
        """One :class:`SensorSample` per row; its arrays are views into these arrays."""
        roles = [Role(r) for r in self.role.tolist()]
        grips = [None if g != g else g for g in self.grip.tolist()]  # NaN -> None
        return [
            SensorSample(role, self.position_m[i], self.orientation_wxyz[i], t, v, g, sid)
            for i, (role, t, v, g, sid) in enumerate(
                zip(roles, self.t_s.tolist(), self.valid.tolist(), grips, self.sensor_id.tolist(),
                    strict=True)
            )
        ]


def frames_from_samples(
    samples: Sequence[SensorSample] | SampleArrays, roles: Iterable[Role] = Role
) -> SensorFrames:
    """Frames of the four sensors on the clock of the sensor that reports most often.

    The frame times are the timestamps of the sensor (among ``roles``) with the most
    samples; on a tie pelvis wins, then the lower :class:`Role` value. For each frame
    time every role takes its latest sample at or before that time (sample-and-hold).
    A role is invalid before its first sample, while its latest sample is flagged
    invalid, and always when it is not in ``roles`` (position 0, identity orientation).
    grip (F, 2) is the (left, right) hand's latest grip, 0 when the sample has none.
    Samples need not be in time order.
    """
    a = samples if isinstance(samples, SampleArrays) else SampleArrays.from_samples(samples)
    wanted = sorted({Role(r) for r in roles})
    counts = {r: int(np.count_nonzero(a.role == r)) for r in wanted}
    present = [r for r in wanted if counts[r] > 0]
    if not present:
        return _empty_frames(0)
    clock = max(present, key=lambda r: (counts[r], r == Role.PELVIS, -int(r)))
    t_frames = np.sort(a.t_s[a.role == clock], kind="stable")
    out = _empty_frames(len(t_frames))
    out.t_s[:] = t_frames
    for r in present:
        rows = np.flatnonzero(a.role == r)
        rows = rows[np.argsort(a.t_s[rows], kind="stable")]
        k = np.searchsorted(a.t_s[rows], t_frames, side="right") - 1
        seen = k >= 0
        idx = rows[np.maximum(k, 0)]
        out.position_m[seen, r] = a.position_m[idx[seen]]
        out.orientation_wxyz[seen, r] = a.orientation_wxyz[idx[seen]]
        out.valid[:, r] = seen & a.valid[idx]
        if r in _HAND_GRIP_COLUMN:
            g = a.grip[idx]
            out.grip[:, _HAND_GRIP_COLUMN[r]] = np.where(seen & np.isfinite(g), g, 0.0)
    return out


def _empty_frames(n: int) -> SensorFrames:
    quat = np.zeros((n, 4, 4))
    quat[..., 0] = 1.0
    return SensorFrames(np.zeros(n), np.zeros((n, 4, 3)), quat, np.zeros((n, 4), bool), np.zeros((n, 2)))
