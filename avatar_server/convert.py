"""Turn a BVH clip or a sensor CSV into a recording (``avatar-server convert``).

From a BVH the recording holds only what a live session would have: the four
synthesized sensor streams, the body dimensions, the mounts and the floor,
never the clip's joints.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .calibration import calibrate_from_pose, typical_mounts
from .errors import UsageError
from .recording.csv_import import recording_from_csv
from .recording.format import RecordingHeader, SensorInfo, write_recording
from .recording.frames import frames_from_samples
from .sensors import Role, SensorSample
from .skeleton import BodyDimensions
from .timestamps import utc_now_iso

CREDITS = {
    "cmu_": ("The data used in this project was obtained from mocap.cs.cmu.edu. "
             "The database was created with funding from NSF EIA-0196217.", "CMU: free to use, not to resell"),
    "bandai": ("Copyright (c) 2022 Bandai Namco Research Inc., Bandai-Namco-Research-Motiondataset",
               "CC BY-NC 4.0"),
    "accad_": ("Motion capture data courtesy of the Motion Capture Lab of the Advanced Computing Center for "
               "the Arts and Design (ACCAD), The Ohio State University.", "CC BY 3.0"),
    "avatargovr_": ("MMVR dataset, ViRVIG group, Universitat Politecnica de Catalunya", "CC BY-NC-SA 4.0"),
}


def _credit(name: str) -> dict:
    for prefix, (credit, licence) in CREDITS.items():
        if name.startswith(prefix):
            return {"credit": credit, "licence": licence}
    return {}


def recording_from_bvh(path: Path, bvh_scale: float | None = None) -> tuple[RecordingHeader, list[SensorSample]]:
    """The sensor recording a live user would have made performing a BVH clip."""
    from .mocap.actor import actor_from_clip
    from .mocap.bvh import load_bvh

    clip = load_bvh(path, scale_to_m=bvh_scale)
    actor = actor_from_clip(clip, name=path.stem)
    f = actor.frames
    samples = [
        SensorSample(role, f.position_m[i, role].copy(), f.orientation_wxyz[i, role].copy(), float(f.t_s[i]),
                     True, None, int(role))
        for i in range(len(f)) for role in Role
    ]
    header = RecordingHeader(
        sensors=[SensorInfo(int(r), r, f"virtual {r.label} sensor") for r in Role],
        body=actor.body,
        mounts=actor.mounts,
        floor_y_m=actor.floor_y_m,
        source={"kind": "bvh", "path": path.name, "scheme": actor.truth.scheme,
                "frames_dropped_at_start": actor.truth.first_frame, **_credit(path.name)},
    )
    return header, samples


def convert_file(input_path: Path, output_path: Path, *, bvh_scale: float | None = None,
                 position_unit: str = "m", quat_order: str = "wxyz", height_m: float | None = None,
                 calibration_s: float | None = None) -> tuple[RecordingHeader, int]:
    """Convert ``input_path`` (.bvh or .csv) into a recording at ``output_path``."""
    suffix = input_path.suffix.lower()
    if not input_path.is_file():
        raise UsageError(f"{input_path}: no such file")
    if suffix == ".bvh":
        header, samples = recording_from_bvh(input_path, bvh_scale)
    elif suffix == ".csv":
        body = BodyDimensions(height=height_m) if height_m else BodyDimensions()
        header, samples = recording_from_csv(input_path, body, None, position_unit=position_unit,
                                             quat_order=quat_order)
        if calibration_s:
            t0 = samples[0].t_s
            cal = [s for s in samples if s.t_s - t0 <= calibration_s]
            frames = frames_from_samples(cal)
            frames = frames.frame(slice(int(np.argmax(frames.valid.all(axis=1))), None))
            calib = calibrate_from_pose(frames, header.body, header.floor_y_m)
            header.body = calib.skeleton.dims
            header.mounts = calib.mounts
            header.calibration = cal
        else:
            header.mounts = typical_mounts()
    else:
        raise UsageError(f"{input_path}: expected a .bvh or .csv file, not {suffix or 'no extension'}")
    header.created_utc = utc_now_iso()
    output_path.parent.mkdir(parents=True, exist_ok=True)
    write_recording(output_path, header, samples)
    return header, len(samples)
