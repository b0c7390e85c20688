"""The broadcaster's direct path (clients that kept up are written at publish, without
waking their send task) and events ordered with frames."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest
from websockets.frames import Frame, Opcode

from avatar_server.daemon.broadcast import MAX_QUEUED_EVENTS, Broadcaster, ClientTooSlow, DirectSend
from avatar_server.daemon.metrics import Metrics
from avatar_server.daemon.server import binary_frame
from avatar_server.wire.codec import assemble_frame_message as assemble

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_daemon_scene import _ticks  # noqa: E402


class Peer:
    """One fake client: what its task awaited (``sent``) and what went direct (``written``)."""

    def __init__(self, ready: bool | None) -> None:
        self.sent: list[bytes] = []
        self.written: list[bytes] = []
        self.order: list[bytes] = []  # both, in the order they reached the socket
        self.is_ready = ready
        self.gate: asyncio.Event | None = None  # set: the task's send blocks until it opens

    async def send(self, msg: bytes) -> None:
        self.sent.append(msg)
        self.order.append(msg)
        if self.gate is not None:
            await self.gate.wait()

    def write(self, msg: bytes) -> None:
        self.written.append(msg)
        self.order.append(msg)

    def direct(self) -> DirectSend | None:
        return None if self.is_ready is None else DirectSend(lambda: self.is_ready, self.write)


async def settle() -> None:
    for _ in range(5):
        await asyncio.sleep(0)


def test_clients_that_kept_up_are_written_at_publish_and_the_rest_by_their_tasks():
    ticks = _ticks(3)

    async def main():
        b = Broadcaster(assemble, Metrics())
        fast, backed_up, plain = Peer(True), Peer(False), Peer(None)
        clients = [b.add(p.send, direct=p.direct()) for p in (fast, backed_up, plain)]
        b.publish(ticks[0])
        # synchronously, before any task ran: only the client that kept up has its frame
        assert fast.written == [assemble(1, 0.0, [f.section.key for f in ticks[0].frames])]
        assert clients[0].stats.frames_sent == 1 and backed_up.sent == [] and plain.sent == []
        await settle()
        assert backed_up.sent == plain.sent == fast.written and fast.sent == []
        backed_up.is_ready = True  # its socket drained: from now on it goes direct too
        b.publish(ticks[1])
        want = assemble(2, 1.0, [f.section.delta for f in ticks[1].frames])
        assert fast.written[-1] == backed_up.written[-1] == want
        assert fast.written[-1] is backed_up.written[-1]  # assembled once, shared
        await settle()
        assert plain.sent[-1] == want and fast.sent == [] and len(backed_up.sent) == 1
        assert all(c.stats.frames_sent == 2 and c.stats.drops == 0 for c in clients)
        assert b.metrics.frames_sent == 6 and b.metrics.latency_s.n == 6
        for c in clients:
            await b.remove(c)

    asyncio.run(main())


def test_a_client_whose_task_is_still_sending_gets_its_next_frame_from_the_task_in_order():
    ticks = _ticks(3)

    async def main():
        b = Broadcaster(assemble, Metrics())
        p = Peer(False)
        c = b.add(p.send, direct=p.direct())
        p.gate = asyncio.Event()
        b.publish(ticks[0])
        await settle()  # the task is now inside its send, blocked
        assert c.sending and len(p.sent) == 1
        p.is_ready = True  # the socket looks free, but a direct write would overtake the task's frame
        b.publish(ticks[1])
        b.publish(ticks[2])
        assert p.written == []
        p.gate.set()
        await settle()
        assert p.written == [] and len(p.sent) == 2  # ticks[1] replaced by ticks[2] in the slot
        assert c.stats.drops == 2
        b.publish(_ticks(4)[3])  # idle again: direct
        assert len(p.written) == 1
        await b.remove(c)

    asyncio.run(main())


def test_events_reach_every_client_before_the_frames_published_after_them():
    ticks = _ticks(3)
    event1, event2 = b"\x92\x02\x01", b"\x92\x02\x02"

    async def main():
        b = Broadcaster(assemble, Metrics())
        fast, backed_up, plain = Peer(True), Peer(False), Peer(None)
        for p in (fast, backed_up, plain):
            b.add(p.send, direct=p.direct())
        b.publish(ticks[0])
        await settle()
        b.tell(event1)
        backed_up.is_ready = True  # free now, but its event still waits in the queue
        b.publish(ticks[1])
        assert fast.order[-2:] == [event1, fast.written[-1]]
        assert backed_up.order[-1] != event1  # the frame did not overtake the queued event
        await settle()
        for p in (fast, backed_up, plain):
            assert p.order[1] == event1 and len(p.order) == 3, p.order
        b.tell(event2)
        b.publish(ticks[2])
        await settle()
        for p in (fast, backed_up, plain):
            assert p.order[3] == event2 and len(p.order) == 5
        assert fast.sent == [] and backed_up.written[-2:] == [event2, backed_up.order[-1]]
        for c in list(b.clients.values()):
            await b.remove(c)

    asyncio.run(main())


def test_a_client_that_reads_nothing_is_cut_off_after_max_queued_events():
    async def main():
        b = Broadcaster(assemble, Metrics())
        stuck, ok = Peer(None), Peer(True)
        stuck.gate = asyncio.Event()  # never opens
        errors = []
        c_stuck = b.add(stuck.send, on_error=lambda c, e: errors.append((c.id, e)))
        c_ok = b.add(ok.send, direct=ok.direct())
        for i in range(MAX_QUEUED_EVENTS + 2):
            b.tell(bytes([0x92, 0x02, i % 128]))
            await asyncio.sleep(0)
        assert len(errors) == 1 and errors[0][0] == c_stuck.id and isinstance(errors[0][1], ClientTooSlow)
        assert c_stuck.id not in b.clients and c_ok.id in b.clients
        assert len(ok.written) == MAX_QUEUED_EVENTS + 2
        await settle()
        assert c_stuck.task.cancelled()
        await b.remove(c_stuck)
        await b.remove(c_ok)

    asyncio.run(main())


@pytest.mark.parametrize("n", [0, 1, 125, 126, 127, 65535, 65536, 70000])
def test_a_directly_written_frame_is_the_frame_websockets_would_send(n):
    data = bytes(range(256)) * (n // 256) + bytes(n % 256)
    assert binary_frame(data) == Frame(Opcode.BINARY, data).serialize(mask=False)
