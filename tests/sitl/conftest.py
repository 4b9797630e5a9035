"""Fixtures for SITL component tests: an unpaced simulator (sim time moves only when the
test advances it, so tests are fast and deterministic) and a real-UDP client."""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace
from typing import Any

import pytest

from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
from sitl_sim.simulator import Simulator
from tests.sitl.client import MavClient

Factory = Callable[..., Awaitable[tuple[Simulator, MavClient]]]


def config(vehicles: int = 1, flavour: str = "px4", **kwargs: Any) -> SimConfig:
    starts = kwargs.pop("starts", None)
    vs = tuple(
        VehicleConfig(i + 1, flavour, starts[i] if starts else (0.0, 10.0 * i, 0.0))  # type: ignore[arg-type]
        for i in range(vehicles)
    )
    kwargs.setdefault("ports", PortsConfig(base_port=0))
    return SimConfig(vehicles=vs, **kwargs)


@pytest.fixture
async def make_sim() -> AsyncIterator[Factory]:
    opened: list[tuple[Simulator, MavClient]] = []

    async def factory(
        cfg: SimConfig | None = None, *, signing_key: bytes | None = None, shared: bool = False, **kwargs: Any
    ) -> tuple[Simulator, MavClient]:
        client = await MavClient(signing_key=signing_key).open()
        client.auto_heartbeat = True
        cfg = cfg or config(**kwargs)
        if shared:
            cfg = replace(cfg, ports=PortsConfig(base_port=0, shared_port=client.port))
        sim = Simulator(cfg, paced=False)
        await sim.start()
        opened.append((sim, client))
        if shared:
            assert sim.shared_local_port is not None
            client.remote = ("127.0.0.1", sim.shared_local_port)
        else:
            # base_port 0: a vehicle talks to whoever talks to it first.
            for port in sim.vehicle_ports:
                client.heartbeat(port)
            client.remote = ("127.0.0.1", sim.vehicle_ports[0])
        await sim.advance(0.2)
        return sim, client

    yield factory
    for sim, client in opened:
        client.close()
        await sim.stop()
