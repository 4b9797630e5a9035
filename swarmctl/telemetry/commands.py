"""Operator commands arriving over MQTT: authorisation and payload validation.

Pure functions, no I/O. A command arrives on ``<prefix>/cmd/<sender>/<action>``: the
topic names who sends it and what it asks; the broker's ACL is what makes the
``<sender>`` level trustworthy (each user may publish only under its own name,
docs/telemetry.md). :func:`authorise` checks the mission's allow-list before the
payload is read at all; :func:`parse_command` then reads the payload: empty (every
vehicle), the action word again, or a JSON object ``{"vehicle": "px4-3", "id": "r7"}``
(``action`` and ``sender``, if present, must repeat the topic's).

The payload is bounded before it is parsed: at most ``max_bytes`` bytes, and its
nesting counted by a linear scan (no recursion) before ``json.loads`` sees it. Every
refusal raises :class:`CommandError` with one line that names the problem and a
``code`` (:data:`REFUSALS`); the bridge turns it into a reply and never lets anything
escape into its session.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any, Literal, cast

from swarmctl.errors import SwarmctlError
from swarmctl.mission.schema import COMMAND_ACTIONS
from swarmctl.schema import show

__all__ = [
    "ACTIONS",
    "MAX_JSON_DEPTH",
    "MAX_PAYLOAD_BYTES",
    "REFUSALS",
    "CommandError",
    "OperatorCommand",
    "authorise",
    "check_json_depth",
    "parse_command",
]

# "resume" puts vehicles an operator held back in the flock. An all-vehicle hold ends the
# flight, so "resume" for every vehicle resumes those held one by one.
Action = Literal["land", "hold", "rtl", "resume"]
ACTIONS: tuple[str, ...] = COMMAND_ACTIONS
MAX_PAYLOAD_BYTES = 4096
MAX_JSON_DEPTH = 8
_KEYS = ("action", "vehicle", "id", "sender")
# why a command was refused, as the ``code`` of its reply and the key of its counter
REFUSALS: tuple[str, ...] = (
    "disabled",       # the mission does not enable commands
    "unauthorised",   # the sender is not on the action's allow-list
    "unknown_action",
    "too_large",      # more than max_payload_bytes
    "too_deep",       # JSON nested deeper than max_json_depth
    "malformed",      # not UTF-8, not JSON, unknown key or vehicle, ...
    "retained",       # a retained command would replay on every reconnect
    "queue_full",
    "internal",       # a bug: logged with its traceback, the session carries on
)


@dataclass(frozen=True)
class OperatorCommand:
    """``vehicle_id`` None means every vehicle; ``request_id`` is echoed in the reply."""

    action: Action
    vehicle_id: str | None = None
    request_id: str | None = None
    sender: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"action": self.action, "vehicle": self.vehicle_id, "id": self.request_id,
                "sender": self.sender}


class CommandError(SwarmctlError):
    """A refused command; ``request_id`` if one could be read, ``code`` one of REFUSALS."""

    def __init__(self, reason: str, request_id: str | None = None, code: str = "malformed") -> None:
        self.reason = reason
        self.request_id = request_id
        self.code = code
        super().__init__(reason)


def authorise(sender: str, action: str, *, enabled: bool, allowed: Collection[str]) -> None:
    """Refuse (CommandError) unless commands are on and ``sender`` may send ``action``."""
    if not enabled:
        raise CommandError("operator commands are disabled in this mission (mqtt.commands)",
                           code="disabled")
    if action not in ACTIONS:
        raise CommandError(f"unknown action {show(action)}; expected one of {list(ACTIONS)}",
                           code="unknown_action")
    if sender not in allowed:
        raise CommandError(f"sender {show(sender)} may not {action} "
                           f"(mqtt.commands.allow.{action})", code="unauthorised")


def parse_command(
    payload: bytes | str,
    vehicle_ids: Collection[str],
    *,
    action: str,
    sender: str | None = None,
    max_bytes: int = MAX_PAYLOAD_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
) -> OperatorCommand:
    """Validate the payload of ``<prefix>/cmd/<sender>/<action>`` into a command."""
    if action not in ACTIONS:
        raise CommandError(f"unknown action {show(action)}; expected one of {list(ACTIONS)}",
                           code="unknown_action")
    try:
        raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    except UnicodeEncodeError:  # a str with a lone surrogate: no UTF-8 spells it
        raise CommandError("payload is not UTF-8 text (a lone surrogate)") from None
    if len(raw) > max_bytes:
        raise CommandError(f"payload of {len(raw)} bytes exceeds {max_bytes}", code="too_large")
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise CommandError("payload is not UTF-8 text") from None
    if not text or text.lower() == action:
        return OperatorCommand(cast(Action, action), None, None, sender)
    if text[0] not in "{[":
        raise CommandError(f"payload {show(text)}: expected nothing, {action!r} or a JSON object")
    check_json_depth(text, max_depth)
    data = _json_object(text)
    request_id = _request_id(data.get("id"))
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise CommandError(f"unknown key {show(unknown[0])}; expected {list(_KEYS)}", request_id)
    if "action" in data and (not isinstance(data["action"], str) or data["action"].lower() != action):
        raise CommandError(f"action: {show(data['action'])} in the payload but the topic says "
                           f"{action!r}", request_id)
    if "sender" in data and data["sender"] != sender:
        raise CommandError(f"sender: {show(data['sender'])} in the payload but the topic says "
                           f"{show(sender)}", request_id)
    vehicle = data.get("vehicle")
    if vehicle is not None and not isinstance(vehicle, str):
        raise CommandError(f"vehicle: expected a vehicle id string, got {show(vehicle)}", request_id)
    if vehicle in ("*", "all"):
        vehicle = None
    if vehicle is not None and vehicle not in vehicle_ids:
        raise CommandError(f"vehicle: no vehicle {show(vehicle)} in this mission", request_id)
    return OperatorCommand(cast(Action, action), vehicle, request_id, sender)


def check_json_depth(text: str, limit: int) -> None:
    """Refuse JSON text nested deeper than ``limit`` arrays/objects: one pass, no recursion.

    Brackets inside strings do not count. Text that is not JSON may be refused here as
    too deep rather than later as invalid; either way it is refused.
    """
    if text.count("[") + text.count("{") <= limit:
        return  # cannot be deeper: the common case costs two C-speed scans
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                raise CommandError(f"JSON nested deeper than {limit} levels", code="too_deep")
        elif ch in "]}":
            depth -= 1


def _json_object(text: str) -> dict[str, Any]:
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicates)
    except CommandError:
        raise
    except json.JSONDecodeError as err:
        raise CommandError(f"invalid JSON at column {err.colno}: {err.msg}") from None
    except (ValueError, RecursionError) as err:  # an integer of > 4300 digits; a belt to the depth check
        raise CommandError(f"invalid JSON: {show(str(err))}") from None
    if not isinstance(data, dict):
        raise CommandError("expected a JSON object")
    return data


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise CommandError(f"key {show(key)} is given twice")
        out[key] = value
    return out


def _request_id(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise CommandError(f"id: expected a string or an integer, got {show(value)}")
    return str(value)[:64]

