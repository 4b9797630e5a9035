"""A scriptable pymavlink peer on loopback UDP that plays one vehicle for component tests.

It sends what a test tells it to (heartbeats, positions, garbage), records what
it receives, and answers COMMAND_LONG through a policy function so tests can
deny, drop or delay acknowledgements. With ``answer_timesync`` it answers
TIMESYNC requests as PX4 does, from a boot clock ``boot_s()`` of its own.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.framing import frame_v2

AckPolicy = Callable[[Any], int | None]  # COMMAND_LONG -> MAV_RESULT, or None = stay silent


def accept_all(_: Any) -> int | None:
    return int(mavlink.MAV_RESULT_ACCEPTED)


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, owner: FakeVehicle) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.owner._on_datagram(data)


class FakeVehicle:
    def __init__(
        self,
        system_id: int,
        gcs_address: tuple[str, int],
        *,
        autopilot: int = mavlink.MAV_AUTOPILOT_PX4,
        signing_key: bytes | None = None,
        ack_policy: AckPolicy = accept_all,
    ) -> None:
        self.system_id = system_id
        self.gcs_address = gcs_address
        self.autopilot = autopilot
        self.ack_policy = ack_policy
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self.rx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self.rx.robust_parsing = True
        if signing_key is not None:
            for m in (self.mav, self.rx):
                m.signing.secret_key = signing_key
                m.signing.link_id = 1
                m.signing.timestamp = int((time.time() - 1420070400) * 100_000)
                m.signing.sign_outgoing = True
        self.received: list[Any] = []
        self.commands: list[Any] = []
        self.custom_mode = 0
        self.base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self._transport: asyncio.DatagramTransport | None = None
        self.answer_timesync = False
        self.booted_at = time.monotonic()  # boot_s() counts from here

    def boot_s(self) -> float:
        """The fake's boot clock (s)."""
        return time.monotonic() - self.booted_at

    async def start(self) -> FakeVehicle:
        loop = asyncio.get_running_loop()
        t, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self), local_addr=("127.0.0.1", 0)
        )
        self._transport = t
        return self

    @property
    def port(self) -> int:
        assert self._transport is not None
        return int(self._transport.get_extra_info("sockname")[1])

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()

    def send_raw(self, data: bytes) -> None:
        assert self._transport is not None
        self._transport.sendto(data, self.gcs_address)

    def send(self, msg: Any) -> None:
        self.send_raw(msg.pack(self.mav))

    def heartbeat(self) -> None:
        self.send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, self.autopilot, self.base_mode, self.custom_mode,
                mavlink.MAV_STATE_STANDBY, 3,
            )
        )  # fmt: skip

    def global_position(self, lat_deg: float, lon_deg: float, alt_m: float, time_boot_ms: int = 0) -> None:
        """GLOBAL_POSITION_INT stamped ``time_boot_ms`` (0: unstamped, as the fakes always were)."""
        self.send(
            mavlink.MAVLink_global_position_int_message(
                time_boot_ms, int(lat_deg * 1e7), int(lon_deg * 1e7), int(alt_m * 1000), 0, 100, -200, 0, 9000
            )
        )

    def timesync(self, tc1_ns: int, ts1_ns: int, target_system: int = 0, target_component: int = 0) -> None:
        """TIMESYNC with the v2 target fields (pymavlink's bundled dialect has only tc1, ts1)."""
        payload = struct.pack("<qqBB", tc1_ns, ts1_ns, target_system, target_component)
        seq = self.mav.seq
        self.mav.seq = (seq + 1) % 256
        crc_extra = mavlink.MAVLink_timesync_message.crc_extra
        self.send_raw(frame_v2(mavlink.MAVLINK_MSG_ID_TIMESYNC, crc_extra, payload, seq, self.system_id, 1))

    def _on_datagram(self, data: bytes) -> None:
        for msg in self.rx.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                continue
            self.received.append(msg)
            if msg.get_type() == "TIMESYNC" and msg.tc1 == 0 and self.answer_timesync:
                tc1 = round(self.boot_s() * 1e9)
                self.timesync(tc1, msg.ts1, msg.get_srcSystem(), msg.get_srcComponent())
            if msg.get_type() == "COMMAND_LONG" and msg.target_system == self.system_id:
                self.commands.append(msg)
                result = self.ack_policy(msg)
                if result is not None:
                    self.send(
                        mavlink.MAVLink_command_ack_message(
                            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                        )
                    )

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.received if m.get_type() == name]


async def until(predicate: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    """Wait (real time) for a condition; the tests assert the result."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not predicate():
        if loop.time() > end:
            return False
        await asyncio.sleep(0.01)
    return True
