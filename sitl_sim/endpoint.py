"""UDP endpoints of the SITL: per-vehicle sockets, the shared port, the GCS output.

Owns the sockets and moves bytes only. Each :class:`Link` is one socket with a
default destination (PX4 multi-vehicle convention: 127.0.0.1:14540+i) that
switches to whoever last sent it a packet, as PX4's UDP link does, but only for a
valid MAVLink frame (right CRC and, on a signed vehicle, a right signature; the
simulator's decoder judges): garbage, a bad CRC, an unsigned or wrongly signed frame
moves nothing, and a datagram moves it when it arrives (after the link's faults: a
lost one was never heard). A link serves
one vehicle or many (shared port, GCS); routing by system id is the
simulator's. Link faults (loss, latency, jitter) are applied here, per direction.
"""

from __future__ import annotations

import asyncio
import logging
import random
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Link", "LinkFault", "Receiver", "open_link"]

log = logging.getLogger(__name__)

Address = tuple[str, int]
MAX_DATAGRAM = 1400  # stay below a typical MTU, as PX4's UDP link does


@dataclass
class LinkFault:
    loss_fraction: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0

    @property
    def active(self) -> bool:
        return self.loss_fraction > 0 or self.latency_s > 0 or self.jitter_s > 0


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, link: Link) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str | object, ...]) -> None:
        port = addr[1]
        self.link._received(data, (str(addr[0]), port if isinstance(port, int) else 0))

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when nobody listens yet on the destination: normal for UDP.
        log.debug("udp error on %s: %s", self.link.name, exc)


# Decodes one datagram from addr; returns what delivers its packets, or None if it holds no
# valid frame (then its sender is nobody the vehicle should answer).
Receiver = Callable[[bytes, Address], Callable[[], None] | None]


class Link:
    """One UDP socket. ``on_datagram(data, addr)`` is called for each datagram that gets
    through the link's faults; its sender becomes the remote if it holds a valid frame."""

    def __init__(
        self,
        name: str,
        default_remote: Address | None,
        on_datagram: Receiver,
        rng: random.Random,
        time_scale: float = 1.0,
    ) -> None:
        self.name = name
        self.shared = False  # True when it carries several vehicles (shared port, GCS)
        self.remote = default_remote
        self.on_datagram = on_datagram
        self.fault = LinkFault()
        self.silent = False
        self.rng = rng
        self.time_scale = time_scale  # wall seconds per sim second, for latency
        self.transport: asyncio.DatagramTransport | None = None
        self.local_port = 0
        self.sent_datagrams = 0
        self.sent_bytes = 0
        self.received_datagrams = 0
        self.ignored_datagrams = 0  # arrived without a valid frame: dropped, remote unchanged
        self._pending: list[bytes] = []
        self._pending_len = 0

    def _received(self, data: bytes, addr: Address) -> None:
        if self.silent:
            return
        self.received_datagrams += 1
        if self.fault.active:
            if self.rng.random() < self.fault.loss_fraction:
                return
            delay = self._delay()
            if delay > 0:
                asyncio.get_running_loop().call_later(delay, self._arrived, data, addr)
                return
        self._arrived(data, addr)

    def _arrived(self, data: bytes, addr: Address) -> None:
        deliver = self.on_datagram(data, addr)
        if deliver is None:
            self.ignored_datagrams += 1
            return
        self.remote = addr  # before its packets are handled: their replies go to the sender
        deliver()

    def _delay(self) -> float:
        d = self.fault.latency_s + self.rng.uniform(0.0, self.fault.jitter_s)
        return d * self.time_scale

    def queue(self, frame: bytes) -> None:
        """Add a frame to the next datagram (flushed by ``flush`` or when full)."""
        if self._pending_len + len(frame) > MAX_DATAGRAM:
            self.flush()
        self._pending.append(frame)
        self._pending_len += len(frame)

    def flush(self) -> None:
        if not self._pending:
            return
        data = b"".join(self._pending)
        self._pending.clear()
        self._pending_len = 0
        self.send(data)

    def send(self, data: bytes) -> None:
        if self.silent or self.remote is None or self.transport is None:
            return
        if self.fault.active:
            if self.rng.random() < self.fault.loss_fraction:
                return
            delay = self._delay()
            if delay > 0:
                asyncio.get_running_loop().call_later(delay, self._send_now, data)
                return
        self._send_now(data)

    def _send_now(self, data: bytes) -> None:
        if self.transport is None or self.transport.is_closing() or self.remote is None:
            return
        self.transport.sendto(data, self.remote)
        self.sent_datagrams += 1
        self.sent_bytes += len(data)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None


async def open_link(link: Link, bind_host: str, bind_port: int = 0) -> Link:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _Protocol(link), local_addr=(bind_host, bind_port)
    )
    link.transport = transport
    link.local_port = int(transport.get_extra_info("sockname")[1])
    return link
