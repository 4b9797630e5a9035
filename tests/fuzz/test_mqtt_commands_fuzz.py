"""Fuzz: the MQTT operator-command checks, ``swarmctl.telemetry.commands`` (``authorise``,
``check_json_depth``, ``parse_command``), called directly.

Property: every input gives either a valid :class:`OperatorCommand` (the topic's action and
sender, a vehicle of the mission or every vehicle, a request id of at most 64 characters)
or a :class:`CommandError` with a one-line reason and a ``code`` from ``REFUSALS``; no other
exception. Inputs: random bytes, random JSON, JSON objects over the parser's keys holding
anything, huge numbers, wrong types, action words in any case and spacing, deep nesting,
random senders and actions, ``str`` payloads (lone surrogates included).
"""

from __future__ import annotations

import json
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from swarmctl.telemetry.commands import (
    ACTIONS,
    MAX_JSON_DEPTH,
    MAX_PAYLOAD_BYTES,
    REFUSALS,
    CommandError,
    OperatorCommand,
    authorise,
    check_json_depth,
    parse_command,
)
from tests.fuzz.support import fuzz_settings

VEHICLES = ("px4-1", "px4-2", "apm-3")
SENDERS = ("ops", "alice")
actions = st.one_of(st.sampled_from(ACTIONS), st.sampled_from(ACTIONS), st.text(max_size=8))
senders = st.one_of(st.none(), st.sampled_from(SENDERS), st.text(max_size=8))


def _refusal(err: CommandError) -> CommandError:
    assert err.reason and "\n" not in err.reason and "\r" not in err.reason, repr(err.reason)
    assert str(err) == err.reason and err.code in REFUSALS, (err.code, err.reason)
    assert err.request_id is None or (isinstance(err.request_id, str) and len(err.request_id) <= 64)
    return err


def check(payload: bytes | str, action: str, sender: str | None) -> OperatorCommand | CommandError:
    """Parse; only a valid command or a CommandError may come out."""
    try:
        cmd = parse_command(payload, VEHICLES, action=action, sender=sender)
    except CommandError as err:
        return _refusal(err)
    assert isinstance(cmd, OperatorCommand)
    assert cmd.action == action and cmd.action in ACTIONS and cmd.sender == sender
    assert cmd.vehicle_id is None or cmd.vehicle_id in VEHICLES
    assert cmd.request_id is None or (isinstance(cmd.request_id, str) and len(cmd.request_id) <= 64)
    return cmd


json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=20), st.sampled_from([*ACTIONS, "LAND", " hold ", "*", "all", *VEHICLES, *SENDERS]),
    st.integers(min_value=10**30, max_value=10**300),
)
json_values = st.recursive(json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)), max_leaves=12)
key_values = st.one_of(json_values, st.sampled_from(list(ACTIONS)), st.sampled_from(VEHICLES),
                       st.sampled_from(SENDERS))


@st.composite
def command_objects(draw: Any) -> bytes:
    """JSON objects over the parser's keys (and a stray one now and then), values of any type,
    a key given twice now and then."""
    keys = draw(st.lists(st.sampled_from(["action", "vehicle", "id", "sender", "Action", "extra"]),
                         max_size=4, unique=True))
    pairs = [(k, draw(key_values)) for k in keys]
    if pairs and draw(st.booleans()):
        pairs.append((pairs[0][0], draw(key_values)))
    ascii_only = draw(st.booleans())
    items = (f"{json.dumps(k)}: {json.dumps(v, ensure_ascii=ascii_only)}" for k, v in pairs)
    text = "{" + ", ".join(items) + "}"
    if draw(st.booleans()):
        text = draw(st.sampled_from(["", " ", "\n", "\t"])) + text + draw(st.sampled_from(["", " ", "\n"]))
    return text.encode()


huge_numbers = st.sampled_from([b"1e400", b"-1e400", b"NaN", b"Infinity", b"-Infinity", b"1" * 1000,
                                b"9" * 4080, b"0." + b"0" * 900 + b"1", b"123456789" * 450]).map(
    lambda n: b'{"id": ' + n + b"}")
action_words = st.tuples(st.sampled_from([*ACTIONS, "resume", "", "lan", "landd"]),
                         st.sampled_from(["", " ", "\n", "\t", "\x00", "\ufeff"]), st.booleans()).map(
    lambda t: (t[1] + (t[0].upper() if t[2] else t[0]) + t[1]).encode())
deep = st.tuples(st.integers(0, MAX_PAYLOAD_BYTES), st.sampled_from(["[", "{", '{"a":', '{"vehicle":[']),
                 st.booleans(), st.sampled_from(["", '"', '"\\', "\\"])).map(
    lambda t: (t[3] + t[1] * t[0] + (("]" if t[1] == "[" else "}") * t[0] if t[2] else "")).encode())
payloads = st.one_of(st.binary(max_size=MAX_PAYLOAD_BYTES + 64), command_objects(),
                     json_values.map(lambda v: json.dumps(v).encode()), huge_numbers, action_words, deep)


@fuzz_settings(500)
@given(payload=payloads, action=actions, sender=senders)
def test_any_payload_is_a_command_or_one_refusal(payload: bytes, action: str, sender: str | None) -> None:
    check(payload, action, sender)


@fuzz_settings(200)
@given(payload=st.text(alphabet=st.characters(exclude_categories=["Cs"]), max_size=300), action=actions,
       sender=senders)
def test_any_text_payload_is_a_command_or_one_refusal(payload: str, action: str, sender: str | None) -> None:
    check(payload, action, sender)


@fuzz_settings(200)
@given(depth=st.integers(MAX_JSON_DEPTH + 1, MAX_PAYLOAD_BYTES // 2), opener=st.sampled_from(["[", '{"a":']),
       closed=st.booleans())
def test_deep_nesting_is_refused_as_too_deep(depth: int, opener: str, closed: bool) -> None:
    """Nesting past the limit, up to the payload limit: one refusal (json.loads would recurse
    past Python's limit near 1000 levels)."""
    closer = "]" if opener == "[" else "}"
    body = opener * depth + (closer * depth if closed else "")
    payload = ('{"vehicle":' + body + "}").encode()
    result = check(payload, "land", None)
    assert isinstance(result, CommandError)
    assert result.code in ("too_deep", "too_large"), result.code


@fuzz_settings(300)
@given(text=st.one_of(st.text(max_size=200), deep.map(lambda b: b.decode())), limit=st.integers(0, 20))
def test_check_json_depth_passes_or_refuses_as_too_deep(text: str, limit: int) -> None:
    try:
        check_json_depth(text, limit)
    except CommandError as err:
        assert _refusal(err).code == "too_deep"


@fuzz_settings(200)
@given(sender=st.text(max_size=12), action=actions, enabled=st.booleans(),
       allowed=st.lists(st.sampled_from([*SENDERS, ""]), max_size=3))
def test_authorise_allows_or_refuses_with_a_code(sender: str, action: str, enabled: bool,
                                                 allowed: list[str]) -> None:
    try:
        authorise(sender, action, enabled=enabled, allowed=allowed)
    except CommandError as err:
        assert _refusal(err).code in ("disabled", "unknown_action", "unauthorised")
        return
    assert enabled and action in ACTIONS and sender in allowed


@fuzz_settings(200)
@given(action=st.sampled_from(ACTIONS), upper=st.booleans(),
       vehicle=st.one_of(st.none(), st.sampled_from(VEHICLES)),
       request_id=st.one_of(st.none(), st.text(max_size=80), st.integers(-(10**20), 10**20)),
       form=st.sampled_from(["empty", "word", "json"]), sender=senders)
def test_well_formed_commands_are_taken(action: str, upper: bool, vehicle: str | None,
                                        request_id: str | int | None, form: str, sender: str | None) -> None:
    """The parser is not merely refusing everything."""
    word = action.upper() if upper else action
    if form == "empty":
        payload = b""
    elif form == "word":
        payload = word.encode()
    else:
        payload = json.dumps({"action": word, "vehicle": vehicle, "id": request_id}).encode()
    cmd = check(payload, action, sender)
    assert isinstance(cmd, OperatorCommand), cmd
    json_form = form == "json"
    assert cmd.vehicle_id == (vehicle if json_form else None)
    assert cmd.request_id == (str(request_id)[:64] if json_form and request_id is not None else None)


@fuzz_settings(50)
@given(payload=st.text(alphabet=st.characters(categories=["Cs"]), min_size=1, max_size=4))
def test_a_text_payload_with_a_lone_surrogate_is_one_refusal(payload: str) -> None:
    result = check(payload, "land", None)  # (found by this fuzz: it was a UnicodeEncodeError)
    assert isinstance(result, CommandError) and result.code == "malformed"
