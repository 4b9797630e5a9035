"""MAVLink 2 signing: with a key, the vehicle signs everything and accepts only signed commands."""

from __future__ import annotations

import hashlib

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.codec import signing_timestamp
from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
from tests.sitl.client import MavClient
from tests.sitl.conftest import Factory, config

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


async def test_a_client_with_another_key_cannot_redirect_or_read_a_signed_vehicle(make_sim: Factory) -> None:
    """The vehicle answers a new address only for a correctly signed frame: another key's
    heartbeat moves nothing, so its sender gets no telemetry at all."""
    sim, signed = await make_sim(_cfg(), signing_key=KEY)
    other = await MavClient(system_id=250, signing_key=hashlib.sha256(b"other").digest()).open(
        sim.vehicle_ports[0]
    )
    try:
        other.heartbeat()
        before = len(signed.raw)
        await sim.advance(1.5)
        assert other.raw == []  # nothing redirected to it
        assert len(signed.raw) > before  # the ground station with the key still gets everything
        assert sim.vehicle_links[0].remote == ("127.0.0.1", signed.port)
    finally:
        other.close()


# ------------------------------------------------------------------ the reply-address rule
# A vehicle's link follows a new sender only on a valid MAVLink frame (CRC right) and, on a
# signed vehicle, only on a correctly signed one (sitl_sim/endpoint.py). Before, any
# datagram (one byte, unsigned on a signed mission) took the vehicle's telemetry away.


def _stranger_datagrams(key: bytes | None) -> list[tuple[str, bytes]]:
    """What a stranger sends, none of it a valid frame for a vehicle with ``key``."""
    plain = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(plain)
    bad_crc = hb[:-2] + bytes((hb[-2] ^ 0xFF, hb[-1]))
    out = [("one byte", b"\x00"), ("junk", b"\xfd" + bytes(range(40))), ("bad CRC", bad_crc)]
    if key is not None:
        out.append(("unsigned", hb))
        wrong = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
        wrong.signing.secret_key = hashlib.sha256(b"wrong").digest()
        wrong.signing.sign_outgoing = True
        wrong.signing.timestamp = signing_timestamp()
        out.append(("wrong key", mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(wrong)))
    return out


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
async def test_only_a_valid_frame_moves_the_reply_address(make_sim: Factory, signed: bool) -> None:
    key = KEY if signed else None
    cfg = _cfg() if signed else config()
    sim, gcs = await make_sim(cfg, signing_key=key)
    link = sim.vehicle_links[0]
    assert link.remote == ("127.0.0.1", gcs.port)
    stranger = await MavClient(system_id=250).open(sim.vehicle_ports[0])
    try:
        for what, data in _stranger_datagrams(key):
            stranger.send_raw(data)
            before = len(gcs.raw)
            await sim.advance(0.6)
            assert link.remote == ("127.0.0.1", gcs.port), what
            assert stranger.raw == [], what
            assert len(gcs.raw) > before, what  # telemetry still goes to the ground station
        if signed:  # a copy of the ground station's own signed frame, replayed from elsewhere
            frame = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs.out)
            gcs.send_raw(frame)
            await sim.advance(0.2)
            stranger.send_raw(frame)
            await sim.advance(0.6)
            assert link.remote == ("127.0.0.1", gcs.port) and stranger.raw == [], "replay"
        # A valid frame (signed with the key, on a signed vehicle) is a new ground station:
        # the vehicle answers it from then on, as PX4's UDP link does.
        if signed:
            stranger.out.signing.secret_key = KEY
            stranger.out.signing.sign_outgoing = True
            stranger.out.signing.timestamp = signing_timestamp()
        stranger.heartbeat()
        await sim.advance(0.6)
        assert link.remote == ("127.0.0.1", stranger.port)
        assert stranger.raw
    finally:
        stranger.close()
