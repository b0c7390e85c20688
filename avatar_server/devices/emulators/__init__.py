"""Device emulators: each serial tracker's true protocol on the far side of a pseudo-terminal,
streaming at the device's rate from a recording or a synthetic motion (not pure: threads, ptys).

:class:`FastrakEmulator`, :class:`FlockEmulator`, :class:`LibertyEmulator` share
:class:`~.base.PtyEmulator`; :class:`~.host.SerialHost` is a minimal blocking host that runs a
driver's startup steps. ``python -m avatar_server.devices.emulators`` runs one (see runner).
"""

from .base import MotionSource, PtyEmulator, RecordingSource, Sent, SyntheticSource
from .fastrak import FastrakEmulator
from .flock import FlockEmulator
from .host import SerialHost
from .liberty import LibertyEmulator

EMULATORS = {"fastrak": FastrakEmulator, "flock": FlockEmulator, "liberty": LibertyEmulator}

__all__ = ["EMULATORS", "FastrakEmulator", "FlockEmulator", "LibertyEmulator", "MotionSource", "PtyEmulator",
           "RecordingSource", "Sent", "SerialHost", "SyntheticSource"]
