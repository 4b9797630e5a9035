"""Fly a mission file against the in-process SITL over real loopback UDP, on free ports.

The mission file is read as YAML, its vehicle ports are moved to free ones, and
the SITL config comes from ``swarmctl.flight.sitl.sitl_config`` exactly as
``swarmctl fly --sitl`` builds it. The controller's clock runs at the SITL's
speed-up so the flight takes a fraction of real time.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import re
import socket
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

from sitl_sim.config import config_from_dict
from sitl_sim.simulator import Simulator
from swarmctl.flight import Flight, FlightReport
from swarmctl.flight.sitl import sitl_config
from swarmctl.link.clock import ScaledClock
from swarmctl.link.network import Network
from swarmctl.mission import Mission, parse_mission, read_yaml

MISSIONS = Path(__file__).resolve().parents[2] / "missions"


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _ephemeral_low() -> int:
    """First port of the kernel's ephemeral range (where port-0 binds land)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port_block(n: int) -> int:
    """A base port with ``n`` consecutive free UDP ports after it.

    The block is taken below the ephemeral range: the SITL's own sockets bind port 0,
    and one of them landing inside the block after this probe would steal a
    vehicle's port (seen as "Address already in use" with 250 vehicles).
    """
    rng = random.Random()
    high = min(_ephemeral_low(), 65536) - n
    for _ in range(200):
        base = rng.randrange(10000, max(high, 10001))
        if all(_bindable(base + i) for i in range(n)):
            return base
    raise RuntimeError("no free port block")


def load_on_free_ports(name: str, **overrides: Any) -> Mission:
    path = MISSIONS / name
    doc = read_yaml(path)
    n = 0
    for entry in doc["vehicles"]:
        n += int(entry.get("count", 1))
    base = free_port_block(max(n, 1))
    shared: dict[str, int] = {}
    k = 0
    for entry in doc["vehicles"]:
        if "port" in entry:
            entry["port"] = base + k
        elif "url" in entry:
            old = re.search(r":(\d+)$", entry["url"])
            assert old is not None
            new = shared.setdefault(entry["url"], base + k)
            entry["url"] = entry["url"][: old.start(1)] + str(new)
        k += int(entry.get("count", 1))
    for key, value in overrides.items():
        doc[key] = value
    return parse_mission(doc, path)


During = Callable[[Flight, Simulator], Coroutine[Any, Any, None]]


async def fly_against_sitl(
    mission: Mission,
    timeout_s: float = 110.0,
    work_dir: Path | None = None,
    *,
    during: During | None = None,
    sitl_overrides: dict[str, Any] | None = None,
) -> tuple[FlightReport, Simulator, Flight]:
    """Fly ``mission``; ``during(flight, sim)`` runs alongside (a test's hand on the world)."""
    assert mission.sitl is not None
    doc = sitl_config(mission, work_dir)
    doc.update(sitl_overrides or {})
    cfg = config_from_dict(doc)
    keys = {v.signing_key for v in mission.vehicles}
    clock = ScaledClock(mission.sitl.speedup)
    gs = mission.ground_station
    async with Network(clock=clock, signing_key=next(iter(keys)), heartbeat_hz=gs.heartbeat_hz) as net:
        flight = Flight(mission, net)
        task = asyncio.create_task(flight.run())
        await asyncio.sleep(0.05)  # links open before the SITL speaks
        async with Simulator(cfg) as sim:
            side = asyncio.create_task(during(flight, sim)) if during is not None else None
            try:
                report = await asyncio.wait_for(task, timeout_s)
            finally:
                if side is not None:
                    side.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await side
    return report, sim, flight


async def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.02) -> None:
    """Wall-clock bounded wait for ``predicate`` (AssertionError on timeout)."""
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110 -- the condition lives in other objects: poll it
            await asyncio.sleep(poll_s)
