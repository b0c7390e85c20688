"""Recordings of raw sensor samples: the versioned AVREC file format, CSV import, frames.

See docs/recording-format.md for the byte layout. Units: metres, seconds,
quaternions (w, x, y, z), ``world_from_sensor``, Y up, +Z forward.
"""

from .csv_import import read_sensor_csv, recording_from_csv
from .format import (
    FORMAT_VERSION,
    Recording,
    RecordingHeader,
    RecordingWarning,
    RecordingWriter,
    SensorInfo,
    decode_recording,
    encode_recording,
    read_recording,
    write_recording,
)
from .frames import SampleArrays, frames_from_samples

__all__ = [
    "FORMAT_VERSION",
    "Recording",
    "RecordingHeader",
    "RecordingWarning",
    "RecordingWriter",
    "SampleArrays",
    "SensorInfo",
    "decode_recording",
    "encode_recording",
    "frames_from_samples",
    "read_recording",
    "read_sensor_csv",
    "recording_from_csv",
    "write_recording",
]
