"""``swarmctl check mission.yaml``: validate a mission file without flying.

Prints a short summary and returns 0, or raises the MissionError that the CLI
turns into one line on stderr and exit code 2. What is valid but unsafe (an MQTT
password file others can read, commands without TLS, an unsigned link off loopback
with ``signing: off``, a signing key file others can read...) is one ``warning:``
line each on stderr, even with ``--quiet``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import Counter

from swarmctl.mission import Mission, load_mission
from swarmctl.mission.mqtt import mqtt_warnings
from swarmctl.mission.signing import is_loopback, signing_warnings

__all__ = ["add_arguments", "details", "run", "summarise", "warnings"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", help="mission file (YAML)")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="print nothing when the mission is valid")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="also list every vehicle and waypoint")


def run(args: argparse.Namespace) -> int:
    mission = load_mission(args.mission)
    for warning in warnings(mission):
        print(f"swarmctl check: warning: {mission.source}: {warning}", file=sys.stderr)
    if not args.quiet:
        print(summarise(mission))
        if args.verbose:
            print(details(mission))
    return 0


def warnings(m: Mission) -> list[str]:
    """What is valid but unsafe, one line each naming its field."""
    out = signing_warnings(m)
    if m.mqtt is not None:
        out += mqtt_warnings(m.mqtt)
    return out


def summarise(m: Mission) -> str:
    """A few lines a pilot can read before flying."""
    autopilots = Counter(v.autopilot for v in m.vehicles)
    links = m.links()
    shared = sum(1 for vs in links.values() if len(vs) > 1)
    altitudes = sorted({v.altitude_m for v in m.vehicles})
    alt_text = (f"{altitudes[0]:g} m" if len(altitudes) == 1
                else f"{len(altitudes)} layers {altitudes[0]:g}-{altitudes[-1]:g} m")
    legs = [math.hypot(b.north_m - a.north_m, b.east_m - a.east_m)
            for a, b in zip(m.waypoints, m.waypoints[1:], strict=False)]
    route_m = math.hypot(m.waypoints[0].north_m, m.waypoints[0].east_m) + sum(legs)
    p = m.flocking.params
    o = m.origin
    lines = [
        f"mission {m.name!r} is valid ({m.source})",
        f"  origin      {o.lat_deg:.7f}, {o.lon_deg:.7f}, {o.alt_m:g} m AMSL",
        "  vehicles    " + f"{len(m.vehicles)} ("
        + ", ".join(f"{n} {a}" for a, n in sorted(autopilots.items()))
        + f") on {len(links)} link(s)" + (f", {shared} shared" if shared else "")
        + (", signed" if any(v.signing_key for v in m.vehicles) else ""),
        f"  signing     {_signing_text(m)}",
        f"  altitude    {alt_text} above origin",
        f"  waypoints   {len(m.waypoints)}, route {route_m:.0f} m from origin",
        f"  obstacles   {len(m.obstacles)}",
        f"  flocking    {m.flocking.scheme}: perception {p.perception_radius:g} m, "
        f"separation {p.separation_range:g} m, avoidance {p.avoidance_range:g} m, "
        f"d_min {p.d_min:g} m, max speed {p.max_speed:g} m/s",
        f"  control     {m.control_rate_hz:g} Hz; end: {m.end}",
        f"  failsafe    stale {m.failsafe.stale_after_s:g} s -> {m.failsafe.stale_action}, "
        f"lost {m.failsafe.lost_after_s:g} s",
    ]
    if m.geofence is not None:
        g = m.geofence
        parts = []
        if g.polygon_ne_m is not None:
            parts.append(f"polygon of {len(g.polygon_ne_m)} vertices")
        if g.ceiling_m is not None:
            parts.append(f"ceiling {g.ceiling_m:g} m")
        if g.floor_m is not None:
            parts.append(f"floor {g.floor_m:g} m")
        lines.append(f"  geofence    {', '.join(parts)} -> {g.action}")
    if m.mqtt is not None:
        q = m.mqtt
        login = f"user {q.username!r}" if q.username else "anonymous"
        if q.password_source:
            login += f" (password from {q.password_source})"
        commands = ("commands " + "; ".join(f"{a}: {', '.join(who)}" for a, who in q.allow)
                    if q.commands else "commands off")
        lines.append(f"  mqtt        {q.host}:{q.port} '{q.topic_prefix}' at {q.rate_hz:g} Hz, "
                     f"{'TLS' if q.tls is not None else 'no TLS'}, {login}, {commands}")
    if m.sitl is not None:
        moved = sum(1 for sv in m.sitl.vehicles if any(sv.origin_offset_ned_m))
        lines.append(f"  sitl        speed-up {m.sitl.speedup:g}, {len(m.sitl.obstacles)} "
                     f"obstacle(s), {len(m.sitl.faults)} fault(s)"
                     + (f", {moved} vehicle(s) with their own EKF origin" if moved else ""))
    return "\n".join(lines)


def _signing_text(m: Mission) -> str:
    signed = sum(1 for v in m.vehicles if v.signing_key is not None)
    n = len(m.vehicles)
    if signed == n:
        return f"{m.signing}: every link signed"
    exposed = sum(1 for v in m.vehicles if v.signing_key is None and not is_loopback(v.link))
    text = f"{m.signing}: {n - signed} of {n} vehicles unsigned"
    return text + (f", {exposed} of them not on loopback" if exposed else " (loopback only)")


def details(m: Mission) -> str:
    """One line per vehicle and per waypoint."""
    id_w = max(len("vehicle"), *(len(v.id) for v in m.vehicles))
    lines = [f"  {'vehicle':<{id_w}}  {'sys':>5}  {'autopilot':<9}  {'alt m':>5}  "
             f"{'signed':<6}  url"]
    for v in m.vehicles:
        lines.append(f"  {v.id:<{id_w}}  {v.system_id:>5}  {v.autopilot:<9}  "
                     f"{v.altitude_m:>5g}  {'yes' if v.signing_key else 'no':<6}  {v.url}")
    name_w = max(len("waypoint"), *(len(wp.name) for wp in m.waypoints))
    lines.append(f"  {'waypoint':<{name_w}}  {'north m':>9}  {'east m':>9}  {'radius m':>8}")
    for wp in m.waypoints:
        lines.append(f"  {wp.name:<{name_w}}  {wp.north_m:>9.1f}  {wp.east_m:>9.1f}  "
                     f"{wp.arrival_radius_m:>8g}")
    return "\n".join(lines)
