"""MAVLink 2 signing: with a key, the vehicle signs everything and accepts only signed commands."""

from __future__ import annotations

import hashlib

from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
from tests.sitl.client import MavClient
from tests.sitl.conftest import Factory

KEY = hashlib.sha256(b"swarm secret").digest()


def _cfg() -> SimConfig:
    return SimConfig(vehicles=(VehicleConfig(1),), ports=PortsConfig(base_port=0), signing_key=KEY)


async def test_vehicle_signs_its_stream(make_sim: Factory) -> None:
    sim, client = await make_sim(_cfg(), signing_key=KEY)
    await sim.advance(1.5)
    # every datagram's frames carry the signed flag, and pymavlink with the key accepts them
    assert client.raw and all(d[0] == 0xFD and d[2] & 0x01 for d in client.raw)
    assert client.last("HEARTBEAT", 1) is not None
    assert client.parser.signing.goodsig_count > 0
    assert client.parser.signing.badsig_count == 0


async def test_unsigned_and_wrongly_signed_commands_are_rejected(make_sim: Factory) -> None:
    sim, signed = await make_sim(_cfg(), signing_key=KEY)
    port = sim.vehicle_ports[0]
    unsigned = await MavClient(system_id=254).open(port)
    wrong = await MavClient(system_id=253, signing_key=hashlib.sha256(b"wrong").digest()).open(port)
    try:
        for c in (unsigned, wrong):
            c.command(1, 400, 1)
            await sim.advance(0.5)
            assert not sim.truth(1).armed
        assert not [m for m in signed.of_type("COMMAND_ACK") if m.command == 400]
        assert await signed.command_ack(sim, 1, 400, 1) == 0
        assert sim.truth(1).armed
    finally:
        unsigned.close()
        wrong.close()


async def test_unsigned_client_cannot_read_a_signed_vehicle_without_key(make_sim: Factory) -> None:
    sim, _ = await make_sim(_cfg(), signing_key=KEY)
    other = await MavClient(system_id=250, signing_key=hashlib.sha256(b"other").digest()).open(
        sim.vehicle_ports[0]
    )
    try:
        other.heartbeat()
        await sim.advance(1.5)
        assert other.raw  # bytes arrive
        assert other.of_type("HEARTBEAT") == []  # but do not verify with another key
    finally:
        other.close()
