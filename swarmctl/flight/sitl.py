"""``swarmctl fly --sitl``: the bundled SITL's config for a mission, and the SITL as a subprocess.

The SITL's world origin is the mission origin, so its world frame is the mission
frame. Ports follow the SITL's rule (vehicle i sends to base_port + i), so the
mission's vehicles must listen (udpin) either on consecutive ports in vehicle
order, or all on one shared port. swarmctl never imports sitl_sim: it writes a
YAML config and runs ``python -m sitl_sim`` (see docs/sitl.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from swarmctl.errors import MissionError
from swarmctl.link.url import UrlError, parse_url
from swarmctl.mission import Mission
from swarmctl.obstacles import Circle, PointSet, Shape

__all__ = ["SitlProcess", "shape_spec", "sitl_config"]

log = logging.getLogger(__name__)


def shape_spec(shape: Shape) -> dict[str, Any]:
    """The dict form (swarmctl.obstacles) of a parsed shape, for the SITL's config file."""
    if isinstance(shape, Circle):
        return {"type": "circle", "center": [float(x) for x in shape.center],
                "radius": float(shape.radius)}  # fmt: skip
    if isinstance(shape, PointSet):
        return {"type": "points", "points": np.asarray(shape.points).tolist()}
    vertices = shape.polygon_vertices()  # boxes, diamonds, polygons
    if vertices is not None:
        return {"type": "polygon", "vertices": np.asarray(vertices).tolist()}
    raise TypeError(f"cannot describe obstacle {shape!r}")


def _ports(mission: Mission) -> dict[str, int]:
    eps = []
    for v in mission.vehicles:
        try:
            ep = parse_url(v.url)
        except UrlError as err:
            raise MissionError(f"vehicles.{v.id}.url", str(err)) from None
        if ep.scheme != "udpin":
            raise MissionError(f"vehicles.{v.id}.url", "--sitl needs udpin:// links (the SITL sends to us)")
        eps.append(ep)
    ports = [ep.port for ep in eps]
    if len(set(ports)) == 1 and len(ports) > 1:
        return {"shared_port": ports[0], "base_port": 0}
    if ports != list(range(ports[0], ports[0] + len(ports))):
        raise MissionError(
            "vehicles",
            "--sitl needs consecutive udpin ports in vehicle order (SITL vehicle i sends to "
            "base_port + i) or one shared port",
        )
    return {"base_port": ports[0]}


def sitl_config(mission: Mission, work_dir: Path | None = None) -> dict[str, Any]:
    """The SITL config (docs/sitl.md's dict form) that plays this mission's vehicles.

    A signed mission's key is written (hex, owner-only) to ``work_dir/signing.key``
    for the SITL to read; the key never appears in the config itself.
    """
    spec = mission.sitl
    if spec is None:
        raise MissionError("sitl", "this mission has no sitl section; --sitl needs one")
    o = mission.origin
    vehicles = []
    for v in mission.vehicles:
        sv = spec.start(v.id)
        vehicles.append(
            {
                "system_id": v.system_id,
                "flavour": v.autopilot,
                "start_ned_m": [sv.start_ne_m[0], sv.start_ne_m[1], 0.0],
                "origin_offset_ned_m": list(sv.origin_offset_ned_m),
            }
        )
    sid = {v.id: v.system_id for v in mission.vehicles}
    faults = [
        {"kind": f.kind, "vehicle": sid[f.vehicle_id], "at_s": f.at_s, **dict(f.options)} for f in spec.faults
    ]
    cfg: dict[str, Any] = {
        "home": {"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "alt_m": o.alt_m},
        "vehicles": vehicles,
        "obstacles": [shape_spec(s) for s in spec.obstacles],
        "speedup": spec.speedup,
        "seed": spec.seed,
        "wind_ned_m_s": list(spec.wind_ned_m_s),
        "faults": faults,
        # The controller asks for its rates with SET_MESSAGE_INTERVAL; start close to them.
        "position_rate_hz": mission.control_rate_hz,
    }
    keys = {v.signing_key for v in mission.vehicles} - {None}
    if keys:
        if len(keys) > 1 or work_dir is None:
            raise MissionError("vehicles", "--sitl signs with one key shared by all vehicles")
        key_path = work_dir / "signing.key"
        work_dir.mkdir(parents=True, exist_ok=True)
        key_path.touch(mode=0o600)
        key_path.write_text(next(iter(keys)).hex(), encoding="ascii")  # type: ignore[union-attr]
        cfg["signing_key_file"] = str(key_path)
    options = dict(spec.options)
    ports = _ports(mission)
    ports.update(options.pop("ports", {}) or {})
    cfg["ports"] = ports
    cfg.update(options)
    return cfg


class SitlProcess:
    """``python -m sitl_sim CONFIG`` as a child process: ``async with SitlProcess(cfg, dir):``."""

    def __init__(self, config: dict[str, Any], work_dir: Path, *, ready_timeout_s: float = 20.0) -> None:
        self.config = config
        self.path = work_dir / "sitl.yaml"
        self.ready_timeout_s = ready_timeout_s
        self.proc: asyncio.subprocess.Process | None = None
        self.output: list[str] = []
        self._reader: asyncio.Task[None] | None = None

    async def __aenter__(self) -> SitlProcess:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(yaml.safe_dump(self.config, sort_keys=False), encoding="utf-8")
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "sitl_sim", str(self.path),
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
            # Own session: a terminal Ctrl-C must not kill the vehicles before they land.
            start_new_session=True,
        )  # fmt: skip
        ready = asyncio.get_running_loop().create_future()
        self._reader = asyncio.create_task(self._read(ready))
        try:
            async with asyncio.timeout(self.ready_timeout_s):
                await ready
        except TimeoutError:
            await self.stop()
            raise MissionError("sitl", f"the SITL did not start: {' | '.join(self.output[-3:])}") from None
        except MissionError:
            await self.stop()
            raise
        return self

    async def _read(self, ready: asyncio.Future[None]) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        while True:
            line = await self.proc.stdout.readline()
            if not line:
                if not ready.done():
                    ready.set_exception(
                        MissionError("sitl", f"the SITL exited: {' | '.join(self.output[-3:])}")
                    )
                return
            text = line.decode("utf-8", "replace").rstrip()
            self.output.append(text)
            log.info("sitl: %s", text)
            if "ready" in text and not ready.done():
                ready.set_result(None)

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def stop(self) -> None:
        proc = self.proc
        if proc is None or proc.returncode is not None:
            return
        proc.send_signal(signal.SIGINT)
        try:
            async with asyncio.timeout(5.0):
                await proc.wait()
        except TimeoutError:
            proc.kill()
            await proc.wait()
        if self._reader is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(self._reader, 1.0)
