"""``swarmctl replay LOG [--web [HOST:]PORT]``: the web console on a recorded flight.

``LOG`` is any of a flight's log files (its ``.trace.npz``, ``.tlog`` or
``.summary.json``; the others are found beside it by name) or an experiment's
``--trace-episode`` trace. The console is read-only (no commands). Prints one line,
``swarmctl replay: console at http://HOST:PORT/``, then serves until Ctrl-C or
SIGTERM (exit status 0).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "run", "serve"]

_DEFAULT_BIND = "127.0.0.1:8765"
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG",
                        help="a flight's .trace.npz, .tlog or .summary.json, or an experiment trace .npz")
    parser.add_argument(
        "--web",
        metavar="[HOST:]PORT",
        default=_DEFAULT_BIND,
        help=f"where the console listens (default: {_DEFAULT_BIND}; port 0: a free one)",
    )
    parser.add_argument("--mission", metavar="YAML", default=None,
                        help="the flight's mission file: draws its obstacles, geofence and waypoints "
                             "(a log records the swarm, not the map)")


def run(args: argparse.Namespace) -> int:
    from swarmctl.console.replay import load_replay
    from swarmctl.console.server import parse_bind

    host, port = parse_bind(args.web)  # a bad --web is one line before the log is read
    replay = load_replay(Path(args.log))
    hello = replay.hello
    if args.mission is not None:
        hello = with_map_of(hello, args.mission)
    return asyncio.run(serve(hello, replay.data, host, port))


def with_map_of(hello: dict[str, Any], mission_path: str) -> dict[str, Any]:
    """``hello`` with the map layers (obstacles, geofence, waypoints, origin) of a mission."""
    from swarmctl.console.protocol import hello_message
    from swarmctl.mission import load_mission

    layers = hello_message(load_mission(mission_path))
    out = dict(hello)
    for key in ("obstacles", "geofence", "waypoints", "origin"):
        out[key] = layers[key]
    return out


async def serve(hello: dict[str, Any], data: dict[str, Any], host: str, port: int) -> int:
    """Serve the replay console until a stop signal; 0."""
    from swarmctl.console.server import ConsoleServer

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed: list[signal.Signals] = []
    for signum in _STOP_SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(signum, stop.set)
            installed.append(signum)
    server = ConsoleServer(hello=hello, replay=data, host=host, port=port)
    try:
        url = await server.start()
        print(f"swarmctl replay: console at {url}", flush=True)
        await stop.wait()
    finally:
        await server.close()
        for signum in installed:
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(signum)
    print("swarmctl replay: stopped", file=sys.stderr)
    return 0
