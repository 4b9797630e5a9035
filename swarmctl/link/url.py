"""Connection URLs for vehicle links, pymavlink/MAVSDK style.

Accepted forms::

    udpin://HOST:PORT     listen on HOST:PORT (HOST may be empty = all interfaces)
    udp://HOST:PORT       same as udpin (MAVSDK's spelling)
    udpout://HOST:PORT    send to HOST:PORT from an ephemeral local port
    tcp://HOST:PORT       connect to a TCP server (e.g. a SITL's TCP port)
    tcpin://HOST:PORT     accept TCP connections (each connection is one peer)
    serial:///dev/ttyUSB0:57600   or   serial:///dev/ttyUSB0?baud=57600

Parsing is pure (no sockets); the mission validator and the network share it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

__all__ = ["Endpoint", "UrlError", "parse_url"]

Scheme = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]


class UrlError(ValueError):
    """A connection URL that cannot be used; the message says why."""


@dataclass(frozen=True)
class Endpoint:
    scheme: Scheme
    host: str  # for serial: the device path
    port: int  # for serial: the baud rate

    @cached_property
    def key(self) -> str:
        """Canonical text: two vehicles whose keys match share one transport."""
        return f"{self.scheme}://{self.host}:{self.port}"


def _host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port_text = rest.rpartition(":")
    if not sep:
        raise UrlError(f"{url!r}: expected HOST:PORT after the scheme")
    try:
        port = int(port_text)
    except ValueError:
        raise UrlError(f"{url!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise UrlError(f"{url!r}: port {port} out of range 0..65535")
    return host.strip("[]"), port


def parse_url(url: str) -> Endpoint:
    """Parse a connection URL; ``UrlError`` (a ValueError) with a one-line reason otherwise."""
    if not isinstance(url, str) or "://" not in url:
        raise UrlError(f"{url!r}: expected SCHEME://..., e.g. udpin://0.0.0.0:14540")
    scheme, rest = url.split("://", 1)
    scheme = scheme.lower()
    if scheme in ("udpin", "udp"):
        host, port = _host_port(rest, url)
        return Endpoint("udpin", host or "0.0.0.0", port)
    if scheme == "udpout":
        host, port = _host_port(rest, url)
        if not host or port == 0:
            raise UrlError(f"{url!r}: udpout needs a destination host and a non-zero port")
        return Endpoint("udpout", host, port)
    if scheme == "tcp":
        host, port = _host_port(rest, url)
        if not host or port == 0:
            raise UrlError(f"{url!r}: tcp needs a host and a non-zero port")
        return Endpoint("tcp", host, port)
    if scheme == "tcpin":
        host, port = _host_port(rest, url)
        return Endpoint("tcpin", host or "0.0.0.0", port)
    if scheme == "serial":
        device, baud_text = rest, "57600"
        if "?baud=" in rest:
            device, baud_text = rest.split("?baud=", 1)
        elif ":" in rest:
            device, baud_text = rest.rsplit(":", 1)
        if not device:
            raise UrlError(f"{url!r}: serial needs a device path")
        try:
            baud = int(baud_text)
        except ValueError:
            raise UrlError(f"{url!r}: baud rate {baud_text!r} is not a number") from None
        if baud <= 0:
            raise UrlError(f"{url!r}: baud rate must be > 0")
        return Endpoint("serial", device, baud)
    raise UrlError(f"{url!r}: unknown scheme {scheme!r} (udpin, udpout, udp, tcp, tcpin, serial)")
