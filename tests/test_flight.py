"""Flight phases against scripted autopilots on loopback UDP: retries, ordering, per-vehicle results."""

from __future__ import annotations

import asyncio
import socket
from typing import Any

from swarmctl.flight import Flight
from swarmctl.link.network import Network
from swarmctl.mission import parse_mission
from tests.link.fake_autopilot import FakeAutopilot


def _free_udp_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _mission(ports: list[int], autopilot: str = "px4", **extra: Any):
    doc: dict[str, Any] = {
        "name": "phases",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "altitude_m": 3.0,
        "vehicles": [
            {"id": f"v{i + 1}", "url": f"udpin://127.0.0.1:{p}", "system_id": i + 1, "autopilot": autopilot}
            for i, p in enumerate(ports)
        ],
        "waypoints": [{"north_m": 8.0, "east_m": 0.0, "arrival_radius_m": 3.0}],
        "flocking": {
            "scheme": "adaptive",
            "perception_radius_m": 10.0,
            "separation_range_m": 4.0,
            "avoidance_range_m": 4.0,
            "max_speed_m_s": 5.0,
        },
        "phases": {
            "connect": {"timeout_s": 3.0},
            "preflight": {"timeout_s": 3.0},
            "takeoff": {"timeout_s": 8.0, "retries": 0},
        },
        "end": "land",
    }
    doc.update(extra)
    return parse_mission(doc)


async def _fly(mission, fakes_spec: list[dict[str, Any]], ports: list[int]):
    async with Network() as net:
        flight = Flight(mission, net)
        fakes = []
        task = asyncio.create_task(flight.run())
        await asyncio.sleep(0.05)  # let the links open before the vehicles speak
        for i, spec in enumerate(fakes_spec):
            if spec.get("absent"):
                continue
            f = FakeAutopilot(i + 1, ("127.0.0.1", ports[i]), **spec)
            f.east_m = 5.0 * i  # a flock's spacing: closer, the guard slows them
            fakes.append(await f.start())
        try:
            report = await asyncio.wait_for(task, 40.0)
        finally:
            for f in fakes:
                f.close()
        return report, fakes, flight


async def test_offboard_denied_once_then_accepted_and_the_flight_completes():
    ports = _free_udp_ports(2)
    mission = _mission(ports)
    report, fakes, _ = await _fly(mission, [{"deny_mode_changes": 1}, {}], ports)
    assert report.completed, report.stop_reason
    v1 = report.vehicles[0]
    mode = next(p for p in v1.phases if p.phase == "mode")
    assert mode.ok and mode.attempts == 2
    assert "TEMPORARILY_REJECTED" in mode.detail
    other = next(p for p in report.vehicles[1].phases if p.phase == "mode")
    assert other.ok and other.attempts == 1
    # OFFBOARD was asked for with PX4's numbers; then AUTO.LAND at the end.
    assert fakes[0].mode_requests[0] == (129.0, 6.0, 0.0)
    assert fakes[0].mode_requests[-1] == (129.0, 4.0, 6.0)
    assert all(v.arrived and v.status == "landed" for v in report.vehicles)
    assert report.exit_status == 0
    assert all(not f.armed and f.up_m == 0.0 for f in fakes)  # landed and disarmed
    assert [p.phase for p in v1.phases] == [
        "connect", "preflight", "arm", "takeoff", "mode", "land",
    ]  # fmt: skip
    # Setpoints streamed before OFFBOARD was requested: the vehicle saw them first.
    first_sp = next(i for i, m in enumerate(fakes[1].received)
                    if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")  # fmt: skip
    first_mode = next(i for i, m in enumerate(fakes[1].received)
                      if m.get_type() == "COMMAND_LONG" and m.command == 176)  # fmt: skip
    assert first_sp < first_mode


async def test_ardupilot_enters_guided_before_arming_and_takes_off_relative():
    ports = _free_udp_ports(1)
    mission = _mission(ports, autopilot="ardupilot")
    report, fakes, _ = await _fly(mission, [{"flavour": "ardupilot"}], ports)
    assert report.completed, report.stop_reason
    assert [p.phase for p in report.vehicles[0].phases][:5] == [
        "connect", "preflight", "mode", "arm", "takeoff",
    ]  # fmt: skip
    takeoff = next(m for m in fakes[0].commands if m.command == 22)
    assert takeoff.param7 == 3.0  # relative to home for ArduPilot
    assert fakes[0].mode_requests[0] == (1.0, 4.0, 0.0)  # GUIDED while disarmed
    assert fakes[0].mode_requests[-1][1] == 9.0  # LAND


async def test_a_silent_vehicle_fails_connect_and_the_others_still_fly():
    ports = _free_udp_ports(3)
    mission = _mission(ports)
    report, _, _ = await _fly(mission, [{}, {"absent": True}, {}], ports)
    assert report.completed
    missing = report.vehicles[1]
    assert missing.status == "failed" and "no heartbeat" in missing.reason
    assert [p.phase for p in missing.phases] == ["connect"]
    assert report.vehicles[0].arrived and report.vehicles[2].arrived
    assert list(report.to_dict()["failed"]) == ["v2"]
    assert report.exit_status == 3  # a vehicle did not fly


async def test_operator_stop_during_flock_lands_everyone():
    ports = _free_udp_ports(2)
    mission = _mission(ports, waypoints=[{"north_m": 300.0, "east_m": 0.0}])
    async with Network() as net:
        flight = Flight(mission, net)
        task = asyncio.create_task(flight.run())
        await asyncio.sleep(0.05)
        fakes = []
        for i, p in enumerate(ports):
            f = FakeAutopilot(i + 1, ("127.0.0.1", p))
            f.east_m = 5.0 * i  # apart: two vehicles in one place are held by the guard
            fakes.append(await f.start())
        for _ in range(400):
            if flight.loop.flocking:
                break
            await asyncio.sleep(0.05)
        assert flight.loop.flocking
        await asyncio.sleep(0.5)
        flight.request_stop(reason="test operator")
        report = await asyncio.wait_for(task, 20.0)
        for f in fakes:
            f.close()
    assert not report.completed and report.stop_reason == "test operator"
    assert all(not f.armed for f in fakes)
    assert all(v.status == "landed" for v in report.vehicles)
    assert report.exit_status == 1  # ended early, nobody failed
    assert all(f.north_m > 0.5 for f in fakes)  # they did flock north before the stop


async def test_abort_on_vehicle_failure_stops_the_mission_and_lands_the_rest():
    ports = _free_udp_ports(2)
    mission = _mission(ports, failsafe={"abort_on_vehicle_failure": True})
    report, fakes, _ = await _fly(mission, [{}, {"absent": True}], ports)
    assert not report.completed
    assert "v2 failed connect; mission aborts" in report.stop_reason
    assert report.vehicles[1].status == "failed"
    assert not fakes[0].armed and fakes[0].up_m == 0.0  # v1 never flew, or landed


async def test_end_action_hold_puts_px4_in_auto_loiter():
    ports = _free_udp_ports(1)
    mission = _mission(ports, end="hold")
    report, fakes, _ = await _fly(mission, [{}], ports)
    assert report.completed
    v = report.vehicles[0]
    assert v.status == "holding" and v.phases[-1].phase == "hold" and v.phases[-1].ok
    assert fakes[0].mode_requests[-1] == (129.0, 4.0, 3.0)  # AUTO.LOITER, still armed
    assert fakes[0].armed and fakes[0].up_m > 2.0
    assert report.problems == []


async def test_vehicle_with_the_wrong_autopilot_fails_connect():
    ports = _free_udp_ports(2)
    mission = _mission(ports)  # both px4
    report, _, _ = await _fly(mission, [{}, {"flavour": "ardupilot"}], ports)
    assert report.completed
    wrong = report.vehicles[1]
    assert wrong.status == "failed" and [p.phase for p in wrong.phases] == ["connect"]
    assert "is not px4" in wrong.reason
    assert any("not the expected 12" in p for p in report.problems)
    assert report.vehicles[0].arrived


async def test_a_control_loop_that_stops_ticking_is_caught_by_the_watchdog(monkeypatch):
    from swarmctl.control import ControlLoop

    real_tick = ControlLoop.tick

    async def stalling_run(self, should_stop):
        for _ in range(10000):  # ticks until the flock starts, then hangs without an exception
            if self.flocking:
                await asyncio.Event().wait()
            self.last_tick_s = self.clock.now()
            real_tick(self, self.clock.now())
            await self.clock.sleep(self.period_s)

    monkeypatch.setattr(ControlLoop, "run", stalling_run)
    ports = _free_udp_ports(2)
    mission = _mission(ports, waypoints=[{"north_m": 300.0, "east_m": 0.0}])
    report, fakes, _ = await _fly(mission, [{}, {}], ports)
    assert report.exit_status == 4
    assert any("watchdog" in f and "stopped ticking" in f for f in report.fatal), report.fatal
    assert all(v.status == "landed" for v in report.vehicles)
    assert all(not f.armed and f.up_m == 0.0 for f in fakes)  # the stop action put them down
