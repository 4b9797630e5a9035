"""MAVSDK (v4 native binding, asyncio API) flies a SITL vehicle end to end over real UDP."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
from sitl_sim.simulator import Simulator
from tests.interop.conftest import free_udp_port

# MAVSDK's timeouts are wall-clock; 5x real time stays well inside them.
SPEEDUP = 5.0

pytestmark = pytest.mark.timeout(60)


@asynccontextmanager
async def _one_vehicle(flavour: str) -> AsyncIterator[tuple[SimConfig, Simulator, System]]:
    """One vehicle of ``flavour`` at SPEEDUP, and MAVSDK connected to it as a ground station."""
    port = free_udp_port()
    vehicles = (VehicleConfig(1, flavour),)  # type: ignore[arg-type]
    cfg = SimConfig(vehicles=vehicles, ports=PortsConfig(base_port=port), speedup=SPEEDUP)
    async with Simulator(cfg) as sim:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None
            yield cfg, sim, system


async def _first(agen, predicate, timeout_s: float):
    async def scan():
        async for item in agen:
            if predicate(item):
                return item
        return None

    return await asyncio.wait_for(scan(), timeout_s)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_mavsdk_arms_takes_off_flies_offboard_lands_and_disarms(flavour: str) -> None:
    async with _one_vehicle(flavour) as (cfg, sim, system):
        assert await system.get_system_id() == 1
        telemetry = TelemetryAsync(system)
        action = ActionAsync(system)
        offboard = OffboardAsync(system)

        assert await _first(telemetry.subscribe_health_all_ok(), bool, 10.0)
        health = await telemetry.health()
        assert health.is_global_position_ok and health.is_home_position_ok
        assert health.is_local_position_ok and health.is_armable
        home = await _first(telemetry.subscribe_home(), lambda h: True, 5.0)
        assert abs(home.latitude_deg - cfg.home.lat_deg) < 1e-6

        await action.arm()
        assert await _first(telemetry.subscribe_armed(), bool, 5.0)
        await action.takeoff()
        pos = await _first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 1.5, 15.0)
        assert pos is not None
        assert await _first(telemetry.subscribe_in_air(), bool, 5.0)

        north_before = sim.truth(1).position_ned_m[0]
        # MAVSDK's standard pattern: one setpoint, then start (PX4 needs one younger than
        # COM_OF_LOSS_T; MAVSDK keeps streaming it at 20 Hz from then on).
        await offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        await offboard.start()
        assert await offboard.is_active()
        vel = await _first(telemetry.subscribe_velocity_ned(), lambda v: v.north_m_s > 1.8, 10.0)
        assert abs(vel.east_m_s) < 0.1 and abs(vel.down_m_s) < 0.2
        await asyncio.sleep(2.0 / SPEEDUP)
        truth = sim.truth(1)
        assert truth.mode == ("OFFBOARD" if flavour == "px4" else "GUIDED")
        assert truth.position_ned_m[0] - north_before > 2.0
        await offboard.stop()

        await action.land()
        assert await _first(telemetry.subscribe_armed(), lambda a: not a, 20.0) is False
        truth = sim.truth(1)
        assert not truth.armed and truth.position_ned_m[2] == 0.0
        assert not truth.crashed


async def test_mavsdk_sees_every_system_on_a_shared_port() -> None:
    port = free_udp_port()
    cfg = SimConfig(
        vehicles=tuple(VehicleConfig(i + 1, "px4", (0.0, 5.0 * i, 0.0)) for i in range(3)),
        ports=PortsConfig(base_port=0, shared_port=port),
        speedup=SPEEDUP,
    )
    async with Simulator(cfg) as sim:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            for _ in range(100):
                systems = await mavsdk.get_systems()
                if len(systems) == 3:
                    break
                await asyncio.sleep(0.05)
            ids = sorted([await s.get_system_id() for s in systems])
            assert ids == [1, 2, 3]
            # arming one of them through the shared link arms that one only
            by_id = {await s.get_system_id(): s for s in systems}
            await ActionAsync(by_id[2]).arm()
            assert [sim.truth(i).armed for i in (1, 2, 3)] == [False, True, False]


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_mavsdk_sets_and_gets_parameters_and_the_takeoff_altitude_is_flown(flavour: str) -> None:
    async with _one_vehicle(flavour) as (_cfg, sim, system):
        name, value = ("COM_OF_LOSS_T", 4.0) if flavour == "px4" else ("FS_GCS_TIMEOUT", 4.0)
        int_name, int_value = ("NAV_DLL_ACT", 3) if flavour == "px4" else ("FS_GCS_ENABLE", 1)
        param = ParamAsync(system)
        action = ActionAsync(system)
        telemetry = TelemetryAsync(system)

        await param.set_param_float(name, value)  # raises ParamError unless answered with it
        assert await param.get_param_float(name) == value
        await param.set_param_int(int_name, int_value)
        assert await param.get_param_int(int_name) == int_value
        with pytest.raises(ParamError):
            await param.set_param_float("NO_SUCH_PARAM", 1.0)
        ap = sim.by_system_id[1]
        if flavour == "px4":
            assert ap.profile.setpoint_timeout_s == 4.0 and ap.fs.px4_dl_loss_action == "land"
        else:
            assert ap.fs.ardupilot_gcs_timeout_s == 4.0 and ap.fs.ardupilot_gcs_failsafe == "rtl"

        # Action.set_takeoff_altitude: MIS_TAKEOFF_ALT on PX4 (MAVSDK keeps it itself for ArduPilot)
        await action.set_takeoff_altitude(6.0)
        assert await action.get_takeoff_altitude() == pytest.approx(6.0)
        if flavour == "px4":
            assert ap.fs.takeoff_alt_m == 6.0  # through PARAM_SET, as PX4 takes it
        assert await _first(telemetry.subscribe_health_all_ok(), bool, 10.0)
        await action.arm()
        await action.takeoff()
        pos = await _first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 5.5, 20.0)
        assert pos is not None
        await asyncio.sleep(2.0 / SPEEDUP)
        assert abs(-sim.truth(1).position_ned_m[2] - 6.0) < 0.4


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_mavsdk_goto_location_flies_there_and_holds(flavour: str) -> None:
    async with _one_vehicle(flavour) as (_cfg, sim, system):
        action = ActionAsync(system)
        telemetry = TelemetryAsync(system)
        assert await _first(telemetry.subscribe_health_all_ok(), bool, 10.0)
        await action.arm()
        await action.takeoff()
        assert await _first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 2.0, 20.0)
        here = await _first(telemetry.subscribe_position(), lambda p: True, 5.0)
        # 15 m north, 3 m higher: 1 m of latitude is 1 / 111 320 degrees
        lat = here.latitude_deg + 15.0 / 111_320.0
        await action.goto_location(lat, here.longitude_deg, here.absolute_altitude_m + 3.0, float("nan"))
        start = sim.truth(1).position_ned_m
        deadline = asyncio.get_running_loop().time() + 30.0 / SPEEDUP + 5.0
        while asyncio.get_running_loop().time() < deadline:
            here = sim.truth(1).position_ned_m
            if abs(here[0] - start[0] - 15.0) < 0.6 and abs(here[2] - start[2] + 3.0) < 0.6:
                break
            await asyncio.sleep(0.05)
        truth = sim.truth(1)
        assert abs(truth.position_ned_m[0] - start[0] - 15.0) < 0.6
        assert abs(truth.position_ned_m[2] - start[2] + 3.0) < 0.6
        assert truth.mode == ("AUTO.LOITER" if flavour == "px4" else "GUIDED")


def _plan_point(home, north_m: float, east_m: float) -> tuple[float, float]:
    return home.lat_deg + north_m / 111_320.0, home.lon_deg + east_m / 75_000.0


async def test_mavsdk_mission_plugin_uploads_downloads_and_flies_a_px4_mission() -> None:
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan

    async with _one_vehicle("px4") as (cfg, sim, system):
        nan = float("nan")

        def item(north_m: float, east_m: float, alt_m: float, action: object) -> MissionItem:
            lat, lon = _plan_point(cfg.home, north_m, east_m)
            return MissionItem(
                lat,
                lon,
                alt_m,
                nan,
                True,
                nan,
                nan,
                MissionItem.CameraAction.NONE,
                nan,
                nan,
                1.0,
                nan,
                nan,
                action,
            )

        fly = MissionItem.VehicleAction.NONE
        plan = MissionPlan(
            [
                item(0.0, 0.0, 6.0, MissionItem.VehicleAction.TAKEOFF),
                item(15.0, 0.0, 6.0, fly),
                item(15.0, 7.5, 6.0, fly),
                item(15.0, 7.5, 0.0, MissionItem.VehicleAction.LAND),
            ]
        )
        mission = MissionAsync(system)
        telemetry = TelemetryAsync(system)
        await mission.upload_mission(plan)
        back = await mission.download_mission()
        assert len(back.mission_items) == 4
        assert abs(back.mission_items[1].latitude_deg - plan.mission_items[1].latitude_deg) < 1e-6
        assert await _first(telemetry.subscribe_health_all_ok(), bool, 10.0)
        await ActionAsync(system).arm()
        await mission.start_mission()
        assert await _first(mission.subscribe_mission_progress(), lambda p: p.current == p.total, 60.0)
        assert await _first(telemetry.subscribe_armed(), lambda a: not a, 30.0) is False
        truth = sim.truth(1)
        assert abs(truth.position_ned_m[0] - 15.0) < 0.6 and abs(truth.position_ned_m[1] - 7.5) < 0.6
        assert truth.position_ned_m[2] == 0.0 and not truth.crashed


async def test_mavsdk_mission_raw_flies_an_ardupilot_mission_with_home_at_item_zero() -> None:
    # ArduPilot keeps home as item 0 (AP_Mission::read_cmd_from_storage returns home for index 0):
    # MAVSDK 4.1's high-level Mission plugin neither sends a placeholder for it nor accepts the
    # GLOBAL-frame home item on download, so for ArduPilot the raw plugin is the standard pattern,
    # as it is for QGroundControl and MAVProxy (a placeholder at 0).
    from mavsdk.asyncio.plugins.mission_raw import MissionItem, MissionRawAsync

    async with _one_vehicle("ardupilot") as (cfg, sim, system):
        rel = 6  # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT

        def raw(
            seq: int, command: int, north_m: float, east_m: float, alt_m: float, frame: int = rel
        ) -> MissionItem:
            lat, lon = _plan_point(cfg.home, north_m, east_m)
            return MissionItem(
                seq,
                frame,
                command,
                int(seq == 1),
                1,
                0.0,
                0.0,
                0.0,
                float("nan"),
                round(lat * 1e7),
                round(lon * 1e7),
                alt_m,
                0,
            )

        items = [
            raw(0, 16, 0.0, 0.0, 0.0, frame=0),
            raw(1, 22, 0.0, 0.0, 6.0),
            raw(2, 16, 12.0, -6.0, 6.0),
            raw(3, 20, 0.0, 0.0, 0.0),
        ]
        mission = MissionRawAsync(system)
        telemetry = TelemetryAsync(system)
        await mission.upload_mission(items)
        back = await mission.download_mission()
        assert [b.command for b in back] == [16, 22, 16, 20]
        assert (back[0].x, back[0].y) == (round(cfg.home.lat_deg * 1e7), round(cfg.home.lon_deg * 1e7))
        assert back[2].x == items[2].x and back[2].y == items[2].y
        assert await _first(telemetry.subscribe_health_all_ok(), bool, 10.0)
        await ActionAsync(system).arm()
        await mission.start_mission()
        assert await _first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 5.0, 30.0)
        assert await _first(telemetry.subscribe_armed(), lambda a: not a, 60.0) is False
        truth = sim.truth(1)
        assert np.hypot(truth.position_ned_m[0], truth.position_ned_m[1]) < 0.6  # RTL: landed at home
        assert truth.position_ned_m[2] == 0.0 and not truth.crashed


@pytest.mark.parametrize(("flavour", "hold_mode", "rtl_mode"), [("px4", "AUTO.LOITER", "AUTO.RTL"),
                                                               ("ardupilot", "BRAKE", "RTL")])  # fmt: skip
async def test_mavsdk_hold_and_return_to_launch(flavour: str, hold_mode: str, rtl_mode: str) -> None:
    # MAVSDK 4.1 asks ArduPilot Copter for BRAKE when told to hold, PX4 for AUTO.LOITER.
    async with _one_vehicle(flavour) as (cfg, sim, system):
        action = ActionAsync(system)
        telemetry = TelemetryAsync(system)
        assert await _first(telemetry.subscribe_health_all_ok(), bool, 10.0)
        await action.arm()
        await action.takeoff()
        assert await _first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 2.0, 20.0)
        lat, lon = _plan_point(cfg.home, 12.0, 0.0)
        here = await _first(telemetry.subscribe_position(), lambda p: True, 5.0)
        await action.goto_location(lat, lon, here.absolute_altitude_m, float("nan"))
        assert await _first(
            telemetry.subscribe_position(),
            lambda p: p.latitude_deg > cfg.home.lat_deg + 5 / 111_320,
            20.0,
        )
        await action.hold()
        assert sim.truth(1).mode == hold_mode
        await asyncio.sleep(4.0 / SPEEDUP)
        assert np.linalg.norm(sim.truth(1).velocity_ned_m_s) < 0.3  # holding
        await action.return_to_launch()
        assert sim.truth(1).mode == rtl_mode
        assert await _first(telemetry.subscribe_armed(), lambda a: not a, 60.0) is False
        assert np.hypot(*sim.truth(1).position_ned_m[:2]) < 0.6 and not sim.truth(1).crashed
