"""Tracked sensors: roles, single samples and batched streams.

A sensor reports ``world_from_sensor``: its position (metres, world frame, Y up,
+Z forward) and orientation as a unit quaternion **(w, x, y, z)**. Timestamps are
seconds on the host's monotonic clock (or the recording's own clock).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class Role(IntEnum):
    """Which body segment a sensor is worn on. The values are wire ids."""

    HEAD = 0
    PELVIS = 1
    LEFT_HAND = 2
    RIGHT_HAND = 3

    @classmethod
    def parse(cls, text: str) -> Role:
        """Role from its name ("head", "left_hand", ...), case-insensitive."""
        try:
            return cls[text.strip().upper()]
        except KeyError:
            names = ", ".join(r.name.lower() for r in cls)
            raise ValueError(f"unknown sensor role {text!r}; expected one of {names}") from None

    @property
    def label(self) -> str:
        return self.name.lower()


ROLES: tuple[Role, ...] = tuple(Role)


@dataclass(frozen=True, slots=True)
class SensorSample:
    """One reading of one sensor.

    position_m: (3,) world position in metres.
    orientation_wxyz: (4,) unit quaternion (w, x, y, z), world_from_sensor.
    t_s: timestamp in seconds.
    valid: False when the device flagged the reading as bad (it is then not used).
    grip: 0..1 trigger/grip value for hand sensors that have one, else None.
    """

    role: Role
    position_m: np.ndarray
    orientation_wxyz: np.ndarray
    t_s: float
    valid: bool = True
    grip: float | None = None
    sensor_id: int = 0


@dataclass(slots=True)
class SensorFrames:
    """The four sensors over F frames (or F avatars), as arrays.

    position_m: (F, 4, 3); orientation_wxyz: (F, 4, 4) (w, x, y, z);
    valid: (F, 4) bool; t_s: (F,) seconds; grip: (F, 2) for (left, right) hands.
    The sensor axis is indexed by :class:`Role`.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    orientation_wxyz: np.ndarray
    valid: np.ndarray
    grip: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if self.grip is None:
            self.grip = np.zeros((n, 2))
        for name, shape in (("position_m", (n, 4, 3)), ("orientation_wxyz", (n, 4, 4)),
                            ("valid", (n, 4)), ("grip", (n, 2))):
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"SensorFrames.{name} has shape {arr.shape}, expected {shape}")

    def __len__(self) -> int:
        return len(self.t_s)

    def frame(self, i: int | slice) -> SensorFrames:
        """Frames i (a slice keeps the frame axis)."""
        if isinstance(i, int):
            i = slice(i, i + 1)
        return SensorFrames(self.t_s[i], self.position_m[i], self.orientation_wxyz[i],
                            self.valid[i], self.grip[i])
