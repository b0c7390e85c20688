"""Tracker device protocols: pure parsers (bytes in, records out, resynchronising after
garbage), the startup command sequences, and the frame conversion at the driver edge.

Modules: :mod:`.common` (the record, frames, parser skeleton, magnetic filter),
:mod:`.fastrak`, :mod:`.flock`, :mod:`.liberty`, :mod:`.hydra`. Emulators that speak each
serial protocol on a pseudo-terminal live in :mod:`.emulators` (not pure: threads, ptys).
Byte layouts, scaling, frames, startup and resync rules: docs/devices.md.
"""

from .common import DeviceFrame, MagneticFilter, ParserCounters, Record, SampleFilter, Step, transmitter_frame
from .fastrak import FastrakConfig, FastrakParser
from .flock import FlockConfig, FlockParser
from .hydra import HydraParser, HydraReport
from .liberty import LibertyConfig, LibertyParser

__all__ = [
    "DeviceFrame", "FastrakConfig", "FastrakParser", "FlockConfig", "FlockParser", "HydraParser", "HydraReport",
    "LibertyConfig", "LibertyParser", "MagneticFilter", "ParserCounters", "Record", "SampleFilter", "Step",
    "transmitter_frame",
]
