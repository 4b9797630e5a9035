"""Pieces of the link-trust tests: a controller clock a test moves, a socket-less listening
link, vehicle streams with GNSS noise and link faults delivered in arrival order."""

from __future__ import annotations

import asyncio
import heapq
import math
import random
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.network import Network
from swarmctl.link.transport import Peer, Transport
from swarmctl.urls import parse_url

LAT0, LON0, ALT0 = 47.397742, 8.545594, 498.0
_R = 6_371_008.8


class ManualClock:
    """Controller time that moves only when the test sets ``t``."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def wall_s(self, seconds: float) -> float:
        return seconds

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(0)

    async def sleep_until(self, deadline: float) -> None:
        await asyncio.sleep(0)


class StubLink(Transport):
    """A listening datagram link with no socket: records what the network sends, per peer."""

    addresses_peers = True

    def __init__(self, url: str = "udpin://127.0.0.1:14550") -> None:
        super().__init__(parse_url(url))
        self.sent: list[tuple[bytes, Peer]] = []
        self.closed_peers: set[Peer] = set()

    def send(self, data: bytes, peer: Peer = None) -> None:
        self.sent.append((bytes(data), peer))

    def has_peer(self, peer: Peer) -> bool:
        return peer not in self.closed_peers

    def close(self) -> None:
        pass


def stub_network(**kwargs: Any) -> tuple[Network, StubLink, ManualClock]:
    clock = ManualClock()
    kwargs.setdefault("timesync_hz", 0.0)
    net = Network(clock=clock, **kwargs)
    link = StubLink()
    net.transports[link.endpoint.key] = link
    net._peers[link.endpoint.key] = set()
    return net, link, clock


def sender(system_id: int, key: bytes | None = None, link_id: int = 1, timestamp: int | None = None) -> Any:
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp if timestamp is not None else signing_now()
    return mav


def signing_now() -> int:
    import time

    return int((time.time() - 1420070400) * 100_000)


def heartbeat(mav: Any, armed: bool = True) -> bytes:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if armed else 0)
    data: bytes = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, 6 << 16, mavlink.MAV_STATE_ACTIVE, 3
    ).pack(mav)
    return data


def position(
    mav: Any, time_boot_ms: int, ned_m: tuple[float, float, float], vel_ned_m_s: tuple[float, float, float]
) -> bytes:
    """GLOBAL_POSITION_INT of a point ``ned_m`` metres about (LAT0, LON0, ALT0)."""
    n, e, d = ned_m
    lat = LAT0 + math.degrees(n / _R)
    lon = LON0 + math.degrees(e / (_R * math.cos(math.radians(LAT0))))
    vn, ve, vd = vel_ned_m_s
    data: bytes = mavlink.MAVLink_global_position_int_message(
        time_boot_ms & 0xFFFFFFFF, round(lat * 1e7), round(lon * 1e7), round((ALT0 - d) * 1000),
        round(-d * 1000), round(vn * 100), round(ve * 100), round(vd * 100), 65535,
    ).pack(mav)  # fmt: skip
    return data


def gps_raw(mav: Any, h_acc_m: float) -> bytes:
    data: bytes = mavlink.MAVLink_gps_raw_int_message(
        0, 3, round(LAT0 * 1e7), round(LON0 * 1e7), 0, 0, 0, 0, 0, 10, h_acc=round(h_acc_m * 1000)
    ).pack(mav)
    return data


def ned_of(net: Network, system_id: int) -> tuple[float, float, float]:
    """The vehicle's position as the network holds it, in metres about (LAT0, LON0, ALT0)."""
    gp = net.vehicles[system_id].global_position
    assert gp is not None
    n = math.radians(gp.lat_deg - LAT0) * _R
    e = math.radians(gp.lon_deg - LON0) * _R * math.cos(math.radians(LAT0))
    return n, e, ALT0 - gp.alt_amsl_m


@dataclass
class Faults:
    """The SITL's link fault (each datagram: lost, or delayed latency + U(0, jitter)) and its
    GNSS noise (first-order Gauss-Markov per axis, std, correlation time; the reported
    velocity carries its drift back, -e / tau, as the SITL's does)."""

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    gps_std_m: float = 0.0
    gps_tau_s: float = 5.0


@dataclass(order=True)
class Arrival:
    at_s: float
    seq: int
    system_id: int = field(compare=False)
    data: bytes = field(compare=False)
    peer: Peer = field(compare=False)


def genuine_stream(
    system_ids: list[int], duration_s: float, faults: Faults, *, rate_hz: float = 20.0,
    max_speed_m_s: float = 10.0, max_accel_m_s2: float = 4.0, seed: int = 1, t0: float = 1000.0,
) -> Iterator[Arrival]:
    """Each vehicle flies a random smooth course (speed up to ``max_speed_m_s``, horizontal and
    a little vertical), sending GLOBAL_POSITION_INT at ``rate_hz`` and GPS_RAW_INT (h_acc =
    the noise's std, at least 0.1 m) at 1 Hz, from its own peer; yields what arrives, in
    arrival order (controller clock = vehicle time + ``t0`` - 100 s)."""
    rng = random.Random(seed)
    gen = np.random.default_rng(seed)
    n = len(system_ids)
    pos = np.zeros((n, 3))
    pos[:, 1] = 10.0 * np.arange(n)
    pos[:, 2] = -10.0
    vel = np.zeros((n, 3))
    goal = np.zeros((n, 3))
    err = gen.normal(size=(n, 3)) * faults.gps_std_m
    mavs = [sender(s) for s in system_ids]
    peers: list[Peer] = [("127.0.0.1", 20000 + s) for s in system_ids]
    dt = 1.0 / rate_hz
    steps = round(duration_s * rate_hz)
    heap: list[Arrival] = []
    seq = 0
    a = math.exp(-dt / faults.gps_tau_s) if faults.gps_tau_s > 0 else 0.0
    for k in range(steps):
        t = 100.0 + k * dt  # vehicle clock (boot time, s)
        if k % round(rate_hz * 3) == 0:  # a new wanted velocity every 3 s
            goal = gen.uniform(-1.0, 1.0, size=(n, 3)) * [max_speed_m_s, max_speed_m_s, 1.0]
            norm = np.linalg.norm(goal[:, :2], axis=1, keepdims=True)
            goal[:, :2] *= np.minimum(1.0, max_speed_m_s / np.maximum(norm, 1e-9))
        dv = np.clip(goal - vel, -max_accel_m_s2 * dt, max_accel_m_s2 * dt)
        new_vel = vel + dv
        pos = pos + 0.5 * (vel + new_vel) * dt
        vel = new_vel
        err = a * err + faults.gps_std_m * math.sqrt(1.0 - a * a) * gen.normal(size=(n, 3))
        seen = pos + err
        seen_vel = vel - (err / faults.gps_tau_s if faults.gps_tau_s > 0 else 0.0)
        for i, sid in enumerate(system_ids):
            frames = [position(mavs[i], round(t * 1000), tuple(seen[i]), tuple(seen_vel[i]))]
            if k % round(rate_hz) == 0:
                frames.append(gps_raw(mavs[i], max(faults.gps_std_m, 0.1)))
            for data in frames:
                if rng.random() < faults.loss:
                    continue
                delay = faults.latency_s + rng.uniform(0.0, faults.jitter_s)
                heapq.heappush(heap, Arrival(t0 + (t - 100.0) + delay, seq, sid, data, peers[i]))
                seq += 1
        horizon = t0 + (t - 100.0)
        while heap and heap[0].at_s <= horizon:
            yield heapq.heappop(heap)
    while heap:
        yield heapq.heappop(heap)


def deliver(net: Network, link: StubLink, clock: ManualClock, arrivals: Iterator[Arrival]) -> int:
    """Feed ``arrivals`` to the network at their times; the number delivered."""
    count = 0
    for a in arrivals:
        clock.t = max(clock.t, a.at_s)
        net._on_bytes(a.data, a.peer, link)
        count += 1
    return count
