"""Autopilot profiles: mode numbers and takeoff semantics as PX4 and ArduPilot define them."""

from __future__ import annotations

import pytest

from swarmctl.link.autopilots import ArduPilotProfile, Px4Profile, profile_for


def test_px4_offboard_and_auto_sub_modes():
    p = Px4Profile()
    assert p.custom_mode("flock") == 0x00060000
    assert p.custom_mode("land") == (4 << 16) | (6 << 24)
    assert p.custom_mode("return") == (4 << 16) | (5 << 24)
    assert p.custom_mode("hold") == (4 << 16) | (3 << 24)
    assert p.mode_name(0x00060000) == "OFFBOARD"
    assert p.mode_name((4 << 16) | (6 << 24)) == "AUTO.LAND"
    assert p.is_mode(0x00060000 | (3 << 24), "flock")  # stale sub bits under OFFBOARD
    assert not p.is_mode((4 << 16) | (3 << 24), "land")
    assert p.set_mode_params("flock", armed=True) == (129.0, 6.0, 0.0)
    assert p.set_mode_params("land", armed=False) == (1.0, 4.0, 6.0)
    assert p.prestream_s >= 1.0 and not p.flock_mode_before_arm


def test_px4_takeoff_altitude_is_amsl_and_ardupilot_is_relative():
    assert Px4Profile().takeoff_param7(10.0, home_amsl_m=488.0) == 498.0
    assert ArduPilotProfile().takeoff_param7(10.0, home_amsl_m=488.0) == 10.0


def test_ardupilot_mode_numbers():
    p = ArduPilotProfile()
    assert [p.custom_mode(m) for m in ("flock", "land", "return", "hold")] == [4, 9, 6, 17]
    assert p.mode_name(4) == "GUIDED" and p.mode_name(17) == "BRAKE"
    assert p.set_mode_params("land", armed=True) == (129.0, 9.0, 0.0)
    assert p.flock_mode_before_arm and p.setpoint_timeout_s == 3.0
    assert p.mav_autopilot == 3 and Px4Profile().mav_autopilot == 12


def test_profile_lookup():
    assert profile_for("PX4").name == "px4"
    with pytest.raises(ValueError, match="unknown autopilot 'inav'"):
        profile_for("inav")
