"""Run one emulator on a pty until interrupted: prints the port to open.

    python -m avatar_server.devices.emulators fastrak recordings/cmu_75_17_sit.avrec
    python -m avatar_server.devices.emulators flock --synthetic --ert

The transmitter is placed at ``--origin`` (our world frame, metres; default 2.2 m overhead,
so the sensors are in its lower (+Z) hemisphere). Then point a driver (or ``screen``) at the
printed path; ``--seconds`` stops after a while.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from ...recording.format import read_recording
from ..common import transmitter_frame
from . import EMULATORS
from .base import RecordingSource, SyntheticSource


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m avatar_server.devices.emulators", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("device", choices=sorted(EMULATORS))
    ap.add_argument("recording", nargs="?", help="an .avrec to play (default: synthetic motion)")
    ap.add_argument("--synthetic", action="store_true", help="synthetic motion even if a recording is given")
    ap.add_argument("--origin", type=float, nargs=3, default=(0.0, 2.2, 0.0), metavar=("X", "Y", "Z"))
    ap.add_argument("--ert", action="store_true", help="flock: extended range transmitter (144 in)")
    ap.add_argument("--seconds", type=float, default=None)
    args = ap.parse_args(argv)
    source = (SyntheticSource() if args.synthetic or not args.recording
              else RecordingSource(read_recording(args.recording)))
    frame = transmitter_frame(origin_m=args.origin)
    kwargs = {"ert": True} if args.device == "flock" and args.ert else {}
    emu = EMULATORS[args.device](source, frame, **kwargs)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with emu:
        print(f"{args.device} emulator on {emu.port} (stations {list(source.stations)})", flush=True)
        done.wait(args.seconds)
        print(f"sent {len(emu.sent)} records, {emu.overruns} overruns", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
