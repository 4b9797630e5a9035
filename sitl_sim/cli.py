"""The ``sitl-sim`` command line (also ``python -m sitl_sim``).

Owns option parsing, merging options over a world/config file (options win),
the per-vehicle banner, and clean shutdown on Ctrl-C / SIGTERM. A bad option or
file is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from swarmctl.errors import MissionError, UserError
from swarmctl.schema import show

__all__ = ["build_parser", "config_from_args", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl-sim",
        description="A fleet of simulated quadcopters that speaks MAVLink like PX4 and ArduPilot.",
    )
    p.add_argument("config", nargs="?", help="world/config YAML file (see docs/sitl.md)")
    p.add_argument("--vehicles", "-n", type=int, help="number of vehicles (default 1)")
    p.add_argument("--flavour", help="px4 or ardupilot, or a comma list, one per vehicle")
    p.add_argument("--layout", choices=("grid", "line", "circle"), help="start layout (default grid)")
    p.add_argument("--spacing", type=float, help="layout spacing in metres (default 5)")
    p.add_argument("--system-id-start", type=int, help="system id of the first vehicle (default 1)")
    p.add_argument(
        "--base-port",
        type=int,
        help="vehicle i sends to 127.0.0.1:BASE+i (default 14540; 0 = only answer senders)",
    )
    p.add_argument("--shared-port", type=int, help="put every vehicle on one link sending to this port")
    p.add_argument("--gcs-port", type=int, help="extra output for a ground station (e.g. 14550)")
    p.add_argument("--target-host", help="where the streams go (default 127.0.0.1)")
    p.add_argument("--bind-host", help="local address of the SITL's sockets (default 127.0.0.1)")
    p.add_argument("--speedup", type=float, help="sim seconds per wall second (default 1)")
    p.add_argument("--sim-rate", type=float, help="world steps per sim second (default 50)")
    p.add_argument(
        "--position-rate", type=float, help="LOCAL_POSITION_NED / GLOBAL_POSITION_INT rate in Hz (default 10)"
    )
    p.add_argument("--home", help="world origin LAT,LON,ALT_AMSL (default PX4's Zurich home)")
    p.add_argument("--wind", help="steady wind N,E,D in m/s")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--signing-key-file", help="MAVLink 2 signing key (64 hex digits or a passphrase)")
    p.add_argument("--loss", type=float, help="packet loss fraction on every link")
    p.add_argument("--latency-ms", type=float, help="added latency on every link")
    p.add_argument("--jitter-ms", type=float, help="added random latency on every link")
    p.add_argument("--gps-noise", type=float, help="GPS position noise (std, metres) on every vehicle")
    p.add_argument(
        "--gps-correlation", type=float, default=0.0, metavar="SECONDS",
        help="correlation time of the GPS noise (first-order Gauss-Markov); 0 = white noise",
    )
    p.add_argument("--log", type=Path, help="write ground truth and crash events here (JSON lines)")
    p.add_argument("--log-rate", type=float, default=1.0, help="truth snapshots per sim second")
    p.add_argument("--quiet", "-q", action="store_true", help="no banner, no event lines")
    p.add_argument(
        "--stop-on-stdin-eof",
        action="store_true",
        help="stop when stdin reaches end of file (a parent's pipe: stop when the parent is gone)",
    )
    return p


def _floats(text: str, count: int, option: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise MissionError(option, f"expected {count} comma-separated numbers, got {show(text)}") from None
    if len(values) != count:
        raise MissionError(option, f"expected {count} comma-separated numbers, got {show(text)}")
    return values


def config_from_args(args: argparse.Namespace) -> Any:
    """Merge options over the file's dict form and validate it into a SimConfig."""
    from sitl_sim.config import config_from_dict, read_config_data

    data: dict[str, Any] = {}
    source = None
    base_dir = None
    if args.config:
        # a regular file of at most 4 MiB, strict UTF-8 YAML, not empty (swarmctl.files)
        path = Path(args.config)
        data = read_config_data(path)
        source = str(path)
        base_dir = path.parent
    if args.vehicles is not None or "vehicles" not in data:
        if args.vehicles is not None and not 1 <= args.vehicles <= 255:
            raise MissionError("--vehicles", f"must be 1..255, got {args.vehicles}")
        spec: dict[str, Any] = {"count": args.vehicles or 1}
        flavour = args.flavour
        if flavour is not None and "," in flavour:
            spec["flavour"] = flavour.split(",")
        elif flavour is not None:
            spec["flavour"] = flavour
        layout: dict[str, Any] = {}
        if args.layout:
            layout["type"] = args.layout
        if args.spacing is not None:
            layout["spacing_m"] = args.spacing
        if layout:
            spec["layout"] = layout
        if args.system_id_start is not None:
            spec["system_id_start"] = args.system_id_start
        data["vehicles"] = spec
    # the file's own ports/faults are merged only when they have the right shape; anything
    # else stays as it is for config_from_dict to name in one line
    file_ports = data.get("ports") or {}
    ports = dict(file_ports) if isinstance(file_ports, Mapping) else file_ports
    for key, value in (
        ("base_port", args.base_port),
        ("shared_port", args.shared_port),
        ("gcs_port", args.gcs_port),
        ("target_host", args.target_host),
        ("bind_host", args.bind_host),
    ):
        if value is not None and isinstance(ports, dict):
            ports[key] = value
    if ports:
        data["ports"] = ports
    for key, value in (
        ("speedup", args.speedup),
        ("sim_rate_hz", args.sim_rate),
        ("position_rate_hz", args.position_rate),
        ("seed", args.seed),
        ("signing_key_file", args.signing_key_file),
    ):
        if value is not None:
            data[key] = value
    if args.home:
        lat, lon, alt = _floats(args.home, 3, "--home")
        data["home"] = {"lat_deg": lat, "lon_deg": lon, "alt_m": alt}
    if args.wind:
        data["wind_ned_m_s"] = _floats(args.wind, 3, "--wind")
    raw_faults = data.get("faults") or []
    if not isinstance(raw_faults, list):
        return config_from_dict(data, source, base_dir)
    faults = list(raw_faults)
    if args.loss is not None or args.latency_ms is not None or args.jitter_ms is not None:
        faults.append(
            {
                "kind": "link",
                "loss_fraction": args.loss or 0.0,
                "latency_ms": args.latency_ms or 0.0,
                "jitter_ms": args.jitter_ms or 0.0,
            }
        )
    if args.gps_noise is not None:
        faults.append({"kind": "gps_noise", "std_m": args.gps_noise, "correlation_s": args.gps_correlation})
    if faults:
        data["faults"] = faults
    return config_from_dict(data, source, base_dir)


class _EofWatch(asyncio.Protocol):
    """Reads (and drops) stdin; its end of file, or an error, sets ``stop``."""

    def __init__(self, stop: asyncio.Event) -> None:
        self.stop = stop

    def eof_received(self) -> bool | None:
        self.stop.set()
        return None

    def connection_lost(self, exc: Exception | None) -> None:
        self.stop.set()


async def _serve(config: Any, quiet: bool, log_path: Path | None, log_rate_hz: float,
                 stop_on_stdin_eof: bool = False) -> None:
    from sitl_sim.simulator import CrashEvent, Simulator
    from sitl_sim.truthlog import TruthLog

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    if stop_on_stdin_eof:
        # swarmctl fly --sitl: our stdin is a pipe only the controller holds, so it ends
        # when the controller does, however it ends (even SIGKILL)
        try:
            watch, _ = await loop.connect_read_pipe(lambda: _EofWatch(stop), sys.stdin.buffer)
        except ValueError:  # a regular file: it has no "end" to wait for
            raise MissionError("--stop-on-stdin-eof", "stdin must be a pipe, socket or terminal") from None

    def announce(event: CrashEvent) -> None:
        n, e, d = event.position_ned_m
        print(f"sitl-sim: t={event.time_s:.2f} s vehicle {event.system_id} crashed ({event.cause}) "
              f"at N{n:+.1f} E{e:+.1f} D{d:+.1f}", flush=True)  # fmt: skip

    async with Simulator(config) as sim, contextlib.AsyncExitStack() as stack:
        if log_path is not None:
            log = stack.enter_context(TruthLog(sim, log_path, log_rate_hz))
            task = asyncio.create_task(log.run(), name="sitl-truth-log")
            stack.callback(task.cancel)
        if not quiet:
            sim.crash_listeners.append(announce)
            for line in sim.banner_lines():
                print(line)
            print(
                f"sitl-sim: {sim.n} vehicles ready, speedup {config.speedup:g}, "
                f"sim rate {config.sim_rate_hz:g} Hz; Ctrl-C to stop",
                flush=True,
            )
        stopped = asyncio.create_task(stop.wait(), name="sitl-stop-signal")
        waits: list[asyncio.Future[Any]] = [stopped]
        if sim.step_task is not None:
            waits.append(sim.step_task)
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        stopped.cancel()
        if sim.step_task is not None and sim.step_task.done():
            # The world step died (a bug, not a user error): say so and fail.
            sim.step_task.result()
    if not quiet:
        crashes = len(sim.events)
        print(f"sitl-sim: stopped after {sim.time_s:.1f} s sim time, {crashes} crash(es)", flush=True)
    if stop_on_stdin_eof:
        watch.close()


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
        if not 0 < args.log_rate <= 1000:
            raise MissionError("--log-rate", f"must be in (0, 1000], got {args.log_rate:g}")
        asyncio.run(_serve(config, args.quiet, args.log, args.log_rate, args.stop_on_stdin_eof))
    except UserError as err:
        print(f"sitl-sim: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # e.g. a port already in use
        print(f"sitl-sim: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
