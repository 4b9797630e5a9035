"""protocol.vehicle_json: the fast text of a vehicle entry parses to exactly vehicle_entry;
the binary motion frame round-trips."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from swarmctl.console.protocol import motion_frame, read_motion_frame, vehicle_entry, vehicle_json
from swarmctl.state import VehicleSnapshot
from swarmctl.telemetry.jsonsafe import dumps


def _vehicle(rng: np.random.Generator, k: int, **over: object) -> VehicleSnapshot:
    scale = 10.0 ** rng.integers(-4, 5)
    fields: dict[str, object] = dict(
        vehicle_id=f"px4-{k}", system_id=k, phase="flocking", mode="OFFBOARD", armed=bool(k % 2),
        position_ned_m=tuple(float(x) for x in rng.normal(size=3) * scale),
        velocity_ned_m_s=tuple(float(x) for x in rng.normal(size=3) * (scale if k % 3 else 0.01)),
        neighbour_count=int(rng.integers(0, 30)), link_quality=float(rng.random()),
        heartbeat_age_s=float(rng.random() * 3), stale=k % 5 == 0, lost=k % 7 == 0,
        crashed=k % 11 == 0, arrived=k % 13 == 0,
        telemetry_age_s=None if k % 4 == 0 else float(rng.random() * 0.2),
        rtt_s=None if k % 6 == 0 else float(rng.random() * 0.01),
        guard_interventions=int(rng.integers(0, 1000)), rejected=int(rng.integers(0, 5)))
    fields.update(over)
    return VehicleSnapshot(**fields)  # type: ignore[arg-type]


def test_vehicle_json_parses_to_the_entry_for_thousands_of_random_vehicles() -> None:
    rng = np.random.default_rng(7)
    for k in range(3000):
        v = _vehicle(rng, k)
        assert json.loads(vehicle_json(v)) == json.loads(dumps(vehicle_entry(v))), v
    # half-way cases of the rounding, and the sign of a zero altitude
    for x in (0.0005, 0.0015, -0.0025, 2.675, 1e-9, -1e-9, 123456.7895, 0.0):
        v = _vehicle(rng, 1, position_ned_m=(x, -x, x), velocity_ned_m_s=(x, x, -x))
        assert json.loads(vehicle_json(v)) == json.loads(dumps(vehicle_entry(v))), x


def test_vehicle_json_escapes_strings_and_writes_null_for_non_finite_numbers() -> None:
    rng = np.random.default_rng(1)
    v = _vehicle(rng, 3, vehicle_id='a "quoted" \\ id\n', mode="MODE(ü)")
    assert json.loads(vehicle_json(v))["vehicle_id"] == 'a "quoted" \\ id\n'
    assert json.loads(vehicle_json(v))["mode"] == "MODE(ü)"
    for bad in (math.nan, math.inf, -math.inf):
        w = _vehicle(rng, 2, position_ned_m=(1.0, bad, -10.0), rtt_s=bad)
        text = vehicle_json(w)
        got = json.loads(text)  # strict JSON: no NaN or Infinity tokens
        assert "NaN" not in text and "Infinity" not in text
        assert got["position_ned_m"][1] is None and got["rtt_s"] is None
        assert got == json.loads(dumps(vehicle_entry(w)))


def test_a_motion_frame_round_trips_and_a_foreign_one_is_refused() -> None:
    rng = np.random.default_rng(7)
    pos = rng.normal(0.0, 300.0, (250, 3))
    vel = rng.normal(0.0, 3.0, (250, 3))
    pos[17] = np.nan  # a vehicle not heard yet
    frame = motion_frame(12.25, pos, vel)
    assert len(frame) == 16 + 24 * 250  # the head and six float32 per vehicle
    t, p, v = read_motion_frame(frame)
    assert t == 12.25
    np.testing.assert_allclose(p, pos, rtol=1e-6, atol=1e-4)  # float32: 0.1 mm at 1 km
    np.testing.assert_allclose(v, vel, rtol=1e-6, atol=1e-6)
    assert np.isnan(p[17]).all() and np.isfinite(np.delete(p, 17, axis=0)).all()
    assert read_motion_frame(motion_frame(0.0, np.zeros((0, 3)), np.zeros((0, 3))))[1].shape == (0, 3)
    with pytest.raises(ValueError, match="expected two"):
        motion_frame(0.0, pos, vel[:10])
    for bad in (frame[:10], frame[:-4], frame[:12] + b"\x02\x00\x00\x00" + frame[16:]):
        with pytest.raises(ValueError, match="motion frame"):
            read_motion_frame(bad)
