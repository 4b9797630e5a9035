"""Parameter reads: decoding per MAV_PARAM_TYPE and autopilot encoding, retries, missing names."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import Mapping
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.network import Network
from swarmctl.link.params import decode_param_value, encoding_for, read_params
from tests.link.fake_vehicle import FakeVehicle, until

T = mavlink


def _bits(value: int, fmt: str = "<i") -> bytes:
    return struct.pack(fmt, value) + b"\x00" * (4 - struct.calcsize(fmt))


@pytest.mark.parametrize(
    ("raw", "ptype", "expected"),
    [
        (_bits(4), T.MAV_PARAM_TYPE_INT32, 4.0),
        (_bits(-1), T.MAV_PARAM_TYPE_INT32, -1.0),  # the bits of a NaN
        (_bits(2**31 - 1), T.MAV_PARAM_TYPE_INT32, 2147483647.0),
        (_bits(0xFFFFFFFF, "<I"), T.MAV_PARAM_TYPE_UINT32, 4294967295.0),
        (_bits(-3, "<b"), T.MAV_PARAM_TYPE_INT8, -3.0),
        (_bits(200, "<B"), T.MAV_PARAM_TYPE_UINT8, 200.0),
        (_bits(-300, "<h"), T.MAV_PARAM_TYPE_INT16, -300.0),
        (struct.pack("<f", 1.5), T.MAV_PARAM_TYPE_REAL32, 1.5),
    ],
)
def test_bytewise_integers_are_their_bytes(raw: bytes, ptype: int, expected: float) -> None:
    assert decode_param_value(raw, ptype, "bytewise") == expected


@pytest.mark.parametrize(
    ("value", "ptype", "expected"),
    [(5.0, T.MAV_PARAM_TYPE_INT8, 5.0), (255.0, T.MAV_PARAM_TYPE_INT16, 255.0),
     (-1.0, T.MAV_PARAM_TYPE_INT32, -1.0), (2.5, T.MAV_PARAM_TYPE_REAL32, 2.5)],
)  # fmt: skip
def test_c_cast_values_are_the_float(value: float, ptype: int, expected: float) -> None:
    assert decode_param_value(struct.pack("<f", value), ptype, "c_cast") == expected


def test_encoding_by_autopilot() -> None:
    assert encoding_for("px4") == "bytewise" and encoding_for("PX4") == "bytewise"
    assert encoding_for("ardupilot") == "c_cast"
    assert encoding_for(T.MAV_AUTOPILOT_PX4) == "bytewise"
    assert encoding_for(T.MAV_AUTOPILOT_ARDUPILOTMEGA) == "c_cast"
    assert encoding_for(None) == "c_cast"


class ParamVehicle(FakeVehicle):
    """Answers PARAM_REQUEST_READ from a table, PX4 style (bytewise) or ArduPilot style (cast)."""

    def __init__(self, *args: Any, table: Mapping[str, tuple[float, int]], drop_first: set[str],
                 **kwargs: Any) -> None:  # fmt: skip
        super().__init__(*args, **kwargs)
        self.table = table
        self.drop_first = set(drop_first)
        self.requests: list[str] = []

    def requests_seen(self) -> list[Any]:
        return self.of_type("PARAM_REQUEST_READ")

    def answer_pending(self, answered: int) -> int:
        reqs = self.requests_seen()
        for msg in reqs[answered:]:
            name = msg.param_id
            self.requests.append(name)
            if name in self.drop_first:
                self.drop_first.discard(name)
                continue
            if name not in self.table:
                continue  # as ArduPilot: no answer for an unknown name
            value, ptype = self.table[name]
            if self.autopilot == T.MAV_AUTOPILOT_PX4 and ptype != T.MAV_PARAM_TYPE_REAL32:
                value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            self.send(T.MAVLink_param_value_message(name.encode(), value, ptype, len(self.table), 0))
        return len(reqs)


async def _serve(fake: ParamVehicle, stop: asyncio.Event) -> None:
    answered = 0
    while not stop.is_set():
        answered = fake.answer_pending(answered)
        await asyncio.sleep(0.005)


@pytest.mark.parametrize("autopilot", [T.MAV_AUTOPILOT_PX4, T.MAV_AUTOPILOT_ARDUPILOTMEGA])
async def test_read_params_decodes_retries_and_leaves_out_the_silent(autopilot: int) -> None:
    table = {
        "NAV_DLL_ACT": (2, T.MAV_PARAM_TYPE_INT32),
        "COM_OF_LOSS_T": (1.5, T.MAV_PARAM_TYPE_REAL32),
        "NEG": (-1, T.MAV_PARAM_TYPE_INT32),
    }
    async with Network() as net:
        t = await net.open("udpin://127.0.0.1:0")
        assert t.local_address is not None
        fake = ParamVehicle(4, t.local_address, autopilot=autopilot, table=table,
                            drop_first={"COM_OF_LOSS_T"})  # fmt: skip
        await fake.start()
        stop = asyncio.Event()
        server = asyncio.create_task(_serve(fake, stop))
        try:
            fake.heartbeat()
            assert await until(lambda: net.vehicle(4).last_heartbeat is not None)
            got = await read_params(net, 4, ["NAV_DLL_ACT", "COM_OF_LOSS_T", "NEG", "NOPE"],
                                    timeout_s=0.3, retries=2)  # fmt: skip
        finally:
            stop.set()
            await server
            fake.close()
    assert got == {"NAV_DLL_ACT": 2.0, "COM_OF_LOSS_T": 1.5, "NEG": -1.0}
    assert fake.requests.count("COM_OF_LOSS_T") == 2  # dropped once, asked again
    assert fake.requests.count("NOPE") == 3  # first try and two retries, then given up
    assert fake.requests.count("NAV_DLL_ACT") == 1
    req = fake.requests_seen()[0]
    assert req.target_system == 4 and req.target_component == 1 and req.param_index == -1
    assert net.param_listeners == []


async def test_parameter_names_are_checked() -> None:
    async with Network() as net:
        with pytest.raises(ValueError, match=r"1\.\.16 ASCII"):
            await read_params(net, 1, ["A_NAME_LONGER_THAN_16"])
        assert await read_params(net, 1, []) == {}


async def test_optional_names_are_asked_along_but_not_waited_for() -> None:
    table = {"NAV_DLL_ACT": (2, T.MAV_PARAM_TYPE_INT32), "OPT_HERE": (7, T.MAV_PARAM_TYPE_INT32)}
    async with Network() as net:
        t = await net.open("udpin://127.0.0.1:0")
        assert t.local_address is not None
        fake = ParamVehicle(5, t.local_address, table=table, drop_first=set())
        await fake.start()
        stop = asyncio.Event()
        server = asyncio.create_task(_serve(fake, stop))
        try:
            fake.heartbeat()
            assert await until(lambda: net.vehicle(5).last_heartbeat is not None)
            loop = asyncio.get_running_loop()
            start = loop.time()
            got = await read_params(net, 5, ["NAV_DLL_ACT"], optional=["OPT_HERE", "OPT_MISSING"],
                                    timeout_s=0.3, retries=10)  # fmt: skip
            elapsed = loop.time() - start
        finally:
            stop.set()
            await server
            fake.close()
    assert got == {"NAV_DLL_ACT": 2.0, "OPT_HERE": 7.0}
    assert fake.requests.count("OPT_MISSING") == 1  # no retries for an optional name
    assert elapsed < 1.0  # the needed one at once, then one timeout_s for the missing optional
