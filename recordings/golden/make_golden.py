"""Generate the golden recording files beside this script (see docs/recording-format.md).

    python recordings/golden/make_golden.py            # write the files
    python recordings/golden/make_golden.py --check    # fail if a file would change
    python recordings/golden/make_golden.py --hexdump v1-minimal.avrec

Each ``vN-*.json`` holds the decoded content (header map, samples); its ``.avrec`` is
encoded *from that JSON*, so re-encoding the JSON must give the same bytes. Golden
files of a released version never change: a format change is a new version with new
files, and the old files stay to pin what older builds wrote.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import msgpack
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from avatar_server.calibration import typical_mounts  # noqa: E402
from avatar_server.recording.format import (  # noqa: E402
    KIND_HEADER,
    MAGIC,
    RecordingHeader,
    SensorInfo,
    encode_frame,
    encode_recording,
)
from avatar_server.sensors import Role, SensorSample  # noqa: E402
from avatar_server.skeleton import BodyDimensions  # noqa: E402

CREATED = "2024-06-01T12:00:00.000Z"


def sample_to_json(s: SensorSample, raw: bytes | None) -> dict:
    return {
        "t_s": float(s.t_s), "sensor_id": int(s.sensor_id), "role": s.role.label, "valid": bool(s.valid),
        "position_m": [float(v) for v in s.position_m],
        "orientation_wxyz": [float(v) for v in s.orientation_wxyz],
        "grip": s.grip, "raw_hex": None if raw is None else raw.hex(),
    }


def sample_from_json(d: dict) -> tuple[SensorSample, bytes | None]:
    s = SensorSample(Role.parse(d["role"]), np.array(d["position_m"]), np.array(d["orientation_wxyz"]),
                     d["t_s"], d["valid"], d["grip"], d["sensor_id"])
    return s, None if d["raw_hex"] is None else bytes.fromhex(d["raw_hex"])


def content_to_bytes(content: dict) -> bytes:
    """The .avrec bytes for a golden JSON content dict."""
    header = RecordingHeader.from_dict(content["header"])
    pairs = [sample_from_json(d) for d in content["samples"]]
    return encode_recording(header, [s for s, _ in pairs], [r for _, r in pairs])


def _unit(q) -> list[float]:
    q = np.asarray(q, dtype=float)
    return (q / np.linalg.norm(q)).tolist()


def small() -> dict:
    """All four roles at different rates, an invalid sample, grips, raw bytes, mounts, calibration."""
    ids = {Role.HEAD: 1, Role.PELVIS: 2, Role.LEFT_HAND: 3, Role.RIGHT_HAND: 4}
    names = {Role.HEAD: "hmd", Role.PELVIS: "pelvis tracker", Role.LEFT_HAND: "left controller",
             Role.RIGHT_HAND: "right controller"}
    rest = {Role.HEAD: [0.0, 1.60, 0.10], Role.PELVIS: [0.0, 1.00, -0.12],
            Role.LEFT_HAND: [0.22, 0.80, 0.0], Role.RIGHT_HAND: [-0.22, 0.80, 0.0]}
    calibration = [SensorSample(r, np.array(rest[r]), np.array([1.0, 0.0, 0.0, 0.0]), 0.0, True, None, ids[r])
                   for r in Role]
    header = RecordingHeader(
        sensors=[SensorInfo(ids[r], r, names[r]) for r in Role],
        body=BodyDimensions(height=1.75, upper_arm=0.29, forearm=0.26),
        mounts=typical_mounts(),
        calibration=calibration,
        floor_y_m=0.0,
        source={"kind": "synthetic", "description": "golden file for recording format version 1",
                "credit": "made by recordings/golden/make_golden.py; public domain (CC0)"},
        created_utc=CREATED,
        extra={"note": "head at 90 Hz, hands at 60 Hz, pelvis at 30 Hz"},
    )
    samples: list[tuple[SensorSample, bytes | None]] = []
    for role, rate, n in ((Role.HEAD, 90.0, 4), (Role.LEFT_HAND, 60.0, 3), (Role.RIGHT_HAND, 60.0, 3),
                          (Role.PELVIS, 30.0, 2)):
        for k in range(n):
            t = 1.0 + k / rate
            pos = np.array(rest[role]) + [0.01 * k, 0.0, 0.02 * k]
            quat = _unit([1.0, 0.0, 0.05 * k, 0.0])
            grip = round(0.25 * k, 2) if role in (Role.LEFT_HAND, Role.RIGHT_HAND) else None
            valid = not (role == Role.RIGHT_HAND and k == 1)
            raw = bytes([0xC1, 0x01, k]) if role == Role.HEAD and k == 0 else None
            samples.append((SensorSample(role, pos, np.array(quat), t, valid, grip, ids[role]), raw))
    samples.sort(key=lambda p: p[0].t_s)
    return {"header": header.to_dict(), "samples": [sample_to_json(s, r) for s, r in samples],
            "warnings": [], "dropped_bytes": 0}


def minimal() -> dict:
    """One head sensor, one sample: the worked example in docs/recording-format.md."""
    header = RecordingHeader(sensors=[SensorInfo(0, Role.HEAD, "")], created_utc=CREATED)
    s = SensorSample(Role.HEAD, np.array([0.0, 1.5, 0.25]), np.array([1.0, 0.0, 0.0, 0.0]), 0.5)
    return {"header": header.to_dict(), "samples": [sample_to_json(s, None)],
            "warnings": [], "dropped_bytes": 0}


def unsupported_version() -> bytes:
    """A version-99 file: every reader of version 1 must reject it by its version byte."""
    header = RecordingHeader(sensors=[SensorInfo(0, Role.HEAD, "")], created_utc=CREATED).to_dict()
    header["format_version"] = 99
    return MAGIC + bytes([99]) + encode_frame(KIND_HEADER, msgpack.packb(header, use_bin_type=True))


def golden_files() -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    for stem, content in (("v1-small", small()), ("v1-minimal", minimal())):
        out[f"{stem}.json"] = (json.dumps(content, indent=1) + "\n").encode()
        out[f"{stem}.avrec"] = content_to_bytes(json.loads(out[f"{stem}.json"]))
    out["v99-unsupported.avrec"] = unsupported_version()
    return out


def hexdump(data: bytes) -> str:
    rows = (data[i:i + 16] for i in range(0, len(data), 16))
    return "\n".join(f"{16 * n:04x}  " + " ".join(f"{b:02x}" for b in row) for n, row in enumerate(rows))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare with the files on disk, write nothing")
    ap.add_argument("--hexdump", metavar="FILE", help="print a golden file as hex (for the docs)")
    args = ap.parse_args()
    if args.hexdump:
        print(hexdump((HERE / args.hexdump).read_bytes()))
        return 0
    changed = []
    for name, data in golden_files().items():
        path = HERE / name
        if path.exists() and path.read_bytes() == data:
            continue
        changed.append(name)
        if not args.check:
            path.write_bytes(data)
    print(("would change: " if args.check else "wrote: ") + (", ".join(changed) or "nothing"))
    return 1 if args.check and changed else 0


if __name__ == "__main__":
    sys.exit(main())
