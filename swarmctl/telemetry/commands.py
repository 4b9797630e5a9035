"""Operator commands arriving over MQTT: payload validation into :class:`OperatorCommand`.

Pure functions, no I/O. A payload is either a bare action word (``land``) or a
JSON object ``{"action": "land", "vehicle": "px4-3", "id": "req-7"}``; a command
on a per-vehicle topic addresses that vehicle. Every malformed payload raises
:class:`CommandError` with one line that names the problem; the bridge turns it
into an error reply and never lets it escape.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any, Literal, cast

from swarmctl.errors import SwarmctlError

__all__ = ["ACTIONS", "MAX_PAYLOAD_BYTES", "CommandError", "OperatorCommand", "parse_command"]

# No "resume": an all-vehicle hold ends the flight, so there is nothing to resume into.
Action = Literal["land", "hold", "rtl"]
ACTIONS: tuple[str, ...] = ("land", "hold", "rtl")
MAX_PAYLOAD_BYTES = 1024
_KEYS = ("action", "vehicle", "id")


@dataclass(frozen=True)
class OperatorCommand:
    """``vehicle_id`` None means every vehicle; ``request_id`` is echoed in the reply."""

    action: Action
    vehicle_id: str | None = None
    request_id: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"action": self.action, "vehicle": self.vehicle_id, "id": self.request_id}


class CommandError(SwarmctlError):
    """A command payload that does not validate; ``request_id`` if one could be read."""

    def __init__(self, reason: str, request_id: str | None = None) -> None:
        self.reason = reason
        self.request_id = request_id
        super().__init__(reason)


def parse_command(
    payload: bytes | str,
    vehicle_ids: Collection[str],
    topic_vehicle: str | None = None,
) -> OperatorCommand:
    """Validate one payload; ``topic_vehicle`` is set for ``<prefix>/vehicles/<id>/command``."""
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise CommandError(f"payload of {len(raw)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise CommandError("payload is not UTF-8 text") from None
    if not text:
        raise CommandError("empty payload; expected an action or a JSON object")
    data = _json_object(text) if text.startswith("{") else {"action": text}
    request_id = _request_id(data.get("id"))
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise CommandError(f"unknown key {unknown[0]!r}; expected {list(_KEYS)}", request_id)
    action = data.get("action")
    if not isinstance(action, str) or action.lower() not in ACTIONS:
        raise CommandError(f"action: expected one of {list(ACTIONS)}, got {action!r}", request_id)
    vehicle = data.get("vehicle")
    if vehicle is not None and not isinstance(vehicle, str):
        raise CommandError(f"vehicle: expected a vehicle id string, got {vehicle!r}", request_id)
    if vehicle in ("*", "all"):
        vehicle = None
    if topic_vehicle is not None:
        if vehicle is not None and vehicle != topic_vehicle:
            raise CommandError(
                f"vehicle: {vehicle!r} in the payload but the topic is for {topic_vehicle!r}",
                request_id,
            )
        vehicle = topic_vehicle
    if vehicle is not None and vehicle not in vehicle_ids:
        raise CommandError(f"vehicle: no vehicle {vehicle!r} in this mission", request_id)
    return OperatorCommand(cast(Action, action.lower()), vehicle, request_id)


def _json_object(text: str) -> dict[str, Any]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise CommandError(f"invalid JSON at column {err.colno}: {err.msg}") from None
    if not isinstance(data, dict):
        raise CommandError("expected a JSON object")
    return data


def _request_id(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise CommandError(f"id: expected a string or an integer, got {value!r}")
    return str(value)[:64]
