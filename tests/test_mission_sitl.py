"""Every shipped mission's sitl section turns into a config the bundled SITL accepts."""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl_sim.config import config_from_dict
from swarmctl.flight.sitl import sitl_config
from swarmctl.mission import load_mission
from tests.test_mission import FLIGHT_MISSIONS

REPO = Path(__file__).resolve().parents[1]
MISSIONS = [REPO / "missions" / f"{name}.yaml" for name in FLIGHT_MISSIONS]


@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.name)
def test_sitl_section_builds_a_valid_sitl_config(path: Path) -> None:
    mission = load_mission(path)
    cfg = config_from_dict(sitl_config(mission), str(path))
    assert cfg.system_ids == tuple(v.system_id for v in mission.vehicles)
    assert [v.flavour for v in cfg.vehicles] == [v.autopilot for v in mission.vehicles]
    assert cfg.home.lat_deg == mission.origin.lat_deg
    assert len(cfg.obstacles) == len(mission.obstacles)
    assert mission.sitl is not None
    assert len(cfg.faults) == len(mission.sitl.faults)


def test_the_link_loss_mission_silences_one_vehicle() -> None:
    mission = load_mission(REPO / "missions" / "link-loss.yaml")
    cfg = config_from_dict(sitl_config(mission))
    assert [(f.kind, f.vehicle) for f in cfg.faults] == [("link_silent", 3)]


def test_the_different_origins_mission_offsets_ekf_origins() -> None:
    mission = load_mission(REPO / "missions" / "different-origins.yaml")
    cfg = config_from_dict(sitl_config(mission))
    offsets = {v.system_id: v.origin_offset_ned_m for v in cfg.vehicles}
    assert offsets[1] == (0.0, 0.0, 0.0) and offsets[3] == (-60.0, 15.0, -3.0)


def test_the_shared_port_mission_uses_one_port() -> None:
    mission = load_mission(REPO / "missions" / "shared-port.yaml")
    cfg = config_from_dict(sitl_config(mission))
    assert cfg.ports.shared_port == 14550
