"""A forger during a real SITL flight (link trust, docs/mavlink.md): one flight, a JSON verdict.

While the flock flies, a forger sends GLOBAL_POSITION_INT as vehicle 1 (system id 1) at
20 Hz to the controller's port for it, claiming vehicle 1 is ``offset_m`` farther out from
the flock than it is (the flock law would pull it in, toward the others). It knows the
vehicle's clock (it reads the SITL's): every other packet is stamped as the vehicle stamps
its own, the rest ``lead_ms`` ahead (which, without the clock check, makes every genuine
sample look older and dropped).

``--forger raw``: the forger spoofs vehicle 1's own source address (a raw socket with
IP_HDRINCL: run it in a network namespace of its own, ``unshare -n``, as root).
``--forger socket``: the loopback equivalent, a second UDP socket on another port.
``--signed``: the mission signs its links; the forger has no key (its frames are unsigned,
or signed with a wrong key, alternately).

Collisions are judged by the SITL's ground truth (its crash events). Prints one JSON line:
collisions, exit status, completed, forged packets sent, bad packets, and per vehicle what
the trust checks rejected. Run: ``python -m tests.system.spoof_flight --forger raw``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import socket
import struct
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bench.fault_matrix import _min_airborne_distance
from sitl_sim.simulator import Simulator
from swarmctl.flight import Flight
from swarmctl.mission import Mission
from tests.system.harness import fly_against_sitl, free_port_block, load_on_free_ports

__all__ = ["fly_with_forger", "main"]


def _ip_udp(src: tuple[str, int], dst: tuple[str, int], payload: bytes, ident: int) -> bytes:
    """An IPv4 + UDP datagram from ``src`` to ``dst`` (UDP checksum 0: none, allowed on IPv4;
    the kernel fills in the IP checksum)."""
    udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0) + payload
    header = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), ident & 0xFFFF, 0, 64,
                         socket.IPPROTO_UDP, 0, socket.inet_aton(src[0]), socket.inet_aton(dst[0]))
    return header + udp


class Forger:
    """Sends as system id 1, from ``src`` (raw: spoofed) or from a socket of its own."""

    def __init__(self, kind: str, src: tuple[str, int], dst: tuple[str, int]) -> None:
        self.kind, self.src, self.dst = kind, src, dst
        if kind == "raw":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
            self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_HDRINCL, 1)
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.wrong = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.wrong.signing.secret_key = bytes(32)  # not the mission's key
        self.wrong.signing.sign_outgoing = True
        self.wrong.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.sent = 0

    def send(self, msg: Any, wrong_key: bool) -> None:
        data = msg.pack(self.wrong if wrong_key else self.plain)
        try:
            if self.kind == "raw":
                self.sock.sendto(_ip_udp(self.src, self.dst, data, self.sent), (self.dst[0], 0))
            else:
                self.sock.sendto(data, self.dst)
            self.sent += 1
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        self.sock.close()


def mission_for(signed: bool, speedup: float, key_dir: Path) -> Mission:
    # Free ports, chosen here: the vehicles entry below replaces the file's, whose ports
    # load_on_free_ports would have moved.
    vehicles: dict[str, Any] = {"count": 6, "id": "px4-{n}", "url": "udpin://127.0.0.1:{port}",
                                "port": free_port_block(6), "system_id": 1}
    if signed:
        key = key_dir / "swarm.key"
        key.write_text(bytes(range(1, 33)).hex() + "\n")
        key.chmod(0o600)
        vehicles["signing_key_file"] = str(key)
    return load_on_free_ports(
        "demo.yaml", vehicles=[vehicles], log={"tlog": False, "trace": False, "summary": False},
        sitl={"speedup": speedup, "layout": {"type": "grid", "spacing_m": 4.0}},
        phases={"flock": {"timeout_s": 240.0}},
    )


async def fly_with_forger(forger_kind: str, signed: bool, *, speedup: float = 4.0, offset_m: float = 25.0,
                          lead_ms: int = 1000, timeout_s: float = 200.0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        return await _fly(forger_kind, signed, Path(tmp), speedup, offset_m, lead_ms, timeout_s)


async def _fly(forger_kind: str, signed: bool, work_dir: Path, speedup: float, offset_m: float,
               lead_ms: int, timeout_s: float) -> dict[str, Any]:
    mission = mission_for(signed, speedup, work_dir)
    gcs_port = mission.vehicles[0].link.port
    assert gcs_port is not None
    closest = [math.inf]
    forgers: list[Forger] = []

    async def during(flight: Flight, sim: Simulator) -> None:
        while not flight.loop.flocking:
            closest[0] = min(closest[0], _min_airborne_distance(sim))
            await asyncio.sleep(0.05 / speedup)
        if forger_kind == "none":
            while True:
                closest[0] = min(closest[0], _min_airborne_distance(sim))
                await asyncio.sleep(0.05 / speedup)
        src = ("127.0.0.1", sim.vehicle_ports[0])  # vehicle 1's own socket
        forger = Forger(forger_kind, src, ("127.0.0.1", gcs_port))
        forgers.append(forger)
        ap = sim.autopilots[0]
        k = 0
        try:
            while True:
                pos = np.asarray(sim.positions_ned_m, dtype=np.float64)
                me = pos[0]
                others = pos[1:].mean(axis=0)
                out = me[:2] - others[:2]
                out /= max(float(np.linalg.norm(out)), 1e-6)
                fake = me.copy()
                fake[:2] += offset_m * out
                lat, lon, alt = sim.origins.geodetic(fake[None, :])
                home_alt = float(sim.origins.geodetic(np.array([ap.home_world]))[2][0])
                v = sim.velocities_ned_m_s[0]
                stamp = round(sim.clock_s() * 1000) + (lead_ms if k % 2 == 0 else 0)
                msg = mavlink.MAVLink_global_position_int_message(
                    stamp & 0xFFFFFFFF, round(float(lat[0]) * 1e7), round(float(lon[0]) * 1e7),
                    round(float(alt[0]) * 1000), round((float(alt[0]) - home_alt) * 1000),
                    round(float(v[0]) * 100), round(float(v[1]) * 100), round(float(v[2]) * 100), 65535,
                )
                forger.send(msg, wrong_key=signed and k % 2 == 1)
                k += 1
                closest[0] = min(closest[0], _min_airborne_distance(sim))
                await asyncio.sleep(0.05 / speedup)  # 20 Hz of sim time
        finally:
            forger.close()

    t0 = time.monotonic()
    report, sim, flight = await fly_against_sitl(mission, timeout_s=timeout_s, work_dir=work_dir,
                                                 during=during)
    net = flight.network
    rejected = {fv.spec.id: dict(getattr(fv.state, "rejected", {})) for fv in flight.vehicles}
    sources = {fv.spec.id: dict(getattr(fv.state, "rejected_sources", {})) for fv in flight.vehicles}
    return {
        "forger": forger_kind,
        "signed": signed,
        "collisions": len(sim.events),
        "crash_causes": [e.cause for e in sim.events],
        "min_true_separation_m": closest[0],
        "completed": report.completed,
        "stop_reason": report.stop_reason,
        "exit_status": report.exit_status,
        "arrived": sum(v.arrived for v in report.vehicles),
        "vehicles": len(report.vehicles),
        "forged_sent": forgers[0].sent if forgers else 0,
        "bad_packets": net.bad_packets,
        "rejected": rejected,
        "rejected_sources": sources,
        "positions_dropped": {fv.spec.id: fv.state.positions_dropped for fv in flight.vehicles},
        "wall_s": round(time.monotonic() - t0, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--forger", choices=("raw", "socket", "none"), default="raw")
    p.add_argument("--signed", action="store_true")
    p.add_argument("--speedup", type=float, default=4.0)
    p.add_argument("--offset-m", type=float, default=25.0)
    p.add_argument("--lead-ms", type=int, default=1000)
    p.add_argument("--timeout-s", type=float, default=200.0)
    a = p.parse_args(argv)
    result = asyncio.run(fly_with_forger(a.forger, a.signed, speedup=a.speedup, offset_m=a.offset_m,
                                         lead_ms=a.lead_ms, timeout_s=a.timeout_s))
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
