"""A minimal blocking serial host: opens a port (a pty slave or a real tty) raw 8N1 with plain
``os`` + ``termios``, runs a driver's startup :class:`~..common.Step` list, and reads.

Used by the tests and the emulator runner; the daemon's asyncio transport does the same
with pyserial. ``time_scale`` shrinks every wait (an emulator answers at once).
"""

from __future__ import annotations

import fcntl
import os
import select
import struct
import termios
import time
import tty
from collections.abc import Iterable

from ...errors import DeviceError
from ..common import Step

_BAUD = {9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400, 57600: termios.B57600,
         115200: termios.B115200}


class SerialHost:
    def __init__(self, port: str, baud: int = 115200) -> None:
        self.port = port
        self.fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        attrs = termios.tcgetattr(self.fd)
        attrs[2] = (attrs[2] & ~(termios.PARENB | termios.CSTOPB | termios.CSIZE | termios.CRTSCTS)) \
            | termios.CS8 | termios.CLOCAL | termios.CREAD
        attrs[4] = attrs[5] = _BAUD.get(baud, termios.B115200)
        termios.tcsetattr(self.fd, termios.TCSANOW, attrs)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> SerialHost:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            select.select([], [self.fd], [], 1.0)
            try:
                view = view[os.write(self.fd, view):]
            except BlockingIOError:
                pass

    def flush_input(self) -> None:
        termios.tcflush(self.fd, termios.TCIFLUSH)
        while self.read_available(0.0):
            pass

    def read_available(self, timeout_s: float = 0.0) -> bytes:
        r, _, _ = select.select([self.fd], [], [], timeout_s)
        if not r:
            return b""
        try:
            return os.read(self.fd, 65536)
        except (BlockingIOError, OSError):
            return b""

    def read_exactly(self, n: int, timeout_s: float) -> bytes:
        out = bytearray()
        deadline = time.monotonic() + timeout_s
        while len(out) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            r, _, _ = select.select([self.fd], [], [], left)
            if r:
                try:
                    out += os.read(self.fd, n - len(out))
                except (BlockingIOError, OSError):
                    pass
        return bytes(out)

    def set_rts(self, on: bool) -> bool:
        """Best effort: a pty has no modem-control lines (returns False)."""
        try:
            fcntl.ioctl(self.fd, termios.TIOCMBIS if on else termios.TIOCMBIC, struct.pack("I", termios.TIOCM_RTS))
            return True
        except OSError:
            return False

    def run(self, steps: Iterable[Step], time_scale: float = 1.0, reply_margin_s: float = 1.0) -> list[bytes]:
        """Execute the steps in order; raise DeviceError when a reply is short or fails its check.
        Returns the replies read."""
        replies = []
        for step in steps:
            if step.rts is not None:
                self.set_rts(step.rts)
            if step.flush_before:
                self.flush_input()
            if step.send:
                self.write(step.send)
            if step.reply_len:
                reply = self.read_exactly(step.reply_len, step.wait_s * time_scale + reply_margin_s)
                if len(reply) != step.reply_len or (step.check is not None and not step.check(reply)):
                    raise DeviceError(f"{self.port}: {step.note or step.send!r}: expected {step.reply_len} "
                                      f"bytes, got {len(reply)}: {reply[:64]!r}")
                replies.append(reply)
            elif step.wait_s:
                time.sleep(step.wait_s * time_scale)
            if step.flush_after:
                self.flush_input()
        return replies
