"""Shared-port mode: 20 vehicles on one link, routed by target_system."""

from __future__ import annotations

from tests.sitl.client import stream_velocity
from tests.sitl.conftest import Factory, config


async def test_twenty_vehicles_on_one_port(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=20, flavour="px4"), shared=True)
    assert sim.vehicle_ports == []
    client.heartbeat()
    await sim.advance(1.5)
    sources = {m.get_srcSystem() for m in client.of_type("HEARTBEAT")}
    assert sources == set(range(1, 21))
    # all from one socket
    assert len({m.get_srcSystem() for m in client.of_type("LOCAL_POSITION_NED")}) == 20

    # a command addressed to 7 arms 7 only
    assert await client.command_ack(sim, 7, 400, 1) == 0
    assert [sid for sid in range(1, 21) if sim.truth(sid).armed] == [7]
    acks = [m.get_srcSystem() for m in client.of_type("COMMAND_ACK")]
    assert set(acks) == {7}

    # setpoints to 12 reach 12 only (12 needs the stream for OFFBOARD, the others do not get it)
    await stream_velocity(sim, client, 12, (0.0, 0.0, 0.0), 1.2)
    assert await client.command_ack(sim, 12, 176, 1, 6, 0) == 0
    assert await client.command_ack(sim, 13, 176, 1, 6, 0) == 1  # TEMPORARILY_REJECTED

    # a broadcast (target 0) data-stream request reaches every vehicle
    before = len(client.messages)
    client.command(0, 511, 32, 20_000)  # LOCAL_POSITION_NED at 50 Hz
    await sim.advance(1.0)
    new = client.messages[before:]
    acked = {m.get_srcSystem() for m in new if m.get_type() == "COMMAND_ACK" and m.command == 511}
    assert acked == set(range(1, 21))
    start = len(client.of_type("LOCAL_POSITION_NED", 5))
    await sim.advance(1.0)
    assert len(client.of_type("LOCAL_POSITION_NED", 5)) - start >= 45


async def test_one_vehicles_link_fault_on_a_shared_port(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=3, position_rate_hz=50.0), shared=True)
    client.heartbeat()
    sim.set_link_fault(2, loss_fraction=1.0)  # vehicle 2's traffic lost both ways
    await sim.advance(0.5)
    start = {s: len(client.of_type("LOCAL_POSITION_NED", s)) for s in (1, 2, 3)}
    await sim.advance(2.0)
    got = {s: len(client.of_type("LOCAL_POSITION_NED", s)) - start[s] for s in (1, 2, 3)}
    assert got[2] == 0 and got[1] >= 95 and got[3] >= 95
    client.command(2, 400, 1)
    await sim.advance(0.5)
    assert not sim.truth(2).armed  # the command to 2 was lost too
    assert await client.command_ack(sim, 3, 400, 1) == 0  # others unaffected
    sim.set_link_fault(2)  # healed
    assert await client.command_ack(sim, 2, 400, 1) == 0
