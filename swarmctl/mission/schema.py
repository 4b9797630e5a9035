"""The validated mission: frozen dataclasses, SI units, local NED metres about the origin.

This module owns the *shape* of a mission once it has been validated; parsing and
checking live in :mod:`swarmctl.mission.parse`. Every length is metres, every
time seconds, every speed m/s. Horizontal positions are (north_m, east_m) in the
shared swarm frame, a local tangent plane at ``Mission.origin``. Altitudes are
metres above the origin, positive up (so NED down = -altitude_m).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from swarmctl.flocking import FlockParams
    from swarmctl.frames import GeoPoint
    from swarmctl.obstacles import Shape

__all__ = [
    "AUTOPILOTS",
    "COMMAND_ACTIONS",
    "END_ACTIONS",
    "FENCE_ACTIONS",
    "LINK_SCHEMES",
    "PHASES",
    "SCHEMES",
    "Autopilot",
    "EndAction",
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
]

Autopilot = Literal["px4", "ardupilot"]
EndAction = Literal["land", "hold", "rtl"]
FenceAction = Literal["hold", "land", "rtl"]
Scheme = Literal["adaptive", "conventional"]
LinkScheme = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]

AUTOPILOTS: tuple[str, ...] = ("px4", "ardupilot")
END_ACTIONS: tuple[str, ...] = ("land", "hold", "rtl")
FENCE_ACTIONS: tuple[str, ...] = ("hold", "land", "rtl")
SCHEMES: tuple[str, ...] = ("adaptive", "conventional")
LINK_SCHEMES: tuple[str, ...] = ("udpin", "udpout", "tcp", "tcpin", "serial")
# operator commands over MQTT (docs/telemetry.md#operator-commands)
COMMAND_ACTIONS: tuple[str, ...] = ("land", "hold", "rtl", "resume")
PHASES: tuple[str, ...] = ("connect", "preflight", "arm", "takeoff", "mode", "flock", "land")


@dataclass(frozen=True)
class LinkUrl:
    """A parsed connection URL. ``udpin``/``tcpin`` listen locally; ``udpout``/``tcp`` dial out.

    ``host``/``port`` are set for network schemes, ``device``/``baud`` for serial.
    ``url`` is the normalised text; vehicles whose ``url`` is equal share one link.
    """

    scheme: LinkScheme
    url: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    @property
    def pymavlink_device(self) -> str:
        """The same endpoint in pymavlink's ``mavlink_connection`` spelling."""
        if self.scheme == "serial":
            return str(self.device)
        return f"{self.scheme}:{self.host}:{self.port}"

    @property
    def listens(self) -> bool:
        return self.scheme in ("udpin", "tcpin")


@dataclass(frozen=True)
class VehicleSpec:
    id: str
    url: str                         # normalised, e.g. "udpin://127.0.0.1:14540"
    link: LinkUrl
    system_id: int                   # MAVLink system id, 1..254
    component_id: int = 1            # autopilot component
    autopilot: Autopilot = "px4"
    altitude_m: float = 10.0         # this vehicle's flight altitude above the origin (resolved)
    # Never printed: repr=False keeps the key out of logs and tracebacks.
    signing_key: bytes | None = field(default=None, repr=False)
    signing_key_source: str | None = None   # "file:/path" or "env:NAME", for messages


@dataclass(frozen=True)
class Waypoint:
    north_m: float
    east_m: float
    arrival_radius_m: float = 5.0
    name: str = ""


@dataclass(frozen=True)
class FlockingSpec:
    scheme: Scheme
    params: FlockParams
    obstacle_spacing_m: float = 1.0       # spacing of boundary points sampled from known obstacles
    sensed_obstacles: bool = True         # feed OBSTACLE_DISTANCE returns to the avoidance rule
    altitude_gain_1_s: float = 1.0        # vertical velocity = gain * altitude error, clipped
    max_climb_m_s: float = 1.5


@dataclass(frozen=True)
class FailsafeSpec:
    stale_after_s: float = 1.0            # telemetry older than this: vehicle held, excluded
    stale_action: FenceAction = "hold"
    lost_after_s: float = 5.0             # no heartbeat for this long: vehicle reported lost
    abort_on_vehicle_failure: bool = False  # one vehicle failing a phase ends the whole flight
    min_separation_m: float = 1.0         # pairs closer than this are reported as conflicts
    min_vehicles: int = 1                 # fewer vehicles than this left flying: end the flight
    # Preflight reads the autopilot's own failsafe parameters (PX4 COM_OBL_RC_ACT...,
    # ArduPilot FS_GCS_ENABLE...): a dead ground station must make a vehicle in
    # OFFBOARD/GUIDED start a land or return within autopilot_failsafe_max_s.
    require_autopilot_failsafes: bool = True   # False: such a vehicle flies, with a warning
    autopilot_failsafe_max_s: float = 2.0
    # The separation guard (swarmctl/guard.py) between the law and the setpoints: no pair
    # closer than min_separation_m, given each vehicle's braking, the command delay
    # (measured one-way latency + a control period + response_s) and its position error.
    guard: bool = True
    max_decel_m_s2: float = 3.0           # what a vehicle brakes with, planned on
    response_s: float = 0.3               # the autopilot's velocity response (time constant)
    position_error_m: float = 0.5         # GNSS/EKF position error assumed for every vehicle
    gnss_sigmas: float = 2.0              # the guard plans with this many x a reported GPS_RAW_INT.h_acc


@dataclass(frozen=True)
class GeofenceSpec:
    polygon_ne_m: tuple[tuple[float, float], ...] | None = None   # counter-clockwise or not
    ceiling_m: float | None = None        # altitude above origin, positive up
    floor_m: float | None = None
    action: FenceAction = "hold"


@dataclass(frozen=True)
class PhaseLimit:
    timeout_s: float
    retries: int = 0


@dataclass(frozen=True)
class PhasesSpec:
    connect: PhaseLimit = PhaseLimit(15.0, 0)     # first heartbeat
    preflight: PhaseLimit = PhaseLimit(20.0, 0)   # position, home, health
    arm: PhaseLimit = PhaseLimit(5.0, 3)
    takeoff: PhaseLimit = PhaseLimit(30.0, 2)     # reach altitude (within tolerance)
    mode: PhaseLimit = PhaseLimit(5.0, 3)         # OFFBOARD / GUIDED / LAND / RTL switches
    flock: PhaseLimit = PhaseLimit(600.0, 0)      # whole waypoint sequence
    land: PhaseLimit = PhaseLimit(60.0, 1)        # touch down and disarm

    def get(self, phase: str) -> PhaseLimit:
        limit: PhaseLimit = getattr(self, phase)
        return limit


@dataclass(frozen=True)
class GroundStationSpec:
    system_id: int = 255
    component_id: int = 190               # MAV_COMP_ID_MISSIONPLANNER, as GCS software uses
    # ArduPilot's GCS failsafe counts only heartbeats (FS_GCS_TIMEOUT, 2 s at the least): at 1 Hz,
    # two lost in a row on a lossy radio would land the swarm. 10 Hz makes a 2 s gap at 50 % loss
    # a one-in-a-million event per heartbeat.
    heartbeat_hz: float = 10.0


@dataclass(frozen=True)
class MqttTlsSpec:
    """TLS to the broker; paths are resolved against the mission file's directory."""

    ca_file: Path | None = None           # None: the system's trusted CAs
    cert_file: Path | None = None         # client certificate (PEM), for brokers that ask for one
    key_file: Path | None = None          # its private key (PEM, unencrypted); None: in cert_file
    check_hostname: bool = True           # the certificate must name mqtt.host


@dataclass(frozen=True)
class MqttSpec:
    host: str = "127.0.0.1"
    port: int = 1883                      # 8883 by default with TLS
    topic_prefix: str = "swarmctl"
    client_id: str = ""                   # "" -> "swarmctl-<mission name>-<pid>"
    rate_hz: float = 2.0                  # telemetry publish rate
    # Operator commands: off unless the mission enables them. A command arrives on
    # <prefix>/cmd/<sender>/<action>; ``allow`` maps each action to the senders that may
    # send it. The broker's ACL is what makes <sender> trustworthy (docs/telemetry.md).
    commands: bool = False
    allow: tuple[tuple[str, tuple[str, ...]], ...] = ()
    max_payload_bytes: int = 4096         # a bigger command payload is refused unread
    max_json_depth: int = 8               # a command payload nested deeper is refused unparsed
    qos: int = 0
    vehicle_topics: bool = True           # also one message per vehicle per period
    username: str = ""
    # from password_file / password_env, never inline; repr=False keeps it out of logs
    password: str | None = field(default=None, repr=False)
    password_source: str | None = None    # "file:PATH" or "env:NAME", for messages
    password_file: Path | None = None
    tls: MqttTlsSpec | None = None        # None: plain TCP

    def senders(self, action: str) -> tuple[str, ...]:
        """The senders ``allow`` lets send ``action`` (none: nobody may)."""
        for name, who in self.allow:
            if name == action:
                return who
        return ()


@dataclass(frozen=True)
class LogSpec:
    directory: Path = Path("logs")        # relative to the working directory
    tlog: bool = True
    trace: bool = True
    summary: bool = True


@dataclass(frozen=True)
class SitlVehicle:
    """What the bundled SITL needs for one mission vehicle."""

    vehicle_id: str
    start_ne_m: tuple[float, float]                  # on the ground, in the mission frame
    # Where this vehicle's EKF origin sits in the mission frame (its LOCAL_POSITION_NED
    # is relative to that point, as a real vehicle's is relative to where it booted).
    origin_offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SitlFault:
    """A fault the SITL injects into one vehicle from ``at_s`` (sim time) on.

    ``kind`` is one of the SITL's fault kinds (docs/sitl.md); ``options`` are its
    numeric settings (loss_fraction, latency_ms, jitter_ms, std_m), passed through.
    """

    vehicle_id: str
    kind: str
    at_s: float = 0.0
    options: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class SitlSpec:
    """How ``swarmctl fly --sitl`` starts the bundled SITL for this mission.

    The SITL's world origin is the mission origin, so its world frame is the
    mission frame. ``options`` are further SITL settings passed through untouched.
    """

    vehicles: tuple[SitlVehicle, ...]
    speedup: float = 1.0
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    obstacles: tuple[Shape, ...] = ()     # default: the mission's obstacles
    faults: tuple[SitlFault, ...] = ()
    seed: int = 0
    options: tuple[tuple[str, Any], ...] = ()

    def start(self, vehicle_id: str) -> SitlVehicle:
        for sv in self.vehicles:
            if sv.vehicle_id == vehicle_id:
                return sv
        raise KeyError(vehicle_id)


@dataclass(frozen=True)
class Mission:
    """A validated mission; build it with ``load_mission`` or ``parse_mission``."""

    name: str
    source: Path | None
    origin: GeoPoint
    altitude_m: float                     # default flight altitude above the origin
    vehicles: tuple[VehicleSpec, ...]
    waypoints: tuple[Waypoint, ...]
    flocking: FlockingSpec
    obstacles: tuple[Shape, ...] = ()
    control_rate_hz: float = 20.0
    failsafe: FailsafeSpec = FailsafeSpec()
    geofence: GeofenceSpec | None = None
    end: EndAction = "land"
    phases: PhasesSpec = PhasesSpec()
    ground_station: GroundStationSpec = GroundStationSpec()
    mqtt: MqttSpec | None = None
    log: LogSpec = LogSpec()
    sitl: SitlSpec | None = None
    # MAVLink 2 signing: "auto" needs a key on every link that is not loopback, "required"
    # on every link, "off" flies unsigned links anywhere (swarmctl/mission/signing.py)
    signing: str = "auto"

    def links(self) -> dict[str, tuple[VehicleSpec, ...]]:
        """Vehicles grouped by link URL: the link layer opens each URL once."""
        groups: dict[str, list[VehicleSpec]] = {}
        for v in self.vehicles:
            groups.setdefault(v.url, []).append(v)
        return {url: tuple(vs) for url, vs in groups.items()}

    def vehicle(self, vehicle_id: str) -> VehicleSpec:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise KeyError(vehicle_id)
