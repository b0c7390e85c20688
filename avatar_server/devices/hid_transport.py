"""The Razer Hydra over USB HID with hidapi: a :class:`~.transport.DeviceLink` whose reader
thread blocks in ``device.read(64, timeout_ms)`` (hidapi releases the GIL) and hands each
report, as ``bytes``, to the loop with ``call_soon_threadsafe`` (docs/style.md section 9).

Connecting: open the device (``path`` from the config, else the first interface-0 match of
0x1532:0x0300), then run the pure :class:`~.hydra.HydraModeSwitch`: listen ``listen_s``
for motion reports; if none came, send the motion-mode feature report and listen again,
until ``connect_timeout_s`` (then the attempt fails and the link backs off). On close a
controller that had to be switched is put back into gamepad mode.

``hidapi`` is imported lazily (``import hid``): the package installs and the serial
devices work without it. Tests pass ``opener``: a callable returning an object with
``read(size, timeout_ms) -> list[int]``, ``send_feature_report(data) -> int`` and
``close()`` (the hidapi ``hid.device`` surface we use, nothing more).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from ..errors import DeviceError
from .hydra import PRODUCT_ID, VENDOR_ID, HydraModeSwitch, HydraParser
from .transport import WATCHDOG_S, Backoff, DeviceLink, RecordsCallback, StateCallback

READ_TIMEOUT_MS = 50
REPORT_READ_SIZE = 64


def _hid_module():
    try:
        import hid
    except ImportError as e:  # pragma: no cover - depends on the machine
        raise DeviceError(f"the Razer Hydra needs hidapi (pip install hidapi): {e}") from None
    return hid


def list_hid_devices() -> list[dict]:
    """What hidapi enumerates (empty when hidapi is missing): path, vid, pid, names, interface."""
    try:
        hid = _hid_module()
    except DeviceError:
        return []
    out = []
    for d in hid.enumerate():
        path = d.get("path", b"")
        out.append({"path": path.decode("latin-1") if isinstance(path, bytes) else str(path),
                    "vid": d.get("vendor_id"), "pid": d.get("product_id"),
                    "manufacturer": d.get("manufacturer_string") or "", "product": d.get("product_string") or "",
                    "interface": d.get("interface_number"), "serial_number": d.get("serial_number") or ""})
    return out


def open_hydra(path: str | None = None) -> Any:
    """Open the Hydra's motion interface with hidapi (``path`` as listed by ``avatar-server devices``)."""
    hid = _hid_module()
    if path is None:
        matches = [d for d in hid.enumerate(VENDOR_ID, PRODUCT_ID) if d.get("interface_number") in (0, -1)]
        if not matches:
            raise DeviceError(f"no Razer Hydra ({VENDOR_ID:04x}:{PRODUCT_ID:04x}) found by hidapi")
        raw_path = matches[0]["path"]
    else:
        raw_path = path.encode("latin-1") if isinstance(path, str) else path
    dev = hid.device()
    try:
        dev.open_path(raw_path)
    except OSError as e:
        raise DeviceError(f"cannot open HID device {raw_path!r}: {e}") from None
    return dev


class HidLink(DeviceLink):
    """A Razer Hydra. ``on_records`` gets lists of :class:`~.hydra.HydraReport`."""

    def __init__(self, on_records: RecordsCallback, on_state: StateCallback | None = None, *,
                 path: str | None = None, opener: Callable[[], Any] | None = None, keep_raw: bool = False,
                 parser_factory: Callable[[], HydraParser] | None = None, listen_s: float = 1.0,
                 retry_s: float = 5.0, connect_timeout_s: float = 12.0, watchdog_s: float = WATCHDOG_S,
                 backoff: Backoff | None = None, name: str | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(name or f"hydra {path or 'auto'}", on_records, on_state, watchdog_s=watchdog_s,
                         backoff=backoff, clock=clock)
        self.path = path
        self.opener = opener or (lambda: open_hydra(path))
        self.keep_raw = keep_raw
        self.parser_factory = parser_factory or (lambda: HydraParser(keep_raw=keep_raw))
        self.listen_s, self.retry_s, self.connect_timeout_s = listen_s, retry_s, connect_timeout_s
        self.mode: HydraModeSwitch | None = None

    def _make_parser(self) -> HydraParser:
        return self.parser_factory()

    def _open(self) -> Any:
        return self.opener()

    def _read(self, handle: Any) -> bytes:
        data = handle.read(REPORT_READ_SIZE, READ_TIMEOUT_MS)
        return bytes(data) if data else b""

    def _close(self, handle: Any) -> None:
        if self.mode is not None:
            back = self.mode.on_exit()
            if back is not None:
                try:
                    handle.send_feature_report(back)
                except (OSError, ValueError):
                    pass
        handle.close()

    async def _send_feature(self, data: bytes) -> None:
        n = await asyncio.to_thread(self._handle.send_feature_report, data)
        if isinstance(n, int) and n < 0:
            raise DeviceError(f"{self.name}: the mode-switch feature report was refused")

    async def _startup(self, attempt: int) -> None:
        # Reports are parsed from the start (no command/reply phase): the first good one ends startup.
        self.mode = HydraModeSwitch(self.listen_s, self.retry_s)
        self._streaming = True
        seen = self.stats.records
        deadline = self.clock() + self.connect_timeout_s
        while self.stats.records == seen:
            self._raise_read_error()
            now = self.clock()
            if now >= deadline:
                raise DeviceError(f"{self.name}: no motion report within {self.connect_timeout_s:g} s "
                                  "(is the base station plugged in?)")
            send = self.mode.step(now, False)
            if send is not None:
                await self._send_feature(send)
            await asyncio.sleep(0.05)
        self.mode.step(self.clock(), True)
