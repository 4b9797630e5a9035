"""Helpers for interop tests: free loopback ports and a paced simulator."""

from __future__ import annotations

import socket


def free_udp_port() -> int:
    """A UDP port that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port
