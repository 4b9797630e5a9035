"""The controller's preflight failsafe check against the real SITL over loopback UDP:
``check_autopilot_failsafes`` reads PX4 and ArduPilot parameters (bytewise and C-cast
integers) through the Network and judges them."""

from __future__ import annotations

import socket
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest

from sitl_sim.config import FailsafeConfig, PortsConfig, SimConfig, VehicleConfig
from sitl_sim.simulator import Simulator
from swarmctl.flight.autopilot_failsafes import FailsafeRequirement, check_autopilot_failsafes
from swarmctl.link.clock import ScaledClock
from swarmctl.link.network import Network
from swarmctl.mission.schema import FailsafeSpec

SPEEDUP = 5.0
pytestmark = pytest.mark.timeout(60)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@asynccontextmanager
async def _fleet(fs: FailsafeConfig | None = None, gcs_id: int = 255) -> AsyncIterator[Network]:
    """PX4 vehicle 1 and ArduPilot vehicle 2 on one shared port, the Network listening there."""
    fs = fs or FailsafeConfig()
    port = _free_port()
    cfg = SimConfig(
        vehicles=(VehicleConfig(1, "px4"), VehicleConfig(2, "ardupilot", (0.0, 10.0, 0.0))),
        ports=PortsConfig(base_port=0, shared_port=port),
        failsafe=fs,
        speedup=SPEEDUP,
    )
    async with Network(clock=ScaledClock(SPEEDUP), system_id=gcs_id) as net:
        await net.open(f"udpin://127.0.0.1:{port}")
        async with Simulator(cfg):
            heard = await net.wait_for(lambda: all(net.vehicle(i).last_heartbeat for i in (1, 2)), 10.0)
            assert heard
            yield net


async def test_defaults_pass_and_values_are_decoded_per_autopilot() -> None:
    async with _fleet() as net:
        px4, px4_values = await check_autopilot_failsafes(net, 1, "px4", FailsafeSpec())
        ap, ap_values = await check_autopilot_failsafes(net, 2, "ardupilot", FailsafeSpec())
    assert px4 == [] and ap == []
    assert px4_values == {
        "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4.0, "COM_DL_LOSS_T": 10.0, "NAV_DLL_ACT": 2.0,
        "COM_FAIL_ACT_T": 5.0, "COM_DLL_EXCEPT": 0.0,
    }  # fmt: skip
    assert ap_values == {
        "GUID_TIMEOUT": 3.0, "FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 2.0, "SYSID_MYGCS": 255.0,
    }  # fmt: skip


async def test_badly_prepared_vehicles_fail_naming_the_parameter() -> None:
    fs = FailsafeConfig(px4_offboard_loss_action="hold", ardupilot_gcs_failsafe="disabled")
    async with _fleet(fs) as net:
        px4, _ = await check_autopilot_failsafes(net, 1, "px4", FailsafeRequirement())
        ap, values = await check_autopilot_failsafes(net, 2, "ardupilot", FailsafeRequirement())
    assert len(px4) == 1 and px4[0].startswith("COM_OBL_RC_ACT = 5 (Hold mode)"), px4
    assert len(ap) == 1 and ap[0].startswith("FS_GCS_ENABLE = 0 (Disabled)"), ap
    assert values["FS_GCS_ENABLE"] == 0.0


async def test_a_slow_gcs_failsafe_and_a_foreign_ground_station_id() -> None:
    fs = FailsafeConfig(ardupilot_gcs_timeout_s=5.0)
    async with _fleet(fs, gcs_id=250) as net:
        ap, _ = await check_autopilot_failsafes(net, 2, "ardupilot", FailsafeSpec())
    assert [p.split(" ")[0] for p in ap] == ["SYSID_MYGCS", "FS_GCS_TIMEOUT"], ap


async def test_parameters_the_vehicle_does_not_have_are_named() -> None:
    async with _fleet() as net:
        # The ArduPilot names asked of the PX4 vehicle: never answered.
        problems, values = await check_autopilot_failsafes(net, 1, "ardupilot", timeout_s=0.5, retries=1)
    assert values == {}
    assert [p.split(":")[0] for p in problems] == ["GUID_TIMEOUT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT"]
    assert all("not reported" in p for p in problems)
