"""``avatar-server devices`` (what pyserial and hidapi enumerate) and ``avatar-server emulate``
(a serial tracker on a pseudo-terminal, for trying a config without hardware). Not pure."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

KNOWN_USB = {
    (0x0F44, 0x0001): "Polhemus FASTRAK (firmware not loaded)", (0x0F44, 0x0002): "Polhemus FASTRAK",
    (0x0F44, 0x0003): "Polhemus FASTRAK 3", (0x0F44, 0xFF20): "Polhemus LIBERTY", (0x0F44, 0xFF12): "Polhemus LIBERTY",
    (0x0F44, 0xEF12): "Polhemus PATRIOT", (0x0F44, 0xEF20): "Polhemus PATRIOT HS", (0x1532, 0x0300): "Razer Hydra",
}


def _vendor_note(vid, pid) -> str:
    if vid is None:
        return ""
    return KNOWN_USB.get((vid, pid), "")


def cmd_devices(args: argparse.Namespace) -> int:
    from .hid_transport import list_hid_devices
    from .transport import list_serial_ports

    try:
        import hid  # noqa: F401

        hid_ok = True
    except ImportError:
        hid_ok = False
    serial_ports = list_serial_ports()
    hids = list_hid_devices()
    if args.json:
        print(json.dumps({"serial": serial_ports, "hid": hids, "hidapi": hid_ok}, indent=2))
        return 0
    print(f"serial ports (pyserial): {len(serial_ports)}")
    for p in serial_ports:
        ids = f" {p['vid']:04x}:{p['pid']:04x}" if p["vid"] is not None else ""
        note = _vendor_note(p["vid"], p["pid"])
        print(f"  {p['device']}  {p['description']}{ids}{'  <- ' + note if note else ''}")
    if not hid_ok:
        print("HID devices: hidapi is not installed (pip install hidapi)")
    else:
        print(f"HID devices (hidapi): {len(hids)}")
        for d in hids:
            note = _vendor_note(d["vid"], d["pid"])
            print(f"  {d['path']}  {d['vid']:04x}:{d['pid']:04x} {d['manufacturer']} {d['product']} "
                  f"interface {d['interface']}{'  <- ' + note if note else ''}")
    return 0


def _motion_source(path: str | None, bvh_scale: float | None):
    from .emulators import RecordingSource, SyntheticSource

    if path is None:
        return SyntheticSource()
    p = Path(path)
    if p.suffix.lower() == ".bvh":
        from ..daemon.config import SourceConfig
        from ..daemon.sources import load_source

        data = load_source(SourceConfig("bvh", p, bvh_scale=bvh_scale))
        return RecordingSource(SimpleNamespace(arrays=data.arrays))  # sensor id = role: stations 1..4 = H, P, LH, RH
    from ..recording.format import read_recording

    return RecordingSource(read_recording(p))


def cmd_emulate(args: argparse.Namespace) -> int:
    from .common import transmitter_frame
    from .emulators import EMULATORS

    source = _motion_source(args.source, args.bvh_scale)
    frame = transmitter_frame(origin_m=tuple(args.origin), turned_deg=args.turned_deg)
    kwargs = {"ert": True} if args.device == "flock" and args.ert else {}
    emu = EMULATORS[args.device](source, frame, **kwargs)
    done = threading.Event()
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, lambda *_: done.set())
    try:
        with emu:
            print(emu.port, flush=True)
            print(f"{args.device} emulator on {emu.port}: stations {list(source.stations)}, transmitter at "
                  f"{list(args.origin)} m; Ctrl-C stops", file=sys.stderr, flush=True)
            done.wait(args.seconds)
            print(f"sent {len(emu.sent)} records, {emu.overruns} overruns", file=sys.stderr)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def add_device_commands(sub) -> None:
    """Register ``devices`` and ``emulate`` on the top-level subparsers."""
    d = sub.add_parser("devices", help="list the serial ports and HID devices pyserial and hidapi see")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_devices)
    e = sub.add_parser("emulate", help="a FASTRAK, Flock of Birds or LIBERTY on a pseudo-terminal (prints its path)")
    e.add_argument("device", choices=("fastrak", "flock", "liberty"))
    e.add_argument("--from", dest="source", metavar="REC",
                   help="an .avrec recording or a .bvh clip (virtual actor) to play; default: synthetic motion")
    e.add_argument("--bvh-scale", type=float, default=None, help="metres per BVH unit (default: detected)")
    e.add_argument("--origin", type=float, nargs=3, default=(0.0, 2.2, 0.0), metavar=("X", "Y", "Z"),
                   help="the transmitter in our world, metres (default 2.2 m overhead: the lower hemisphere)")
    e.add_argument("--turned-deg", type=float, default=0.0, help="the transmitter's heading about +Y")
    e.add_argument("--ert", action="store_true", help="flock: extended range transmitter (144 in)")
    e.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    e.set_defaults(func=cmd_emulate)
