"""``swarmctl fly --sitl``: the bundled SITL's config for a mission, and the SITL as a subprocess.

The SITL's world origin is the mission origin, so its world frame is the mission
frame. Ports follow the SITL's rule (vehicle i sends to base_port + i), so the
mission's vehicles must listen (udpin) either on consecutive ports in vehicle
order, or all on one shared port. swarmctl never imports sitl_sim: it writes a
YAML config and runs ``python -m sitl_sim`` (see docs/sitl.md).

The SITL always ends with the controller. It runs in its own session (a terminal
Ctrl-C reaches only the controller, which lands the vehicles first); leaving
``async with SitlProcess(...)`` by any way (return, exception, cancellation) stops
its whole process group: SIGINT, then SIGTERM, then SIGKILL, each with a bounded
wait. Should the controller die without that (SIGKILL, a crash), the SITL goes
too: on Linux the kernel sends it SIGTERM (``PR_SET_PDEATHSIG``), and everywhere
it stops when its stdin, a pipe only the controller holds, reaches end of file
(``sitl_sim --stop-on-stdin-eof``).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from swarmctl.errors import MissionError
from swarmctl.mission import Mission
from swarmctl.obstacles import Circle, PointSet, Shape
from swarmctl.urls import UrlError, parse_url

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
        key_path.chmod(0o600)  # an older file's mode too: the key is for this user only
        key_path.write_text(next(iter(keys)).hex(), encoding="ascii")  # type: ignore[union-attr]
        cfg["signing_key_file"] = str(key_path)
    options = dict(spec.options)
    # ArduPilot's GCS failsafe watches only SYSID_MYGCS's heartbeat: make that this
    # controller (the mission's sitl.options.failsafe may still say otherwise).
    failsafe = {"ardupilot_gcs_system_id": mission.ground_station.system_id}
    failsafe.update(options.pop("failsafe", {}) or {})
    cfg["failsafe"] = failsafe
    ports = _ports(mission)
    ports.update(options.pop("ports", {}) or {})
    cfg["ports"] = ports
    cfg.update(options)
    return cfg


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` asking Linux to send ``sig`` to the child when this process dies.

    None where ``prctl`` is not available (not Linux). The kernel signals when the
    *thread* that forked exits: asyncio forks from its event loop's thread, which
    outlives the child's ``async with``. A parent gone before the ``prctl`` (between
    fork and exec) is caught by comparing the parent pid.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here, not in the child
    except (OSError, AttributeError):
        return None
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    parent = os.getpid()

    def preexec() -> None:  # in the child, between fork and exec: no allocation, no locks
        prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent:
            os.kill(os.getpid(), sig)

    return preexec


class SitlProcess:
    """``python -m sitl_sim CONFIG`` as a child process: ``async with SitlProcess(cfg, dir):``.

    Leaving the block stops the SITL's process group whatever the reason (see the
    module docstring); ``stop_waits_s`` bounds the wait after SIGINT, SIGTERM and SIGKILL.
    """

    def __init__(self, config: dict[str, Any], work_dir: Path, *, ready_timeout_s: float = 20.0,
                 stop_waits_s: tuple[float, float, float] = (5.0, 3.0, 2.0)) -> None:
        self.config = config
        self.path = work_dir / "sitl.yaml"
        self.ready_timeout_s = ready_timeout_s
        self.stop_waits_s = stop_waits_s
        self.proc: asyncio.subprocess.Process | None = None
        self.output: list[str] = []
        self._reader: asyncio.Task[None] | None = None

    async def __aenter__(self) -> SitlProcess:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(yaml.safe_dump(self.config, sort_keys=False), encoding="utf-8")
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "sitl_sim", str(self.path), "--stop-on-stdin-eof",
            # stdin: a pipe nobody writes; its end of file tells the SITL we are gone
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
            # Own session: a terminal Ctrl-C must not kill the vehicles before they land.
            start_new_session=True,
            preexec_fn=die_with_parent(),
        )  # fmt: skip
        ready = asyncio.get_running_loop().create_future()
        self._reader = asyncio.create_task(self._read(ready))
        try:
            async with asyncio.timeout(self.ready_timeout_s):
                await ready
        except TimeoutError:
            await self.stop()
            raise MissionError("sitl", f"the SITL did not start: {' | '.join(self.output[-3:])}") from None
        except BaseException:  # MissionError (it exited), cancellation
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
        """Stop the SITL's process group: SIGINT, SIGTERM, SIGKILL, each waited for a while.

        Cancelled while waiting (a second Ctrl-C), it kills the group before it re-raises.
        """
        proc = self.proc
        if proc is None:
            return
        try:
            # it may have ended by itself long ago: then its pid (the group id) may be anyone's
            if proc.returncode is None:
                try:
                    await self._signal_and_wait(proc)
                finally:
                    # what is left of its group; cancelled, the SITL itself too
                    self._signal_group(signal.SIGKILL)
        finally:
            if proc.stdin is not None:
                proc.stdin.close()
        if self._reader is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(self._reader, 1.0)

    async def _signal_and_wait(self, proc: asyncio.subprocess.Process) -> None:
        sigs = (signal.SIGINT, signal.SIGTERM, signal.SIGKILL)
        for sig, wait_s in zip(sigs, self.stop_waits_s, strict=True):
            self._signal_group(sig)
            try:
                async with asyncio.timeout(wait_s):
                    # not proc.wait(), which also waits for its pipes: a member of its group
                    # may hold them, and is killed next anyway
                    while proc.returncode is None:  # noqa: ASYNC110 - no event for the exit alone
                        await asyncio.sleep(0.02)
                return
            except TimeoutError:
                log.warning("sitl (pid %d) still running %.0f s after %s", proc.pid, wait_s,
                            sig.name)
        log.error("sitl (pid %d) survived SIGKILL; giving up on it", proc.pid)

    def _signal_group(self, sig: int) -> None:
        if self.proc is None:
            return
        # start_new_session: the SITL leads its own process group, id = its pid
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, sig)
