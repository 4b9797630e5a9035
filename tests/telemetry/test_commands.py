"""Operator command payloads -> OperatorCommand, or one-line CommandError."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.telemetry.commands import CommandError, OperatorCommand, parse_command

IDS = ("px4-1", "px4-2")


@pytest.mark.parametrize(
    ("payload", "topic_vehicle", "expected"),
    [
        (b"land", None, OperatorCommand("land")),
        (b"  HOLD\n", None, OperatorCommand("hold")),
        (b'{"action": "rtl", "vehicle": "px4-2", "id": "r1"}', None,
         OperatorCommand("rtl", "px4-2", "r1")),
        (b'{"action": "rtl", "vehicle": "all"}', None, OperatorCommand("rtl")),
        (b'{"action": "land", "id": 7}', None, OperatorCommand("land", None, "7")),
        (b"hold", "px4-1", OperatorCommand("hold", "px4-1")),
        (b'{"action": "hold", "vehicle": "px4-1"}', "px4-1", OperatorCommand("hold", "px4-1")),
    ],
)
def test_valid_commands(payload: bytes, topic_vehicle: str | None,
                        expected: OperatorCommand) -> None:
    assert parse_command(payload, IDS, topic_vehicle) == expected


@pytest.mark.parametrize(
    ("payload", "topic_vehicle", "reason"),
    [
        (b"", None, "empty payload"),
        (b"fly", None, "action: expected one of"),
        (b"resume", None, "action: expected one of"),
        (b"{not json", None, "invalid JSON"),
        (b"[1, 2]", None, "action: expected"),
        (b'"land"', None, "action: expected"),
        (b'{"vehicle": "px4-1"}', None, "action: expected"),
        (b'{"action": "land", "vehicle": "px4-9"}', None, "no vehicle 'px4-9'"),
        (b'{"action": "land", "vehicle": 3}', None, "expected a vehicle id string"),
        (b'{"action": "land", "speed": 3}', None, "unknown key 'speed'"),
        (b'{"action": "land", "vehicle": "px4-2"}', "px4-1", "but the topic is for"),
        (b"hold", "px4-7", "no vehicle 'px4-7'"),
        (b'{"action": "land", "id": [1]}', None, "id: expected"),
        (b"\xff\xfe", None, "not UTF-8"),
        (b"x" * 2000, None, "exceeds 1024"),
    ],
)
def test_malformed_commands(payload: bytes, topic_vehicle: str | None, reason: str) -> None:
    with pytest.raises(CommandError) as info:
        parse_command(payload, IDS, topic_vehicle)
    assert reason in info.value.reason
    assert "\n" not in str(info.value)


def test_request_id_is_kept_on_errors() -> None:
    with pytest.raises(CommandError) as info:
        parse_command(b'{"action": "dance", "id": "r9"}', IDS)
    assert info.value.request_id == "r9"


@settings(max_examples=500, deadline=None)
@given(payload=st.one_of(st.binary(max_size=64), st.text(max_size=64).map(str.encode),
                         st.dictionaries(st.sampled_from(["action", "vehicle", "id", "x"]),
                                         st.one_of(st.none(), st.booleans(), st.integers(),
                                                   st.floats(), st.text(max_size=8),
                                                   st.lists(st.integers(), max_size=2)),
                                         max_size=4).map(lambda d: json.dumps(d).encode())),
       topic_vehicle=st.sampled_from([None, "px4-1", "nope"]))
def test_any_payload_is_a_command_or_one_command_error(payload: bytes,
                                                       topic_vehicle: str | None) -> None:
    try:
        cmd = parse_command(payload, IDS, topic_vehicle)
    except CommandError as err:
        assert "\n" not in str(err)
        return
    assert cmd.action in ("land", "hold", "rtl")
    assert cmd.vehicle_id is None or cmd.vehicle_id in IDS
