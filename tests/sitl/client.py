"""A small real-UDP MAVLink client for SITL tests (pymavlink codec, asyncio socket).

It plays the ground station: binds a loopback socket, sends pymavlink-packed
messages to a vehicle port, and records everything that comes back.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.codec import signing_timestamp
from sitl_sim.simulator import Simulator

NAN = math.nan


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, client: MavClient) -> None:
        self.client = client

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.client.raw.append(data)
        try:
            msgs = self.client.parser.parse_buffer(data) or []
        except Exception:
            msgs = []
        answer = False
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                self.client.messages.append(m)
                answer = answer or m.get_type() == "HEARTBEAT"
        if answer and self.client.auto_heartbeat:
            # A ground station's 1 Hz heartbeat, in sim time: one back for each datagram of
            # vehicle heartbeats, so the vehicles' ground-station-loss failsafes stay quiet.
            self.client.heartbeat_to(addr)


class MavClient:
    def __init__(self, system_id: int = 255, signing_key: bytes | None = None) -> None:
        self.out = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        if signing_key is not None:
            self.out.signing.secret_key = signing_key
            self.out.signing.sign_outgoing = True
            self.out.signing.timestamp = signing_timestamp()
            self.parser.signing.secret_key = signing_key
        self.messages: list[Any] = []
        self.raw: list[bytes] = []
        self.transport: asyncio.DatagramTransport | None = None
        self.port = 0
        self.remote: tuple[str, int] | None = None
        # Answer vehicle heartbeats with ours (the make_sim fixture's client does);
        # tests of the ground-station-loss failsafes turn it off to play a dead GCS.
        self.auto_heartbeat = False

    async def open(self, remote_port: int | None = None) -> MavClient:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), local_addr=("127.0.0.1", 0))
        self.transport = transport
        self.port = transport.get_extra_info("sockname")[1]
        if remote_port is not None:
            self.remote = ("127.0.0.1", remote_port)
        return self

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def send(self, msg: Any, port: int | None = None) -> None:
        assert self.transport is not None
        addr = ("127.0.0.1", port) if port is not None else self.remote
        assert addr is not None
        self.transport.sendto(msg.pack(self.out), addr)

    def send_raw(self, data: bytes, port: int | None = None) -> None:
        assert self.transport is not None
        addr = ("127.0.0.1", port) if port is not None else self.remote
        assert addr is not None
        self.transport.sendto(data, addr)

    def heartbeat(self, port: int | None = None) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), port)

    def heartbeat_to(self, addr: Any) -> None:
        if self.transport is not None:
            self.transport.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(self.out), addr)

    def of_type(self, name: str, system_id: int | None = None) -> list[Any]:
        return [
            m
            for m in self.messages
            if m.get_type() == name and (system_id is None or m.get_srcSystem() == system_id)
        ]

    def last(self, name: str, system_id: int | None = None) -> Any:
        found = self.of_type(name, system_id)
        return found[-1] if found else None

    def command(self, target: int, command: int, *params: float, port: int | None = None) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(mavlink.MAVLink_command_long_message(target, 1, command, 0, *p), port)

    async def command_ack(
        self, sim: Simulator, target: int, command: int, *params: float, port: int | None = None
    ) -> int:
        """Send a COMMAND_LONG and advance the sim until its COMMAND_ACK arrives."""
        before = len(self.messages)
        self.command(target, command, *params, port=port)
        for _ in range(200):
            await sim.advance(sim.dt_s)
            for m in self.messages[before:]:
                if m.get_type() == "COMMAND_ACK" and m.command == command and m.get_srcSystem() == target:
                    return int(m.result)
        raise AssertionError(f"no COMMAND_ACK for {command} from {target}")

    def velocity(
        self,
        target: int,
        north: float,
        east: float,
        down: float,
        port: int | None = None,
        type_mask: int = 0x0DC7,
        frame: int = mavlink.MAV_FRAME_LOCAL_NED,
    ) -> None:
        self.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, target, 1, frame, type_mask, 0, 0, 0, north, east, down, 0, 0, 0, 0, 0
            ),
            port,
        )

    def position(self, target: int, north: float, east: float, down: float, port: int | None = None) -> None:
        self.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, target, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, north, east, down, 0, 0, 0, 0, 0, 0, 0, 0
            ),
            port,
        )


async def stream_velocity(
    sim: Simulator,
    client: MavClient,
    target: int,
    v: tuple[float, float, float],
    seconds: float,
    port: int | None = None,
    rate_hz: float = 10.0,
) -> None:
    """Send velocity setpoints at ``rate_hz`` of sim time for ``seconds`` while advancing."""
    for _ in range(max(1, round(seconds * rate_hz))):
        client.velocity(target, *v, port=port)
        await sim.advance(1.0 / rate_hz)


async def fly_up(
    sim: Simulator, client: MavClient, target: int, port: int | None = None, alt_m: float = 5.0
) -> None:
    """Arm, take off (flavour-appropriate) and wait until airborne at ``alt_m``."""
    ap = sim.by_system_id[target]
    if ap.profile.name == "ardupilot":
        assert await client.command_ack(sim, target, 176, 1, 4, 0, port=port) == 0
        param7 = alt_m
    else:
        param7 = ap._home_alt_amsl_m() + alt_m
    assert await client.command_ack(sim, target, 400, 1, port=port) == 0
    assert await client.command_ack(sim, target, 22, 0, 0, 0, NAN, NAN, NAN, param7, port=port) == 0
    assert await sim.wait_until(lambda: -sim.truth(target).position_ned_m[2] > alt_m - 0.3, 20.0)
    await sim.advance(0.5)
