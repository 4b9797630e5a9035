"""The preflight policy on the autopilot's own ground-station-loss failsafes (pure function)."""

from __future__ import annotations

import math
from typing import Any

import pytest

from swarmctl.flight.autopilot_failsafes import (
    FailsafeRequirement,
    FailsafeVerdict,
    failsafe_param_names,
    judge_autopilot_failsafes,
)
from swarmctl.mission.schema import FailsafeSpec

# A PX4 vehicle prepared for swarmctl: offboard loss -> Land after 1 s.
PX4_OK = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4.0, "COM_DL_LOSS_T": 10.0, "NAV_DLL_ACT": 2.0,
          "COM_FAIL_ACT_T": 5.0, "COM_DLL_EXCEPT": 0.0}  # fmt: skip
# PX4's own defaults (commander_params.yaml).
PX4_DEFAULTS = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0, "COM_DL_LOSS_T": 10.0, "NAV_DLL_ACT": 0.0,
                "COM_FAIL_ACT_T": 5.0, "COM_DLL_EXCEPT": 0.0}  # fmt: skip
AP_OK = {"GUID_TIMEOUT": 3.0, "FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 2.0, "SYSID_MYGCS": 255.0}
# ArduPilot's own defaults (ArduCopter/Parameters.cpp).
AP_DEFAULTS = {"GUID_TIMEOUT": 3.0, "FS_GCS_ENABLE": 0.0, "FS_GCS_TIMEOUT": 5.0, "SYSID_MYGCS": 255.0}


def px4(**changes: float) -> dict[str, float]:
    return {**PX4_OK, **changes}


def ap(**changes: float) -> dict[str, float]:
    return {**AP_OK, **changes}


def judge(autopilot: str, values: dict[str, float], max_s: float = 2.0, **kw: Any) -> FailsafeVerdict:
    return judge_autopilot_failsafes(autopilot, values, FailsafeRequirement(max_s), **kw)


def one_problem_naming(verdict: FailsafeVerdict, name: str) -> str:
    assert len(verdict.problems) == 1, verdict.problems
    p = verdict.problems[0]
    assert p.startswith(name), p
    assert "\n" not in p
    return p


# --- PX4 ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("action", "outcome"), [(4, "land"), (3, "return")])
def test_px4_land_or_return_within_the_limit_passes(action: int, outcome: str) -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=action))
    assert v.ok and v.land_or_return_after_s == 1.0 and v.outcome == outcome


def test_px4_hold_fails_naming_com_obl_rc_act() -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=5, NAV_DLL_ACT=0))
    p = one_problem_naming(v, "COM_OBL_RC_ACT = 5 (Hold mode)")
    assert "hovers with no limit" in p and "set 4 (Land) or 3 (Return)" in p
    assert v.land_or_return_after_s == math.inf and v.outcome == "hover"


def test_px4_hold_then_data_link_loss_return_is_too_late_for_two_seconds() -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=5))
    assert v.land_or_return_after_s == 15.0  # COM_DL_LOSS_T 10 + COM_FAIL_ACT_T 5
    p = one_problem_naming(v, "COM_OBL_RC_ACT = 5 (Hold mode)")
    assert "NAV_DLL_ACT 2 (Return mode) after 15 s" in p and "COM_FAIL_ACT_T 5" in p


def test_px4_hold_then_data_link_loss_passes_a_generous_limit() -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=5, COM_FAIL_ACT_T=0.0), max_s=12.0)
    assert v.ok and v.land_or_return_after_s == 10.0 and v.outcome == "return"


def test_px4_dll_except_offboard_ignores_the_data_link_loss() -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=5, COM_FAIL_ACT_T=0.0, COM_DLL_EXCEPT=4), max_s=12.0)
    assert v.land_or_return_after_s == math.inf
    one_problem_naming(v, "COM_OBL_RC_ACT")


def test_px4_defaults_fail_position_mode_needs_a_pilot() -> None:
    v = judge("px4", PX4_DEFAULTS)
    p = one_problem_naming(v, "COM_OBL_RC_ACT = 0 (Position mode)")
    assert "pilot" in p and v.outcome == "manual"


def test_px4_slow_offboard_loss_fails_naming_com_of_loss_t() -> None:
    v = judge("px4", px4(COM_OF_LOSS_T=5.0))
    p = one_problem_naming(v, "COM_OF_LOSS_T = 5")
    assert "more than the 2 s" in p and "set 2 or less" in p


def test_px4_hold_and_slow_names_both() -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=5, COM_OF_LOSS_T=5.0, NAV_DLL_ACT=0))
    assert [p.split(" ")[0] for p in v.problems] == ["COM_OBL_RC_ACT", "COM_OF_LOSS_T"]


@pytest.mark.parametrize(("action", "label"), [(6, "Terminate"), (7, "Disarm")])
def test_px4_offboard_terminate_or_disarm_fails(action: int, label: str) -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=action))
    p = one_problem_naming(v, f"COM_OBL_RC_ACT = {action} ({label})")
    assert "cuts the motors" in p and v.outcome == "terminate"


@pytest.mark.parametrize(("action", "label"), [(5, "Terminate"), (6, "Disarm")])
def test_px4_data_link_loss_terminate_fails_even_after_a_land(action: int, label: str) -> None:
    v = judge("px4", px4(NAV_DLL_ACT=action))
    p = one_problem_naming(v, f"NAV_DLL_ACT = {action} ({label})")
    assert "cuts the motors" in p
    assert v.land_or_return_after_s == 1.0  # the land starts; it may be cut short


def test_px4_unknown_action_is_position_mode() -> None:
    v = judge("px4", px4(COM_OBL_RC_ACT=9, NAV_DLL_ACT=0))
    p = one_problem_naming(v, "COM_OBL_RC_ACT = 9 (unknown")
    assert "Position mode" in p


@pytest.mark.parametrize("name", ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DL_LOSS_T", "NAV_DLL_ACT"])
def test_px4_missing_parameter_is_named(name: str) -> None:
    values = px4()
    del values[name]
    v = judge("px4", values)
    p = one_problem_naming(v, name)
    assert "not reported" in p and not v.ok


def test_px4_optional_parameters_may_be_missing() -> None:
    values = {k: PX4_OK[k] for k in failsafe_param_names("px4")[0]}
    assert judge("px4", values).ok


def test_px4_missing_com_fail_act_t_is_taken_at_its_default() -> None:
    values = px4(COM_OBL_RC_ACT=5)
    del values["COM_FAIL_ACT_T"]
    v = judge("px4", values, max_s=12.0)
    assert v.land_or_return_after_s == 15.0 and not v.ok


def test_px4_invalid_numbers_are_named() -> None:
    one_problem_naming(judge("px4", px4(COM_OF_LOSS_T=math.nan)), "COM_OF_LOSS_T = nan")
    one_problem_naming(judge("px4", px4(COM_OBL_RC_ACT=4.5)), "COM_OBL_RC_ACT = 4.5")


# --- ArduPilot ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("enable", "outcome"), [(5, "land"), (1, "return"), (2, "return"), (3, "return"),
                                                 (4, "return"), (6, "return"), (42, "return")])  # fmt: skip
def test_ardupilot_gcs_failsafe_that_lands_or_returns_passes(enable: int, outcome: str) -> None:
    v = judge("ardupilot", ap(FS_GCS_ENABLE=enable))
    assert v.ok and v.land_or_return_after_s == 2.0 and v.outcome == outcome


def test_ardupilot_defaults_fail_naming_fs_gcs_enable() -> None:
    v = judge("ardupilot", AP_DEFAULTS)
    p = one_problem_naming(v, "FS_GCS_ENABLE = 0 (Disabled)")
    assert "GUID_TIMEOUT 3 s" in p and "with no limit" in p and "set 5 (Land) or 1 (RTL)" in p
    assert v.land_or_return_after_s == math.inf


def test_ardupilot_brake_or_land_hovers() -> None:
    p = one_problem_naming(judge("ardupilot", ap(FS_GCS_ENABLE=7)), "FS_GCS_ENABLE = 7 (Brake or Land)")
    assert "BRAKE" in p and "no limit" in p


def test_ardupilot_slow_gcs_failsafe_fails_naming_fs_gcs_timeout() -> None:
    p = one_problem_naming(judge("ardupilot", ap(FS_GCS_TIMEOUT=5.0)), "FS_GCS_TIMEOUT = 5")
    assert "set 2 or less" in p
    p = one_problem_naming(judge("ardupilot", ap(), max_s=1.0), "FS_GCS_TIMEOUT = 2")
    assert "range starts at 2 s" in p


def test_ardupilot_sysid_mygcs_must_be_this_ground_station() -> None:
    assert judge("ardupilot", ap(), gcs_system_id=255).ok
    v = judge("ardupilot", ap(), gcs_system_id=250)
    p = one_problem_naming(v, "SYSID_MYGCS = 255 but this ground station is system 250")
    assert "set SYSID_MYGCS 250" in p and v.land_or_return_after_s == math.inf
    values = ap()
    del values["SYSID_MYGCS"]  # older or newer firmware without it: not checked
    assert judge("ardupilot", values, gcs_system_id=250).ok


@pytest.mark.parametrize("name", ["GUID_TIMEOUT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT"])
def test_ardupilot_missing_parameter_is_named(name: str) -> None:
    values = ap()
    del values[name]
    one_problem_naming(judge("ardupilot", values), name)


# --- requirement and API -----------------------------------------------------------------------


def test_requirement_comes_from_the_mission_failsafe_section() -> None:
    spec = FailsafeSpec(require_autopilot_failsafes=False, autopilot_failsafe_max_s=20.0)
    assert FailsafeRequirement.from_spec(spec) == FailsafeRequirement(20.0, False)
    values = px4(COM_OBL_RC_ACT=5, COM_FAIL_ACT_T=0.0)
    assert judge_autopilot_failsafes("px4", values, spec).ok
    assert not judge_autopilot_failsafes("px4", values, FailsafeSpec()).ok
    assert not judge_autopilot_failsafes("px4", values).ok  # default: 2 s


def test_unknown_autopilot_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown autopilot"):
        judge_autopilot_failsafes("inav", {})
