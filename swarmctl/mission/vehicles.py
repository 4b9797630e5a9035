"""The ``vehicles`` section: connection URLs, ``count`` templates, signing keys, and the
identity rules between vehicles (unique ids and system ids, one URL per bound port).
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

from swarmctl.errors import FileError
from swarmctl.files import KEY_LIMIT, read_bytes_bounded
from swarmctl.mission.schema import AUTOPILOTS, LinkUrl, VehicleSpec
from swarmctl.schema import MAX_COUNT, Section, clip, fail, show
from swarmctl.urls import UrlError, parse_url

__all__ = ["parse_link_url", "parse_vehicles", "read_secret"]

MAX_ALTITUDE_M = 1000.0   # the flight altitude above the origin, as the top-level altitude_m

VEHICLE_KEYS = (
    "id", "url", "system_id", "component_id", "autopilot", "altitude_m", "altitude_step_m",
    "signing_key", "signing_key_file", "signing_key_env", "count", "port",
)


def parse_link_url(text: Any, field: str = "url", source: str | None = None) -> LinkUrl:
    """Parse a connection URL with the link layer's parser (:func:`swarmctl.urls.parse_url`).

    A URL that fails here would fail at fly time with the same reason; it becomes a
    :class:`MissionError` naming ``field``. Port 0 ("any free port") is refused: no
    vehicle could reach it.
    """
    try:
        ep = parse_url(text, allow_port_zero=False)
    except UrlError as err:
        fail(field, str(err), source)
    if ep.scheme == "serial":
        return LinkUrl("serial", ep.key, device=ep.host, baud=ep.port)
    return LinkUrl(ep.scheme, ep.key, host=ep.host, port=ep.port)


_PLACEHOLDER = re.compile(r"\{([^{}]*)\}")


def _expand(template: str, field: str, src: str | None, values: Mapping[str, int]) -> str:
    for name in _PLACEHOLDER.findall(template):
        if name not in values:
            known = ", ".join("{" + k + "}" for k in values)
            fail(field, f"unknown placeholder {{{clip(name)}}} (use {known})", src)
    try:
        return template.format(**values)
    except (ValueError, IndexError, KeyError):  # a lone '{' or '}'
        fail(field, f"unbalanced braces in {show(template)}; placeholders are {{i}}, {{n}} and {{port}}", src)


def parse_vehicles(
    entries: Sequence[Any],
    src: str | None,
    base_dir: Path,
    default_autopilot: str,
    altitude_m: float,
) -> tuple[tuple[VehicleSpec, ...], tuple[int, ...]]:
    """The vehicles, and for each the index of the list entry it came from (``count``)."""
    if not entries:
        fail("vehicles", "at least one vehicle is required", src)
    out: list[VehicleSpec] = []
    entry_of: list[int] = []
    for index, entry in enumerate(entries):
        path = f"vehicles[{index}]"
        sec = Section(entry, path, src)
        sec.only(VEHICLE_KEYS)
        count = sec.integer("count", 1, minimum=1, maximum=MAX_COUNT)
        id_template = sec.string("id")
        url_template = sec.string("url")
        port_base = sec.integer("port", 0, minimum=1, maximum=65535) if sec.has("port") else None
        if "{port}" in url_template and port_base is None:
            sec.fail("port", "required when the url uses {port}")
        system_id_base = sec.integer("system_id", minimum=1, maximum=254)
        if system_id_base + count - 1 > 254:
            sec.fail("system_id", f"system ids {system_id_base}..{system_id_base + count - 1} "
                     "exceed 254")
        component_id = sec.integer("component_id", 1, minimum=1, maximum=255)
        autopilot = sec.choice("autopilot", AUTOPILOTS, default_autopilot)
        vehicle_alt = sec.number("altitude_m", altitude_m, minimum=0.0, exclusive_minimum=True,
                                 maximum=MAX_ALTITUDE_M)
        # altitude layers within a template: vehicle i flies at altitude_m + i * step
        step_m = sec.number("altitude_step_m", 0.0, minimum=-100.0, maximum=100.0)
        if vehicle_alt + (count - 1) * step_m <= 0.0:
            sec.fail("altitude_step_m", f"vehicle {count} would fly at "
                     f"{vehicle_alt + (count - 1) * step_m:g} m; altitudes must stay above 0")
        if sec.has("signing_key"):
            sec.fail("signing_key", "inline keys are not allowed; use signing_key_file or "
                     "signing_key_env")
        key, key_source = _signing_key(sec, base_dir)
        sec.finish()
        if count > 1 and not ("{i}" in id_template or "{n}" in id_template):
            sec.fail("id", "with count > 1 the id needs {i} or {n} to tell vehicles apart")
        for i in range(count):
            values = {"i": i, "n": i + 1}
            if port_base is not None:
                values["port"] = port_base + i
            vid = _expand(id_template, f"{path}.id", src, values)
            if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", vid):
                fail(f"{path}.id", f"use 1 to 64 letters, digits, '_', '-' or '.', got {show(vid)}", src)
            url = _expand(url_template, f"{path}.url", src, values)
            link = parse_link_url(url, f"{path}.url", src)
            out.append(
                VehicleSpec(
                    id=vid,
                    url=link.url,
                    link=link,
                    system_id=system_id_base + i,
                    component_id=component_id,
                    autopilot=cast(Any, autopilot),
                    altitude_m=vehicle_alt + i * step_m,
                    signing_key=key,
                    signing_key_source=key_source,
                )
            )
            entry_of.append(index)
    _check_vehicle_identities(out, entry_of, src)
    return tuple(out), tuple(entry_of)


def _signing_key(sec: Section, base_dir: Path) -> tuple[bytes | None, str | None]:
    raw, source = read_secret(sec, "signing_key_file", "signing_key_env", base_dir, binary=True)
    if raw is None:
        return None, None
    key = "signing_key_env" if (source or "").startswith("env:") else "signing_key_file"
    return _decode_key(raw, sec, key), source


def read_secret(sec: Section, file_key: str, env_key: str, base_dir: Path,
                *, binary: bool = False) -> tuple[Any, str | None]:
    """A secret from a file (relative to the mission file) or an environment variable.

    Returns (value, "file:PATH" | "env:NAME") or (None, None) when neither key is given;
    the value is bytes with ``binary``, else text with surrounding whitespace removed.
    """
    has_file, has_env = sec.has(file_key), sec.has(env_key)
    if has_file and has_env:
        sec.fail(env_key, f"give {file_key} or {env_key}, not both")
    if has_file:
        path = Path(os.path.expanduser(sec.string(file_key)))
        if not path.is_absolute():
            path = base_dir / path
        what = "signing key file" if file_key.startswith("signing") else "password file"
        try:
            # a key or password is short: 1 KiB, a regular file (never /dev/zero or a FIFO)
            raw = read_bytes_bounded(path, limit_bytes=KEY_LIMIT, what=what)
        except FileError as err:
            sec.fail(file_key, f"cannot read {err}")
        if binary:
            return raw, f"file:{path}"
        try:
            return raw.decode("utf-8").strip(), f"file:{path}"
        except UnicodeDecodeError:
            sec.fail(file_key, f"{path} is not UTF-8 text")
    if has_env:
        name = sec.string(env_key)
        value = os.environ.get(name)
        if value is None:
            sec.fail(env_key, f"environment variable {name} is not set")
        return (value.encode() if binary else value.strip()), f"env:{name}"
    return None, None


def _decode_key(raw: bytes, sec: Section, key: str) -> bytes:
    """A MAVLink 2 signing key (32 bytes): 64 hex digits, else SHA-256 of a passphrase.

    The passphrase form is MAVProxy's ``signing setup`` and the bundled SITL's, so one
    key file serves the controller, the SITL and MAVProxy.
    """
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        sec.fail(key, "a signing key must be text: 64 hex digits or a passphrase")
    if not text:
        sec.fail(key, "the signing key is empty")
    if re.fullmatch(r"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


def _check_vehicle_identities(
    vehicles: Sequence[VehicleSpec], entry_of: Sequence[int], src: str | None
) -> None:
    seen_ids: dict[str, int] = {}
    seen_sysids: dict[int, str] = {}
    listen_ports: dict[tuple[str, int], tuple[str, str]] = {}   # (proto, port) -> (url, id)
    devices: dict[str, tuple[str, str]] = {}
    for v, index in zip(vehicles, entry_of, strict=True):
        path = f"vehicles[{index}]"
        if v.id in seen_ids:
            fail(f"{path}.id", f"duplicate vehicle id {v.id!r} (also vehicles[{seen_ids[v.id]}])",
                 src)
        seen_ids[v.id] = index
        if v.system_id in seen_sysids:
            other = seen_sysids[v.system_id]
            fail(f"{path}.system_id", f"system id {v.system_id} of {v.id!r} is already used by "
                 f"{other!r}; system ids must be unique in the swarm", src)
        seen_sysids[v.system_id] = v.id
        link = v.link
        if link.listens:
            assert link.port is not None
            proto = "udp" if link.scheme == "udpin" else "tcp"
            prior = listen_ports.get((proto, link.port))
            if prior is not None and prior[0] != v.url:
                fail(f"{path}.url", f"{v.url} listens on the same port as {prior[0]} "
                     f"(vehicle {prior[1]!r}); vehicles sharing a link must use the same URL", src)
            listen_ports.setdefault((proto, link.port), (v.url, v.id))
        if link.scheme == "serial":
            assert link.device is not None
            prior = devices.get(link.device)
            if prior is not None and prior[0] != v.url:
                fail(f"{path}.url", f"{v.url} opens the same device as {prior[0]} "
                     f"(vehicle {prior[1]!r}) with different settings", src)
            devices.setdefault(link.device, (v.url, v.id))
