"""Operator commands: authorisation, then payload -> OperatorCommand, or one-line CommandError."""

from __future__ import annotations

import json
import sys
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.mission.schema import COMMAND_ACTIONS
from swarmctl.telemetry.commands import (
    ACTIONS,
    REFUSALS,
    CommandError,
    OperatorCommand,
    authorise,
    check_json_depth,
    parse_command,
)

IDS = ("px4-1", "px4-2")


def parse(payload: bytes | str, action: str = "land", sender: str | None = "alice",
          **kw: int) -> OperatorCommand:
    return parse_command(payload, IDS, action=action, sender=sender, **kw)


def test_the_actions_are_the_missions() -> None:
    assert ACTIONS == COMMAND_ACTIONS == ("land", "hold", "rtl", "resume")


@pytest.mark.parametrize(
    ("payload", "action", "expected"),
    [
        (b"", "land", OperatorCommand("land", sender="alice")),
        (b"  \n", "hold", OperatorCommand("hold", sender="alice")),
        (b"land", "land", OperatorCommand("land", sender="alice")),
        (b"  HOLD\n", "hold", OperatorCommand("hold", sender="alice")),
        (b'{"vehicle": "px4-2", "id": "r1"}', "rtl", OperatorCommand("rtl", "px4-2", "r1", "alice")),
        (b'{"action": "rtl", "vehicle": "all"}', "rtl", OperatorCommand("rtl", None, None, "alice")),
        (b'{"vehicle": "*"}', "land", OperatorCommand("land", None, None, "alice")),
        (b'{"id": 7}', "land", OperatorCommand("land", None, "7", "alice")),
        (b'{"sender": "alice", "vehicle": "px4-1"}', "hold", OperatorCommand("hold", "px4-1", None, "alice")),
        (b'{"action": "LAND", "vehicle": "px4-1"}', "land", OperatorCommand("land", "px4-1", None, "alice")),
    ],
)
def test_valid_commands(payload: bytes, action: str, expected: OperatorCommand) -> None:
    assert parse(payload, action) == expected


@pytest.mark.parametrize(
    ("payload", "action", "reason", "code"),
    [
        (b"fly", "land", "expected nothing, 'land' or a JSON object", "malformed"),
        (b"hold", "land", "expected nothing, 'land'", "malformed"),
        (b"", "pause", "unknown action 'pause'", "unknown_action"),
        (b"{not json", "land", "invalid JSON", "malformed"),
        (b"[1, 2]", "land", "expected a JSON object", "malformed"),
        (b'"land"', "land", "expected nothing", "malformed"),
        (b'{"action": "hold"}', "land", "the topic says 'land'", "malformed"),
        (b'{"action": 3}', "land", "the topic says 'land'", "malformed"),
        (b'{"sender": "bob"}', "land", "sender: 'bob' in the payload but the topic says 'alice'",
         "malformed"),
        (b'{"vehicle": "px4-9"}', "land", "no vehicle 'px4-9'", "malformed"),
        (b'{"vehicle": 3}', "land", "expected a vehicle id string", "malformed"),
        (b'{"speed": 3}', "land", "unknown key 'speed'", "malformed"),
        (b'{"vehicle": "px4-1", "vehicle": "px4-2"}', "land", "key 'vehicle' is given twice", "malformed"),
        (b'{"id": [1]}', "land", "id: expected", "malformed"),
        (b"\xff\xfe", "land", "not UTF-8", "malformed"),
        (b"x" * 5000, "land", "payload of 5000 bytes exceeds 4096", "too_large"),
        (b"[" * 505 + b"]" * 505, "land", "nested deeper than 8 levels", "too_deep"),  # the 1,010 bytes
        (b'{"id": ' + b"[" * 1000 + b"]" * 1000 + b"}", "land", "nested deeper than 8", "too_deep"),
        (b'{"id": [[[[[[[[["x"]]]]]]]]]}', "land", "nested deeper than 8", "too_deep"),
    ],
)
def test_refused_payloads(payload: bytes, action: str, reason: str, code: str) -> None:
    with pytest.raises(CommandError) as info:
        parse(payload, action)
    assert reason in info.value.reason
    assert info.value.code == code and code in REFUSALS
    assert "\n" not in str(info.value)


def test_a_text_payload_no_utf8_spells_is_a_refusal() -> None:
    with pytest.raises(CommandError, match="not UTF-8 text") as info:
        parse("\ud800")
    assert info.value.code == "malformed"


def test_the_payload_bounds_are_the_callers() -> None:
    assert parse(b" " * 5000 + b"land", max_bytes=8192) == OperatorCommand("land", sender="alice")
    with pytest.raises(CommandError, match="exceeds 100"):
        parse(b"x" * 101, max_bytes=100)
    deep = b'{"id": ' + b"[" * 20 + b"]" * 20 + b"}"
    with pytest.raises(CommandError) as info:
        parse(deep, max_depth=20)  # 21 levels with the object
    assert info.value.code == "too_deep"
    with pytest.raises(CommandError, match="id: expected"):
        parse(deep, max_depth=21)  # parsed, and then the list is no id


def test_an_integer_too_long_for_python_is_a_refusal_not_an_exception() -> None:
    payload = b'{"id": 1' + b"0" * 5000 + b"}"
    with pytest.raises(CommandError) as info:
        parse(payload, max_bytes=65536)
    assert info.value.code == "malformed" and "invalid JSON" in info.value.reason


def test_brackets_inside_strings_do_not_count() -> None:
    check_json_depth('{"id": "' + "[{" * 1000 + '"}', 1)
    check_json_depth('{"id": "\\"[[[[[[[[[[[[[[["}', 1)  # an escaped quote does not end the string
    with pytest.raises(CommandError):
        check_json_depth('{"id": "\\\\", "x": [[[[[[[[[]]]]]]]]]}', 8)  # an escaped backslash does


def test_the_depth_check_is_linear_and_never_recurses() -> None:
    text = "[" * 60_000 + "]" * 60_000
    limit = sys.getrecursionlimit()
    started = time.perf_counter()
    with pytest.raises(CommandError):
        check_json_depth(text, 8)  # stops at the 9th bracket
    with pytest.raises(CommandError):
        check_json_depth('"x"' * 20_000 + text, 59_999)  # scans 180 000 characters
    assert time.perf_counter() - started < 2.0
    assert sys.getrecursionlimit() == limit


def test_request_id_is_kept_on_errors() -> None:
    with pytest.raises(CommandError) as info:
        parse(b'{"vehicle": "px4-9", "id": "r9"}')
    assert info.value.request_id == "r9"


@pytest.mark.parametrize(
    ("sender", "action", "enabled", "code", "reason"),
    [
        ("alice", "land", False, "disabled", "operator commands are disabled in this mission"),
        ("mallory", "land", True, "unauthorised", "sender 'mallory' may not land (mqtt.commands.allow.land)"),
        ("", "land", True, "unauthorised", "sender '' may not land"),
        ("alice", "dance", True, "unknown_action", "unknown action 'dance'"),
    ],
)
def test_authorisation_refusals(sender: str, action: str, enabled: bool, code: str,
                                reason: str) -> None:
    with pytest.raises(CommandError) as info:
        authorise(sender, action, enabled=enabled, allowed=("alice", "bob"))
    assert info.value.code == code and reason in info.value.reason


def test_an_allowed_sender_passes() -> None:
    authorise("bob", "hold", enabled=True, allowed=("alice", "bob"))


@settings(max_examples=500, deadline=None)
@given(payload=st.one_of(st.binary(max_size=64), st.text(max_size=64).map(str.encode),
                         st.dictionaries(st.sampled_from(["action", "vehicle", "id", "sender", "x"]),
                                         st.one_of(st.none(), st.booleans(), st.integers(),
                                                   st.floats(), st.text(max_size=8),
                                                   st.lists(st.integers(), max_size=2)),
                                         max_size=4).map(lambda d: json.dumps(d).encode()),
                         st.recursive(st.integers() | st.text(max_size=3),
                                      lambda c: st.lists(c, max_size=3)
                                      | st.dictionaries(st.text(max_size=3), c, max_size=3),
                                      max_leaves=30).map(lambda d: json.dumps(d).encode())),
       action=st.sampled_from(["land", "hold", "rtl", "nope"]))
def test_any_payload_is_a_command_or_one_command_error(payload: bytes, action: str) -> None:
    try:
        cmd = parse(payload, action)
    except CommandError as err:
        assert "\n" not in str(err) and err.code in REFUSALS
        return
    assert cmd.action == action and cmd.sender == "alice"
    assert cmd.vehicle_id is None or cmd.vehicle_id in IDS
