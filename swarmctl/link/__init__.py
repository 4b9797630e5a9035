"""MAVLink for the controller: URLs, transports, the network object, vehicle state, profiles.

pymavlink is only the codec (``codec.py``); transports move bytes; ``Network``
owns the links and routes traffic by system id into ``VehicleState``; autopilot
differences live in ``autopilots.py``; each vehicle's clock against the
controller's (TIMESYNC) in ``timesync.py``.
"""

from swarmctl.link.clock import Clock, ScaledClock, WallClock
from swarmctl.link.network import VELOCITY_TYPE_MASK, CommandResult, Network
from swarmctl.link.timesync import BootTimeUnwrapper, TimesyncEstimator
from swarmctl.link.vehicle import GlobalPosition, LinkStats, SensedRanges, VehicleState
from swarmctl.urls import Endpoint, UrlError, parse_url

__all__ = [
    "VELOCITY_TYPE_MASK",
    "BootTimeUnwrapper",
    "Clock",
    "CommandResult",
    "Endpoint",
    "GlobalPosition",
    "LinkStats",
    "Network",
    "ScaledClock",
    "SensedRanges",
    "TimesyncEstimator",
    "UrlError",
    "VehicleState",
    "WallClock",
    "parse_url",
]
