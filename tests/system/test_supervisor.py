"""System tier: the flight supervisor against the SITL over real loopback UDP.

Every claim is judged by the SITL's ground truth (``Simulator.truth``: mode, armed,
landed state, crashes), not by the controller's own view.
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import pytest

from sitl_sim.simulator import Simulator
from swarmctl.commands.fly import fly
from swarmctl.control import ControlLoop
from swarmctl.flight import Flight
from swarmctl.vehicle_fsm import State
from tests.system.harness import fly_against_sitl, load_on_free_ports, wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(150)]

ON_GROUND = 1
FAR = [{"name": "far", "north_m": 150.0, "east_m": 0.0, "arrival_radius_m": 5.0}]


def _landed(sim: Simulator, system_id: int) -> bool:
    t = sim.truth(system_id)
    return not t.armed and t.landed_state == ON_GROUND and not t.crashed


def _airborne(sim: Simulator, system_id: int) -> bool:
    t = sim.truth(system_id)
    return t.armed and -t.position_ned_m[2] > 3.0 and not t.crashed


def _small(**overrides: Any):
    """Three PX4 vehicles on one port, no obstacles, at 4x: a short flight."""
    doc: dict[str, Any] = {
        "vehicles": [{"count": 3, "id": "px4-{n}", "url": "udpin://127.0.0.1:14550", "system_id": 1}],
        "obstacles": [],
        "sitl": {"speedup": 4.0, "layout": {"type": "line", "spacing_m": 4.0}},
    }
    doc.update(overrides)
    return load_on_free_ports("shared-port.yaml", **doc)


def _break_ticks_after(monkeypatch: pytest.MonkeyPatch, flocking_ticks: int) -> dict[str, float]:
    """ControlLoop.tick raises once the flock has ticked ``flocking_ticks`` times."""
    real = ControlLoop.tick
    seen: dict[str, float] = {}

    def tick(self: ControlLoop, now: float) -> Any:
        if self.flocking:
            seen["n"] = seen.get("n", 0) + 1
            if seen["n"] > flocking_ticks:
                seen.setdefault("wall_s", time.monotonic())
                raise RuntimeError("injected tick failure")
        return real(self, now)

    monkeypatch.setattr(ControlLoop, "tick", tick)
    return seen


async def test_an_exception_in_a_tick_lands_every_vehicle_within_2_s(monkeypatch):
    mission = _small(waypoints=FAR, geofence=None)
    broken = _break_ticks_after(monkeypatch, 40)
    landing_after_s: dict[int, float] = {}

    async def watch(flight: Flight, sim: Simulator) -> None:
        await wait_until(lambda: "wall_s" in broken, 60.0)
        ids = [v.system_id for v in mission.vehicles]
        while len(landing_after_s) < len(ids):
            for sid in ids:
                if sid not in landing_after_s and "LAND" in sim.truth(sid).mode.upper():
                    landing_after_s[sid] = (time.monotonic() - broken["wall_s"]) * sim.config.speedup
            await asyncio.sleep(0.01)

    report, sim, _ = await fly_against_sitl(mission, during=watch)
    assert report.exit_status == 4
    assert any("injected tick failure" in f and "control-loop" in f for f in report.fatal)
    # Every vehicle was in a land mode within 2 s (sim time) of the failure, and is down.
    assert len(landing_after_s) == 3, landing_after_s
    assert max(landing_after_s.values()) < 2.0, landing_after_s
    assert all(_landed(sim, v.system_id) for v in mission.vehicles)
    assert sim.events == []


async def test_a_dead_tick_exits_4_with_the_summary_written(monkeypatch, tmp_path):
    mission = _small(waypoints=FAR, geofence=None,
                     log={"directory": str(tmp_path / "logs"), "tlog": False, "trace": False})  # fmt: skip
    _break_ticks_after(monkeypatch, 40)
    summary = tmp_path / "summary.json"
    code = await asyncio.wait_for(fly(mission, sitl=True, summary_path=summary, view=False), 120)
    assert code == 4
    data = json.loads(summary.read_text())
    assert "exit status 4" in data["notes"]
    assert any("injected tick failure" in n for n in data["notes"])
    assert all(v["final_phase"] == "landed" for v in data["vehicles"]), data["vehicles"]


async def test_an_operator_land_survives_the_end_action_hold():
    mission = _small(end="hold", waypoints=[{"name": "goal", "north_m": 30.0, "east_m": 0.0,
                                             "arrival_radius_m": 5.0}])  # fmt: skip

    async def land_one(flight: Flight, sim: Simulator) -> None:
        await wait_until(lambda: flight.loop.flocking, 60.0)
        await asyncio.sleep(0.5)
        flight.command_vehicle("px4-2", "land")

    report, sim, flight = await fly_against_sitl(mission, during=land_one)
    assert report.completed, report.stop_reason
    by_id = {v.vehicle_id: v for v in report.vehicles}
    landed = by_id.pop("px4-2")
    assert landed.status == "landed" and landed.phases[-1].phase == "land" and landed.phases[-1].ok
    assert not any(p.phase == "hold" for p in landed.phases)  # never re-commanded to hold
    assert _landed(sim, 2)
    for v in by_id.values():  # the others arrived and hold at the goal, as the mission says
        assert v.arrived and v.status == "holding"
        assert _airborne(sim, v.system_id) and "LOITER" in sim.truth(v.system_id).mode.upper()
    fsm = flight.vehicles[1].fsm
    assert fsm.intent == "land" and fsm.commanded == "land"
    assert report.exit_status == 0  # an operator's choice is not a failure
    assert sim.events == []


async def test_a_stale_vehicle_rejoins_the_flock_when_its_link_returns():
    mission = load_on_free_ports(
        "link-loss.yaml",
        sitl={"speedup": 4.0, "layout": {"type": "grid", "spacing_m": 4.0}},  # no fault: we cut it
    )

    async def cut_and_restore(flight: Flight, sim: Simulator) -> None:
        await wait_until(lambda: flight.loop.flocking, 60.0)
        await asyncio.sleep(1.0 / sim.config.speedup)
        sim.silence(3)
        v3 = flight.vehicles[2]
        await wait_until(lambda: v3.fsm.state is State.STALE, 10.0)
        await asyncio.sleep(1.0 / sim.config.speedup)  # 2 s of silence in all (lost after 3 s)
        sim.resume_link(3)

    report, sim, flight = await fly_against_sitl(mission, during=cut_and_restore)
    assert report.completed, report.stop_reason
    v3 = report.vehicles[2]
    assert v3.rejoined == 1 and v3.arrived and not v3.lost
    states = [t.after for t in flight.vehicles[2].fsm.history]
    assert [s for s in states if s in (State.STALE, State.REJOINING, State.FLOCKING)][-3:] == [
        State.STALE, State.REJOINING, State.FLOCKING,
    ]  # fmt: skip
    assert all(v.arrived and v.status == "landed" and not v.failure for v in report.vehicles)
    assert report.exit_status == 0
    assert all(_landed(sim, v.system_id) for v in mission.vehicles)
    assert sim.events == []


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_takeoff_on_a_50_percent_loss_link_lands_nobody_by_mistake(autopilot, seed):
    mission = _small(
        vehicles=[{"count": 3, "id": "v{n}", "url": "udpin://127.0.0.1:14550", "system_id": 1,
                   "autopilot": autopilot}],
        waypoints=[{"name": "near", "north_m": 12.0, "east_m": 0.0, "arrival_radius_m": 5.0}],
        end="hold",
        phases={"takeoff": {"timeout_s": 20.0, "retries": 3}, "mode": {"timeout_s": 5.0, "retries": 5},
                "arm": {"timeout_s": 5.0, "retries": 5}, "preflight": {"timeout_s": 20.0}},
        failsafe={"stale_after_s": 1.5, "lost_after_s": 5.0},
    )  # fmt: skip
    faults = [{"kind": "link", "loss_fraction": 0.5}]
    report, sim, flight = await fly_against_sitl(mission, sitl_overrides={"faults": faults, "seed": seed})
    for fv, v in zip(flight.vehicles, report.vehicles, strict=True):
        takeoff = [p for p in v.phases if p.phase == "takeoff"]
        assert takeoff and all(p.ok for p in takeoff), v.phases
        assert State.FLOCKING in [t.after for t in fv.fsm.history], fv.fsm.history
        assert not any(p.phase == "land" for p in v.phases), v.phases  # nobody put down
        assert _airborne(sim, v.system_id), sim.truth(v.system_id)
    assert report.completed, report.stop_reason
    assert sim.events == []
