"""The receive backlog (swarmctl/link/backlog.py): what arrives while a tick is due waits.

Units on :class:`ReceiveBacklog` (order, gate, capacity, release), then the property it
exists for, on real UDP sockets: datagrams ready when a control tick falls due are
decoded after that tick, not before it (asyncio runs the ready sockets' callbacks of a
loop pass before a timer's task).
"""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Any

import pytest

from swarmctl.control import ControlLoop, FlockVehicle
from swarmctl.link.autopilots import Px4Profile
from swarmctl.link.backlog import ReceiveBacklog
from swarmctl.link.clock import WallClock
from swarmctl.link.network import Network
from swarmctl.mission import parse_mission
from swarmctl.vehicle_fsm import State, VehicleFsm
from tests.system.harness import free_port_block

T: Any = object()  # a transport stand-in: the backlog only hands it on


def _recording() -> tuple[ReceiveBacklog, list[bytes]]:
    got: list[bytes] = []
    return ReceiveBacklog(lambda data, peer, transport: got.append(data), capacity=4), got


def test_with_the_gate_open_bytes_are_processed_at_once() -> None:
    backlog, got = _recording()
    backlog.receive(b"a", None, T)
    backlog.gate = lambda: False
    backlog.receive(b"b", None, T)
    assert got == [b"a", b"b"] and len(backlog) == 0 and backlog.deferred == 0


async def test_bytes_wait_while_the_gate_is_closed_and_are_processed_in_order_after_release() -> None:
    backlog, got = _recording()
    closed = True
    backlog.gate = lambda: closed
    backlog.receive(b"a", None, T)
    backlog.receive(b"b", None, T)
    closed = False
    backlog.receive(b"c", None, T)  # the gate is open, but older bytes wait: c queues behind them
    assert got == [] and len(backlog) == 3
    backlog.release()
    backlog.release()  # one drain scheduled, not two
    assert got == []  # processed in the event loop's next pass, not inside release()
    await asyncio.sleep(0)
    assert got == [b"a", b"b", b"c"] and len(backlog) == 0
    assert backlog.deferred == 3 and backlog.most_waiting == 3


async def test_all_that_waited_at_a_release_is_processed_even_if_the_next_tick_is_already_due() -> None:
    """Ticks that overrun (the next deadline past at every release) must not starve the
    receive path: each release processes everything that waited, one tick late."""
    backlog, got = _recording()
    backlog.gate = lambda: True  # always a tick due
    backlog.receive(b"a", None, T)
    backlog.receive(b"b", None, T)
    backlog.release()
    backlog.receive(b"c", None, T)  # after the release, before its drain: waits for the gate
    await asyncio.sleep(0)
    assert got == [b"a", b"b"] and len(backlog) == 1
    backlog.release()
    await asyncio.sleep(0)
    assert got == [b"a", b"b", b"c"] and len(backlog) == 0


async def test_past_what_was_owed_the_drain_goes_on_while_the_gate_is_open_and_stops_as_it_closes() -> None:
    got: list[bytes] = []
    due = [True]
    backlog = ReceiveBacklog(lambda data, peer, transport: got.append(data))
    backlog.gate = lambda: due[0]
    backlog.receive(b"a", None, T)
    backlog.release()  # owes a
    for k in range(4):
        backlog.receive(bytes([k]), None, T)  # arrive before the drain runs

    def process(data: bytes, peer: Any, transport: Any) -> None:
        got.append(data)
        if len(got) == 3:
            due[0] = True  # the next tick falls due in the middle of the drain

    backlog.process = process
    due[0] = False
    await asyncio.sleep(0)
    assert got == [b"a", b"\x00", b"\x01"] and len(backlog) == 2
    due[0] = False
    backlog.release()
    await asyncio.sleep(0)
    assert got == [b"a", *(bytes([k]) for k in range(4))]


async def test_at_capacity_the_oldest_waiting_is_dropped_counted_and_reported_once() -> None:
    backlog, got = _recording()
    reports: list[str] = []
    backlog.report = reports.append
    backlog.gate = lambda: True
    for k in range(6):
        backlog.receive(bytes([k]), None, T)
    assert len(backlog) == 4 and backlog.dropped == 2
    assert len(reports) == 1 and "receive backlog full (4 waiting" in reports[0]
    backlog.gate = None
    backlog.release()
    await asyncio.sleep(0)
    assert got == [bytes([k]) for k in range(2, 6)]


def test_capacity_must_be_positive() -> None:
    with pytest.raises(ValueError, match="capacity"):
        ReceiveBacklog(lambda data, peer, transport: None, capacity=0)


def _mission(base_port: int, n: int) -> Any:
    return parse_mission({
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "altitude_m": 10.0,
        "control_rate_hz": 20.0,
        "vehicles": [{"id": f"v{i}", "url": f"udpin://127.0.0.1:{base_port + i}", "system_id": i + 1}
                     for i in range(n)],
        "waypoints": [{"north_m": 20.0, "east_m": 0.0}],
    })


async def test_datagrams_ready_when_a_tick_falls_due_are_decoded_after_that_tick() -> None:
    """20 links, each with a datagram waiting as the deadline passes (the event loop was
    busy): the tick runs first, then the 20 datagrams. Without the backlog, asyncio ran
    the 20 read callbacks of that loop pass before the tick's task."""
    n = 20
    base = free_port_block(n)
    mission = _mission(base, n)
    order: list[str] = []
    async with Network(clock=WallClock()) as net:
        for spec in mission.vehicles:
            await net.open(spec.url)
        vehicles = [FlockVehicle(spec, Px4Profile(), net.expect(spec.system_id),
                                 fsm=VehicleFsm(State.CONNECTING)) for spec in mission.vehicles]
        loop = ControlLoop(mission, net, vehicles, net.clock)
        decode = net.backlog.process

        def process(data: bytes, peer: Any, transport: Any) -> None:
            order.append("rx")
            decode(data, peer, transport)

        net.backlog.process = process
        loop.tick_hooks.append(lambda rec: order.append("tick"))
        run = asyncio.create_task(loop.run(lambda: loop.ticks >= 3))
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            await asyncio.wait_for(loop.after_next_tick(5.0), 5.0)
            assert loop.ticks == 1
            order.clear()
            for i in range(n):
                sender.sendto(b"\xfd\x00not mavlink", ("127.0.0.1", base + i))
            time.sleep(1.5 * loop.period_s)  # noqa: ASYNC251 (the loop busy: the next deadline passes)
            await asyncio.wait_for(loop.after_next_tick(5.0), 5.0)
            await asyncio.sleep(0)  # the drain, in the pass after the tick
            await asyncio.wait_for(run, 5.0)
        finally:
            sender.close()
    assert order[0] == "tick", order
    assert order.count("rx") == n and net.bad_packets >= n  # every datagram was decoded after it
    assert net.backlog.deferred >= n and net.backlog.gate is None and len(net.backlog) == 0
