"""``swarmctl fly mission.yaml [--sitl] [--summary PATH] [--no-view]``: fly a mission.

Owns the wiring of one flight: the mission, the network and its clock, the
optional bundled SITL (a subprocess), the flight recorder (.tlog tap and per-tick
trace), the live view, the MQTT bridge (telemetry out, operator commands in),
signals and the final summary on screen and as JSON.

Signals: the first SIGINT (Ctrl-C), SIGTERM (systemd, ``docker stop``, most
supervisors) or SIGHUP (a closed SSH session) ends the flight cleanly: the stop
action for every airborne vehicle, wait for its confirmation, the summary. A
second one exits at once (status 128 + signal number). The exit status is the
flight report's (:mod:`swarmctl.flight.report`): 0 only when every vehicle
finished its mission.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from swarmctl.errors import LinkError, MissionError, UserError

if TYPE_CHECKING:
    from swarmctl.state import SwarmSnapshot

__all__ = ["add_arguments", "fly", "run"]

log = logging.getLogger(__name__)

_SNAPSHOT_HZ = 4.0
_CONSOLE_HZ = 10.0  # with --web: the console's rate (MQTT and the view keep their own)
_TICK_WAIT_S = 0.5  # a snapshot waits at most this (wall time) for a control tick to end
# The signals that end a flight cleanly the first time, and at once the second.
_SIGNAL_NAMES: dict[int, str] = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM", signal.SIGHUP: "SIGHUP"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", help="mission file (YAML); see docs/mission-format.md")
    parser.add_argument(
        "--sitl", action="store_true", help="start the bundled SITL for this mission and stop it after"
    )
    parser.add_argument("--summary", metavar="PATH", help="also write the flight summary JSON here")
    parser.add_argument("--no-view", action="store_true", help="no live terminal view")
    parser.add_argument(
        "--stop-action",
        choices=("land", "hold", "rtl"),
        default=None,
        help="what Ctrl-C does to airborne vehicles (default: the mission's end action)",
    )
    parser.add_argument(
        "--web", metavar="[HOST:]PORT", default=None,
        help="serve the operator console on this address (127.0.0.1 unless a host is given; "
             "port 0: a free one); the URL with the command token is printed at start",
    )
    parser.add_argument("--web-tile-url", metavar="URL", default=None,
                        help="map tiles for the console, e.g. https://tile.openstreetmap.org/{z}/{x}/{y}.png "
                             "(default: none; the map needs no internet)")
    parser.add_argument("--web-cert", metavar="PEM", default=None,
                        help="serve the console over TLS: certificate")
    parser.add_argument("--web-key", metavar="PEM", default=None, help="... and its private key")
    parser.add_argument("-v", "--verbose", action="store_true", help="log link and phase details")


def run(args: argparse.Namespace) -> int:
    from swarmctl.mission import load_mission

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    mission = load_mission(args.mission)
    from swarmctl.mission.signing import signing_warnings

    for warning in signing_warnings(mission):  # what `swarmctl check` warns about the links
        print(f"swarmctl fly: warning: {mission.source}: {warning}", file=sys.stderr)
    web = None
    if args.web is not None:
        from swarmctl.console.server import parse_bind, tls_context

        host, port = parse_bind(args.web)
        web = WebOptions(host, port, args.web_tile_url, tls_context(args.web_cert, args.web_key))
    elif args.web_cert or args.web_key or args.web_tile_url:
        raise UserError("--web-cert, --web-key and --web-tile-url need --web [HOST:]PORT")
    return asyncio.run(
        fly(
            mission,
            sitl=args.sitl,
            summary_path=Path(args.summary) if args.summary else None,
            view=not args.no_view,
            stop_action=args.stop_action,
            web=web,
        )
    )


@dataclass(frozen=True)
class WebOptions:
    """Where and how ``--web`` serves the console."""

    host: str
    port: int
    tile_url: str | None = None
    ssl_context: Any = None  # ssl.SSLContext, or None for plain HTTP
    token: str | None = None  # None: a new random one (printed); a test may choose its own


def _signing_key(mission: Any) -> bytes | None:
    keys = {v.signing_key for v in mission.vehicles}
    if len(keys) > 1:
        raise MissionError("vehicles.signing_key_file", "all vehicles must share one signing key")
    key: bytes | None = next(iter(keys))
    return key


@contextlib.asynccontextmanager
async def _maybe_sitl(config: dict[str, Any] | None, work_dir: Path) -> AsyncIterator[None]:
    if config is None:
        yield
        return
    from swarmctl.flight.sitl import SitlProcess

    async with SitlProcess(config, work_dir):
        yield


async def fly(
    mission: Any,
    *,
    sitl: bool = False,
    summary_path: Path | None = None,
    view: bool = True,
    stop_action: str | None = None,
    web: WebOptions | None = None,
) -> int:
    """Fly ``mission``; returns the exit status (see :mod:`swarmctl.flight.report`)."""
    from swarmctl.flight import Flight
    from swarmctl.flight.feed import snapshot_feed
    from swarmctl.link.clock import ScaledClock
    from swarmctl.link.network import Network
    from swarmctl.telemetry.session import FlightTelemetry

    if sitl and mission.sitl is None:
        raise MissionError("sitl", "this mission has no sitl section; --sitl needs one")
    sitl_cfg: dict[str, Any] | None = None
    if sitl:
        from swarmctl.flight.sitl import sitl_config

        # Before any log file exists: a mission the SITL cannot play is one line, nothing else.
        sitl_cfg = sitl_config(mission, mission.log.directory)
    speed = mission.sitl.speedup if sitl and mission.sitl is not None else 1.0
    clock = ScaledClock(speed)
    gs = mission.ground_station
    net = Network(
        clock=clock,
        system_id=gs.system_id,
        component_id=gs.component_id,
        signing_key=_signing_key(mission),
        heartbeat_hz=gs.heartbeat_hz,
    )
    flight = Flight(mission, net, clock)
    loop = asyncio.get_running_loop()
    main_task = asyncio.current_task()
    interrupts: list[int] = []

    def on_signal(signum: int) -> None:
        interrupts.append(signum)
        name = _SIGNAL_NAMES[signum]
        if len(interrupts) == 1:
            print(
                f"swarmctl fly: {name}: ending the flight "
                f"({stop_action or mission.end} for every airborne vehicle); again to quit now",
                file=sys.stderr,
            )
            flight.request_stop(stop_action, reason=name)
        elif main_task is not None:
            main_task.cancel()

    for signum in _SIGNAL_NAMES:
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signum, on_signal, signum)

    console: Any = None  # LiveConsole, imported only with --web
    if web is not None:
        from swarmctl.console.live import LiveConsole

        console = LiveConsole(mission, flight, host=web.host, port=web.port, tile_url=web.tile_url,
                              ssl_context=web.ssl_context, token=web.token)

    def on_command(cmd: Any) -> None:
        try:
            if cmd.action == "resume":
                flight.resume(cmd.vehicle_id)
            elif cmd.vehicle_id is None:
                flight.request_stop(cmd.action, reason=f"operator command {cmd.action}")
            else:
                flight.command_vehicle(cmd.vehicle_id, cmd.action)
        except ValueError as err:
            log.warning("operator command %s: %s", cmd.to_dict(), err)
            if console is not None:
                console.refused(cmd, str(err), clock.now())

    async def snapshots(telemetry: FlightTelemetry) -> None:
        def on_frame(snapshot: SwarmSnapshot | None) -> None:
            if snapshot is not None:
                telemetry.update(snapshot)
            commands = telemetry.commands()
            if console is not None:
                console.frame(snapshot)
                commands += console.commands()
            for cmd in commands:
                on_command(cmd)

        await snapshot_feed(flight, on_frame, snapshot_hz=_SNAPSHOT_HZ,
                            frame_hz=None if console is None else _CONSOLE_HZ,
                            tick_wait_s=_TICK_WAIT_S)

    if console is not None:
        for warning in console.warnings:
            print(f"swarmctl fly: warning: {warning}", file=sys.stderr)
        url = await console.start()
        print(f"swarmctl fly: console at {url} (read-only without the token)", file=sys.stderr,
              flush=True)
    try:
        async with FlightTelemetry(mission, summary_path=summary_path, view=view) as telemetry:
            telemetry.attach(network=net, loop=flight.loop)
            async with _maybe_sitl(sitl_cfg, mission.log.directory), net:
                report = await flight.run(background={"snapshots": snapshots(telemetry)})
            telemetry.update(flight.snapshot())
            notes = tuple(report.problems)
            if report.stop_reason:
                notes += (f"stopped: {report.stop_reason}",)
            guarded = {v.vehicle_id: v.guard_interventions for v in report.vehicles if v.guard_interventions}
            if guarded:
                per = ", ".join(f"{k} {n}" for k, n in guarded.items())
                notes += (f"separation guard changed commands in {sum(guarded.values())} tick(s): {per}",)
            notes += (f"exit status {report.exit_status}",)
            telemetry.finish(
                duration_s=report.duration_s,
                mean_compactness_m=report.mean_compactness_m,
                min_separation_m=report.min_separation_m,
                waypoints_reached=report.waypoints_reached,
                timing=report.timing,
                notes=notes,
                vehicle_notes={v.vehicle_id: v.failure for v in report.vehicles if v.failure},
            )
    except asyncio.CancelledError:
        if not interrupts:
            raise
        print("swarmctl fly: interrupted twice; exiting without waiting for vehicles", file=sys.stderr)
        return 128 + interrupts[-1]
    except LinkError as err:
        raise UserError(str(err)) from None
    finally:
        if console is not None:
            await console.close()
        for signum in _SIGNAL_NAMES:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(signum)
    status = report.exit_status
    if status:
        failed = ", ".join(f"{v.vehicle_id} ({v.failure})" for v in report.failed_vehicles)
        why = "; ".join(report.fatal) or (f"vehicles that did not finish: {failed}" if failed
                                          else report.stop_reason)  # fmt: skip
        print(f"swarmctl fly: exit status {status}: {why}", file=sys.stderr)
    return status
