"""Connection URLs for vehicle links, pymavlink/MAVSDK style: the one parser.

Accepted forms::

    udpin://HOST:PORT     listen on HOST:PORT (HOST may be empty = all interfaces)
    udp://HOST:PORT       same as udpin (MAVSDK's spelling)
    udpout://HOST:PORT    send to HOST:PORT from an ephemeral local port
    tcp://HOST:PORT       connect to a TCP server (e.g. a SITL's TCP port); tcpout:// too
    tcpin://HOST:PORT     accept TCP connections (each connection is one peer)
    serial:///dev/ttyUSB0:57600   or   serial:///dev/ttyUSB0?baud=57600   (default 57600)

HOST is a name, an IPv4 address or an IPv6 address in brackets (``[::1]``); scheme
and host are lower-cased. Parsing is pure (no sockets). The mission validator
(``swarmctl.mission``, i.e. ``swarmctl check``) and the link layer (``swarmctl.link``,
at fly time) both call :func:`parse_url`, so a URL that passes ``check`` opens the
same way at fly time and one that would fail there fails ``check`` with the same
message. The one difference is port 0 ("any free port") on a listening scheme: the
link layer accepts it, a mission does not (``allow_port_zero=False``), since no
vehicle could find that port.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

from swarmctl.schema import show

__all__ = [
    "DEFAULT_SERIAL_BAUD",
    "SCHEMES",
    "Endpoint",
    "Scheme",
    "UrlError",
    "is_loopback_host",
    "parse_url",
]

Scheme = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]
SCHEMES: tuple[Scheme, ...] = ("udpin", "udpout", "tcp", "tcpin", "serial")
DEFAULT_SERIAL_BAUD = 57600

_ALIASES = {"udp": "udpin", "tcpout": "tcp"}
_LISTENING = ("udpin", "tcpin")
# (short: the error line also names the file, the field and the URL)
_FORMS = "udpin, udp, udpout, tcp or tcpin://HOST:PORT, or serial:///dev/DEVICE[:BAUD]"
# HOST[:PORT] with HOST a bracketed IPv6 address or a name/IPv4 address without ':', '/',
# brackets or blanks; the port is checked separately so the message can say what is wrong.
_NETLOC = re.compile(r"(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[^:/\[\]\s]*))(?::(?P<port>[^:]*))?")
_DIGITS = re.compile(r"[0-9]+")


class UrlError(ValueError):
    """A connection URL that cannot be used; ``reason`` says why, ``str()`` adds the URL."""

    def __init__(self, url: object, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"{show(url)}: {reason}")


@dataclass(frozen=True)
class Endpoint:
    scheme: Scheme
    host: str  # for serial: the device path; an IPv6 address without brackets
    port: int  # for serial: the baud rate

    @cached_property
    def key(self) -> str:
        """Canonical URL text (parses back to this endpoint); equal keys share one transport."""
        host = f"[{self.host}]" if self.scheme != "serial" and ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"

    @property
    def listens(self) -> bool:
        """True for ``udpin``/``tcpin``: we bind locally and the vehicle reaches us."""
        return self.scheme in _LISTENING


def _serial(url: str, rest: str) -> Endpoint:
    device, baud_text = rest, str(DEFAULT_SERIAL_BAUD)
    if "?" in rest:
        device, _, query = rest.partition("?")
        if not query.startswith("baud="):
            raise UrlError(url, f"unknown query {show('?' + query)}; serial takes ?baud=N or :BAUD")
        baud_text = query.removeprefix("baud=")
    else:
        head, colon, tail = rest.rpartition(":")
        if colon:
            device, baud_text = head, tail
    if not device:
        raise UrlError(url, "serial needs a device path, e.g. serial:///dev/ttyUSB0:57600")
    if not _DIGITS.fullmatch(baud_text):
        raise UrlError(url, f"baud rate {show(baud_text)} is not a number")
    baud = int(baud_text)
    if baud <= 0:
        raise UrlError(url, f"baud rate must be > 0, got {baud}")
    return Endpoint("serial", device, baud)


def parse_url(url: object, *, allow_port_zero: bool = True) -> Endpoint:
    """Parse a connection URL; ``UrlError`` (a ValueError) with a one-line reason otherwise.

    ``allow_port_zero`` lets a listening scheme bind "any free port" (``udpin://:0``),
    which the link layer and its tests use; a mission passes False.
    """
    if not isinstance(url, str):
        raise UrlError(url, f"expected a URL string, got {type(url).__name__}")
    scheme, sep, rest = url.strip().partition("://")
    if not sep:
        raise UrlError(url, "expected SCHEME://..., e.g. udpin://0.0.0.0:14540")
    scheme = scheme.lower()
    scheme = _ALIASES.get(scheme, scheme)
    if scheme == "serial":
        return _serial(url, rest)
    if scheme not in SCHEMES:
        raise UrlError(url, f"unknown scheme {show(scheme)}; expected {_FORMS}")
    match = _NETLOC.fullmatch(rest)
    if match is None:
        raise UrlError(url, f"expected {scheme}://HOST:PORT (an IPv6 host in brackets: [::1])")
    port_text = match["port"]
    if port_text is None:
        raise UrlError(url, f"expected {scheme}://HOST:PORT, the port is missing")
    if not _DIGITS.fullmatch(port_text):
        raise UrlError(url, f"port {show(port_text)} is not a number")
    port = int(port_text)
    host = (match["v6"] or match["host"] or "").lower()
    listens = scheme in _LISTENING
    if not host:
        if not listens:
            raise UrlError(url, f"{scheme} needs a destination host, e.g. {scheme}://192.168.1.10:14550")
        host = "0.0.0.0"
    if listens and port == 0 and not allow_port_zero:
        raise UrlError(url, "port 0 (any free port) cannot be reached by a vehicle; use 1..65535")
    if port > 65535 or (port == 0 and not listens):
        raise UrlError(url, f"port {port} out of range 1..65535")
    return Endpoint(scheme, host, port)


def is_loopback_host(host: str) -> bool:
    """Whether only this machine can reach ``host``: ``localhost`` or a loopback address
    (127.0.0.0/8, ::1). Any other name, an empty host and ``0.0.0.0`` are not."""
    host = host.lower().rstrip(".").strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
