"""The mission's ``signing`` setting: MAVLink 2 signing on every link that is not loopback.

``signing: auto`` (the default) refuses a mission in which a vehicle whose link can
be reached from another machine (a URL whose host is not a loopback address, a
listening URL on all interfaces, a serial radio) has no signing key;
``signing: required`` refuses any unsigned vehicle, loopback or not; ``signing: off``
flies unsigned links anywhere, and ``swarmctl check`` warns about each one. Refused
missions fail ``swarmctl check`` and ``swarmctl fly`` alike (both load them here).

Warnings (valid but unsafe, for ``swarmctl check``): each unsigned link that is not
loopback (with ``signing: off``), and a key file that group or others may read.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from swarmctl.mission.schema import LinkUrl, Mission, VehicleSpec
from swarmctl.schema import Section, describe, fail
from swarmctl.urls import is_loopback_host

__all__ = ["SIGNING_MODES", "check_signing", "is_loopback", "parse_signing", "signing_warnings"]

SIGNING_MODES: tuple[str, ...] = ("auto", "required", "off")


def is_loopback(link: LinkUrl) -> bool:
    """Whether only this machine can reach the link: its host is a loopback address
    (127.0.0.0/8, ::1) or ``localhost``. A listening URL on all interfaces (``0.0.0.0``,
    an empty host), any other name or address, and serial devices are not."""
    if link.scheme == "serial" or link.host is None:
        return False
    return is_loopback_host(link.host)


def parse_signing(top: Section) -> str:
    """The top-level ``signing``: auto, required or off (YAML's bare ``off`` / ``false`` is off,
    ``true`` is required)."""
    value: Any = top.raw("signing", "auto")
    if value is False:
        return "off"
    if value is True:
        return "required"
    if not isinstance(value, str) or value not in SIGNING_MODES:
        top.fail("signing", f"expected one of 'auto', 'required', 'off', got {describe(value)}")
    return value


def _key_field(v: VehicleSpec, index: int) -> str:
    key = "signing_key_env" if (v.signing_key_source or "").startswith("env:") else "signing_key_file"
    return f"vehicles[{index}].{key}"


def check_signing(m: Mission, entry_of: Sequence[int], src: str | None) -> None:
    """Refuse a mission whose unsigned links ``signing`` does not allow (a MissionError)."""
    if m.signing == "off":
        for i, v in enumerate(m.vehicles):
            if v.signing_key is not None:
                fail("signing", f"is off, but {v.id!r} has a signing key ({_key_field(v, entry_of[i])}); "
                     "remove one of them", src)
        return
    for i, v in enumerate(m.vehicles):
        if v.signing_key is not None:
            continue
        if m.signing == "required":
            fail(f"vehicles[{entry_of[i]}].signing_key_file",
                 f"{v.id!r} has no signing key and signing is required; create one with "
                 "`swarmctl keygen PATH` and name it here", src)
        if not is_loopback(v.link):
            fail(f"vehicles[{entry_of[i]}].url",
                 f"{v.id!r} would fly unsigned on {v.url}, which is not a loopback link: give it "
                 "signing_key_file (`swarmctl keygen PATH`) or set `signing: off`", src)


def signing_warnings(m: Mission) -> list[str]:
    """What is valid but unsafe about the links: one line each, naming its field."""
    out: list[str] = []
    if m.signing == "off":
        unsigned = [v for v in m.vehicles if v.signing_key is None and not is_loopback(v.link)]
        for url in dict.fromkeys(v.url for v in unsigned):
            ids = [v.id for v in unsigned if v.url == url]
            shown = ", ".join(ids[:3]) + (f" and {len(ids) - 3} more" if len(ids) > 3 else "")
            out.append(f"signing: off: {url} ({shown}) is not loopback and unsigned: anyone who "
                       "reaches it can command the vehicles and forge their telemetry")
    seen: set[str] = set()
    for v in m.vehicles:
        source = v.signing_key_source or ""
        if not source.startswith("file:") or source in seen:
            continue
        seen.add(source)
        path = Path(source[len("file:"):])
        try:
            mode = os.stat(path).st_mode
        except OSError:
            continue  # it was read a moment ago: gone since, nothing to say about its mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            out.append(f"signing key file {path} is readable or writable by group or others "
                       f"(mode {stat.S_IMODE(mode):04o}); restrict it: chmod 600 {path}")
    return out
