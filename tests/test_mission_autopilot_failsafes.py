"""Mission validation of failsafe.require_autopilot_failsafes / autopilot_failsafe_max_s
(same style as tests/test_mission.py: each mistake is one line naming the field)."""

from __future__ import annotations

from typing import Any

import pytest

from swarmctl.mission import parse_mission
from tests.test_mission import _mutate, error_of, with_


def test_defaults_require_land_or_return_within_two_seconds() -> None:
    fs = parse_mission(with_()).failsafe
    assert fs.require_autopilot_failsafes is True
    assert fs.autopilot_failsafe_max_s == 2.0


def test_values_are_read() -> None:
    m = parse_mission(with_(failsafe={"require_autopilot_failsafes": False, "autopilot_failsafe_max_s": 15}))
    assert m.failsafe.require_autopilot_failsafes is False
    assert m.failsafe.autopilot_failsafe_max_s == 15.0


@pytest.mark.parametrize(
    ("path", "value", "reason"),
    [
        ("failsafe.require_autopilot_failsafes", "no", "expected true or false"),
        ("failsafe.require_autopilot_failsafes", 0, "expected true or false"),
        ("failsafe.autopilot_failsafe_max_s", 0, "greater than 0"),
        ("failsafe.autopilot_failsafe_max_s", -1.0, "greater than 0"),
        ("failsafe.autopilot_failsafe_max_s", 1000.0, "at most 600"),
        ("failsafe.autopilot_failsafe_max_s", "two", "expected a number"),
        ("failsafe.autopilot_failsafes_max_s", 2.0, "did you mean 'autopilot_failsafe_max_s'"),
        ("failsafe.require_autopilot_failsafe", True, "did you mean 'require_autopilot_failsafes'"),
    ],
)
def test_mistakes_name_the_field(path: str, value: Any, reason: str) -> None:
    err = error_of(_mutate(path, value))
    assert err.field == path, str(err)
    assert reason in err.reason, str(err)


def test_infinity_is_refused() -> None:
    err = error_of(_mutate("failsafe.autopilot_failsafe_max_s", float("inf")))
    assert err.field == "failsafe.autopilot_failsafe_max_s"
