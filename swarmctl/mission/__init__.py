"""Mission files: the schema (``schema``), validation (``parse`` for the top level and small
sections, ``vehicles``, ``sitl``, ``checks`` across sections) and file loading (``load``).

``load_mission(path) -> Mission`` reads and validates a YAML mission;
``parse_mission(dict, source) -> Mission`` validates an already-parsed document.
Everything in a :class:`Mission` is SI units in local NED metres about
``Mission.origin``. The format is documented field by field in docs/mission-format.md.
"""

from __future__ import annotations

from swarmctl.mission.load import load_mission, read_yaml
from swarmctl.mission.parse import parse_link_url, parse_mission
from swarmctl.mission.schema import (
    FailsafeSpec,
    FlockingSpec,
    GeofenceSpec,
    GroundStationSpec,
    LinkUrl,
    LogSpec,
    Mission,
    MqttSpec,
    MqttTlsSpec,
    PhaseLimit,
    PhasesSpec,
    SitlFault,
    SitlSpec,
    SitlVehicle,
    VehicleSpec,
    Waypoint,
)

__all__ = [
    "FailsafeSpec",
    "FlockingSpec",
    "GeofenceSpec",
    "GroundStationSpec",
    "LinkUrl",
    "LogSpec",
    "Mission",
    "MqttSpec",
    "MqttTlsSpec",
    "PhaseLimit",
    "PhasesSpec",
    "SitlFault",
    "SitlSpec",
    "SitlVehicle",
    "VehicleSpec",
    "Waypoint",
    "load_mission",
    "parse_link_url",
    "parse_mission",
    "read_yaml",
]
