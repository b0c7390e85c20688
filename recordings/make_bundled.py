"""Regenerate the bundled recordings from the CMU clips in ../shared/mocap/dev.

    python recordings/make_bundled.py

Each recording holds only what a live session would: four synthesized sensor
streams, body dimensions, mounts and the floor (see docs/recording-format.md).
"""

from __future__ import annotations

from pathlib import Path

from avatar_server.convert import convert_file

HERE = Path(__file__).resolve().parent
CLIPS = HERE.parent.parent / "shared" / "mocap" / "dev"
BUNDLED = {
    "cmu_131_01.bvh": "cmu_131_01_walk_kneel.avrec",
    "cmu_139_16.bvh": "cmu_139_16_get_up.avrec",
    "cmu_75_17.bvh": "cmu_75_17_sit.avrec",
}

if __name__ == "__main__":
    for clip, out in BUNDLED.items():
        header, n = convert_file(CLIPS / clip, HERE / out)
        print(f"{out}: {n} samples")
