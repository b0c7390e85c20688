"""A daemon in a background thread with its own event loop, as another process would run it
(tests that drive it from synchronous code: the Python client's and the browser's).

The server object is there for white-box checks (``srv.loop.observers``, ``srv.scene``);
``close()`` stops it gracefully, and a new ``Daemon`` may then take the same port.
"""

from __future__ import annotations

import asyncio
import threading

from avatar_server.daemon.config import Config
from avatar_server.daemon.server import running


class Daemon:
    """A daemon running in a background thread: port, the server object, call(fn) on its loop."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="daemon", daemon=True)

    def _run(self) -> None:
        async def serve():
            async with running(self.config) as srv:
                self.srv, self.loop, self.stop = srv, asyncio.get_running_loop(), asyncio.Event()
                self.ready.set()
                await self.stop.wait()

        try:
            asyncio.run(serve())
        except BaseException as e:  # noqa: BLE001 - reported to the test thread
            self.error = e
            self.ready.set()

    def start(self) -> Daemon:
        self.thread.start()
        assert self.ready.wait(60), "the daemon did not start"
        if self.error is not None:
            raise self.error
        return self

    def call(self, fn, *args):
        """Run fn(*args) on the daemon's loop thread and wait for it."""
        done = threading.Event()
        self.loop.call_soon_threadsafe(lambda: (fn(*args), done.set()))
        assert done.wait(5)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(15)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.srv.port}"
