"""swarmctl.schema: the typed YAML reader shared by mission, experiment and SITL config files.

Most of Section is exercised through the mission tests; this file covers the general
getters the SITL config needed (optional integers, three-number vectors).
"""

from __future__ import annotations

from typing import Any

import pytest

from swarmctl.errors import MissionError
from swarmctl.schema import Section, check_vector3


def error(call: Any) -> MissionError:
    with pytest.raises(MissionError) as info:
        call()
    assert "\n" not in str(info.value), "an error must be one line"
    assert info.value.source == "w.yaml"
    return info.value


def sec(data: Any) -> Section:
    return Section(data, "ports", "w.yaml")


def test_optional_integer_absent_null_or_in_range() -> None:
    s = sec({"gcs_port": 14550, "shared_port": None})
    assert s.optional_integer("gcs_port", minimum=0, maximum=65535) == 14550
    assert s.optional_integer("shared_port", minimum=0, maximum=65535) is None
    assert s.optional_integer("base_port") is None
    s.finish()  # all three were read


@pytest.mark.parametrize(
    ("value", "reason"),
    [(70000, "must be at most 65535, got 70000"), (-1, "must be at least 0, got -1"),
     (True, "expected an integer, got a boolean (true)"), (1.5, "expected an integer, got a number (1.5)")],
)
def test_optional_integer_rejects(value: Any, reason: str) -> None:
    err = error(lambda: sec({"gcs_port": value}).optional_integer("gcs_port", minimum=0, maximum=65535))
    assert (err.field, err.reason) == ("ports.gcs_port", reason)


def test_vector3_three_numbers_or_default() -> None:
    s = Section({"wind": [1, 2.5, -3]}, "", "w.yaml")
    assert s.vector3("wind") == (1.0, 2.5, -3.0)
    assert s.vector3("start", (0.0, 0.0, 0.0)) == (0.0, 0.0, 0.0)
    assert error(lambda: s.vector3("start")).reason == "required"


def test_vector3_two_numbers_are_padded_only_when_allowed() -> None:
    s = Section({"start": [4, 5]}, "vehicles[0]", "w.yaml")
    assert s.vector3("start", allow_two=True) == (4.0, 5.0, 0.0)
    err = error(lambda: s.vector3("start"))
    assert (err.field, err.reason) == ("vehicles[0].start", "expected a list of 3 numbers, got a list of 2")


@pytest.mark.parametrize(
    ("value", "field", "reason"),
    [
        ([1, 2, 3, 4], "v", "expected a list of 2 or 3 numbers, got a list of 4"),
        ([1], "v", "expected a list of 2 or 3 numbers, got a list of 1"),
        ("1,2,3", "v", "expected a list of 2 or 3 numbers, got a string ('1,2,3')"),
        (0, "v", "expected a list of 2 or 3 numbers, got a number (0)"),
        ([1, "a", 3], "v[1]", "expected a number, got a string ('a')"),
        ([True, 0], "v[0]", "expected a number, got a boolean (true)"),
        ([0, float("nan")], "v[1]", "must be finite, got nan"),
    ],
)
def test_check_vector3_names_the_list_or_the_element(value: Any, field: str, reason: str) -> None:
    err = error(lambda: check_vector3(value, "v", "w.yaml", allow_two=True))
    assert (err.field, err.reason) == (field, reason)
