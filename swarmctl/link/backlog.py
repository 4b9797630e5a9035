"""Received bytes that wait while a control tick is due: the tick first, the backlog after it.

asyncio runs one read callback per ready socket in each pass of its event loop, and a
timer's task only after them. With 250 vehicles on ports of their own, a pass after a
busy moment holds hundreds of callbacks (about 0.1 ms each to decode and route), and a
tick due then started that much late: at 250 vehicles its p99 lateness was 15-30 ms of
a 50 ms period (docs/performance.md, "Receive backlog").

While ``gate()`` is True (the control loop sets it: its next deadline is less than a
margin away, or past), what arrives waits here in arrival order, about a microsecond
each, instead of being decoded. After the tick the loop calls :meth:`release`, and the
backlog is processed in the next event-loop pass, oldest first: all that waited at the
release, whatever the gate says (a loop whose ticks overrun, the next deadline already
past at each release, still reads every byte, one tick late), then what came after it
until the gate closes again. Once anything waits, everything that arrives queues behind it,
so each source's bytes are still processed in the order they came. Nothing else
changes: the same bytes reach the same code, some milliseconds later, as bytes that
sat in a socket's buffer during a tick always did. At most ``capacity`` wait: past
that the oldest is dropped and counted (``dropped``), as a full socket buffer would,
and ``report`` is told once.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable

from swarmctl.link.transport import Peer, Receiver, Transport

__all__ = ["ReceiveBacklog"]


class ReceiveBacklog:
    """``backlog = ReceiveBacklog(process)``: pass ``backlog.receive`` to the transports."""

    def __init__(self, process: Receiver, *, capacity: int = 20_000,
                 report: Callable[[str], None] | None = None) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.process = process
        self.report = report  # told once, at the first drop
        self.capacity = capacity
        self.gate: Callable[[], bool] | None = None  # True: hold what arrives
        self.deferred = 0   # chunks of bytes (datagrams, stream reads) that waited
        self.dropped = 0    # the oldest waiting, dropped at capacity
        self.most_waiting = 0
        self._items: deque[tuple[bytes, Peer, Transport]] = deque()
        self._owed = 0  # waiting at the last release: processed whatever the gate says
        self._scheduled = False

    def __len__(self) -> int:
        return len(self._items)

    def receive(self, data: bytes, peer: Peer, transport: Transport) -> None:
        """A transport's receiver: process ``data`` now, or queue it while the gate is closed."""
        items = self._items
        if not items and (self.gate is None or not self.gate()):
            self.process(data, peer, transport)
            return
        if len(items) >= self.capacity:
            items.popleft()
            self.dropped += 1
            if self.dropped == 1 and self.report is not None:
                self.report(f"receive backlog full ({self.capacity} waiting behind control ticks): "
                            "the oldest are dropped; the controller cannot keep up with its links")
        items.append((data, peer, transport))
        self.deferred += 1
        if len(items) > self.most_waiting:
            self.most_waiting = len(items)

    def release(self) -> None:
        """Process what waits in the event loop's next pass (the control loop, after a tick):
        all of it, then what arrives meanwhile while the gate is open."""
        self._owed = len(self._items)
        if self._items and not self._scheduled:
            self._scheduled = True
            asyncio.get_running_loop().call_soon(self._drain)

    def clear(self) -> None:
        self._items.clear()
        self._owed = 0

    def _drain(self) -> None:
        self._scheduled = False
        items, gate = self._items, self.gate
        while items:
            if self._owed > 0:
                self._owed -= 1
            elif gate is not None and gate():
                return  # a tick is due: it runs first, and releases the rest after it
            self.process(*items.popleft())
