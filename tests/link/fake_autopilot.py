"""A minimal scripted autopilot on loopback UDP for flight-phase tests (not the SITL).

Enough PX4/ArduPilot behaviour to walk the phases: heartbeats, GLOBAL_POSITION_INT,
HOME_POSITION on request, the failsafe parameters (PARAM_REQUEST_READ), arm, takeoff,
mode changes (with a deny-N-times knob), velocity setpoints in the flock mode, landing and
auto-disarm. Kinematics are ideal.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
from typing import Any, ClassVar

from pymavlink.dialects.v20 import common as mavlink

from tests.link.fake_vehicle import FakeVehicle

_M_PER_DEG_LAT = 111_320.0


class FakeAutopilot(FakeVehicle):
    def __init__(
        self,
        system_id: int,
        gcs_address: tuple[str, int],
        *,
        flavour: str = "px4",
        lat_deg: float = 47.397742,
        lon_deg: float = 8.545594,
        alt_m: float = 488.0,
        deny_mode_changes: int = 0,
        rate_hz: float = 50.0,
    ) -> None:
        autopilot = mavlink.MAV_AUTOPILOT_PX4 if flavour == "px4" else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        super().__init__(system_id, gcs_address, autopilot=autopilot, ack_policy=self._policy)
        self.flavour = flavour
        self._params_seen = 0
        self.home = (lat_deg, lon_deg, alt_m)
        self.north_m = 0.0
        self.east_m = 0.0
        self.up_m = 0.0
        self.velocity_ned = [0.0, 0.0, 0.0]
        self.takeoff_up_m: float | None = None
        self.deny_mode_changes = deny_mode_changes
        self.mode_requests: list[tuple[float, float, float]] = []
        self.silent = False
        self.rate_hz = rate_hz
        self._task: asyncio.Task[None] | None = None
        self.offboard_mode = 0x00060000 if flavour == "px4" else 4
        self.land_mode = (4 << 16) | (6 << 24) if flavour == "px4" else 9

    async def start(self) -> FakeAutopilot:
        await super().start()
        self._task = asyncio.create_task(self._run())
        return self

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        super().close()

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & 128)

    # A vehicle prepared for swarmctl: ground-station loss lands it (see docs/mission-format.md).
    PARAMS: ClassVar[dict[str, dict[str, tuple[float, int]]]] = {
        "px4": {"COM_OF_LOSS_T": (1.0, 9), "COM_OBL_RC_ACT": (4, 6), "NAV_DLL_ACT": (2, 6),
                "COM_DL_LOSS_T": (10, 6), "COM_FAIL_ACT_T": (5.0, 9), "COM_DLL_EXCEPT": (0, 6)},
        "ardupilot": {"FS_GCS_ENABLE": (5, 2), "FS_GCS_TIMEOUT": (2.0, 9), "GUID_TIMEOUT": (3.0, 9),
                      "SYSID_MYGCS": (255, 4)},
    }  # fmt: skip

    def _on_datagram(self, data: bytes) -> None:
        super()._on_datagram(data)
        if self.silent:
            return
        for msg in self.received[self._params_seen:]:
            if msg.get_type() == "PARAM_REQUEST_READ" and msg.target_system == self.system_id:
                self._answer_param(msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode())
        self._params_seen = len(self.received)

    def _answer_param(self, name: str) -> None:
        table = self.PARAMS[self.flavour]
        if name not in table:
            return  # as both autopilots do: an unknown name gets no answer
        value, ptype = table[name]
        if ptype != 9 and self.flavour == "px4":  # PX4: the integer's bytes in the float
            (wire,) = struct.unpack("<f", struct.pack("<i", int(value)))
        else:  # ArduPilot (and every REAL32): the value as a float
            wire = float(value)
        index = list(table).index(name)
        self.send(mavlink.MAVLink_param_value_message(name.encode(), wire, ptype, len(table), index))

    def _policy(self, msg: Any) -> int | None:
        if self.silent:
            return None
        c = msg.command
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 1.0:
                self.base_mode |= 128
            else:
                self.base_mode &= ~128
            return 0
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            self.mode_requests.append((msg.param1, msg.param2, msg.param3))
            if self.deny_mode_changes > 0:
                self.deny_mode_changes -= 1
                return int(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
            if self.flavour == "px4":
                self.custom_mode = (int(msg.param2) << 16) | (int(msg.param3) << 24)
            else:
                self.custom_mode = int(msg.param2)
            return 0
        if c == mavlink.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return int(mavlink.MAV_RESULT_DENIED)
            self.takeoff_up_m = msg.param7 - self.home[2] if self.flavour == "px4" else msg.param7
            return 0
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE and msg.param1 == 242:
            lat, lon, alt = self.home
            self.send(
                mavlink.MAVLink_home_position_message(
                    int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
                )
            )
            return 0
        return 0

    def _position(self) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self.home
        lat = lat0 + self.north_m / _M_PER_DEG_LAT
        lon = lon0 + self.east_m / (_M_PER_DEG_LAT * math.cos(math.radians(lat0)))
        return lat, lon, alt0 + self.up_m

    async def _run(self) -> None:
        dt = 1.0 / self.rate_hz
        k = 0
        with contextlib.suppress(asyncio.CancelledError):
            while True:
                self._step(dt)
                if not self.silent:
                    if k % max(1, int(self.rate_hz / 5)) == 0:
                        self.heartbeat()
                        landed = 1 if self.up_m <= 0.01 else 2
                        self.send(mavlink.MAVLink_extended_sys_state_message(0, landed))
                    lat, lon, alt = self._position()
                    vn, ve, vd = self.velocity_ned
                    self.send(
                        mavlink.MAVLink_global_position_int_message(
                            int(self.boot_s() * 1000), int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                            int(self.up_m * 1000), int(vn * 100), int(ve * 100), int(vd * 100), 65535,
                        )
                    )  # fmt: skip
                k += 1
                await asyncio.sleep(dt)

    def _step(self, dt: float) -> None:
        climbing = self.takeoff_up_m is not None and self.up_m < self.takeoff_up_m - 0.05
        if climbing and self.armed and self.custom_mode != self.land_mode:
            self.velocity_ned = [0.0, 0.0, -3.0]
        elif self.custom_mode == self.offboard_mode and self.armed:
            for m in reversed(self.received[-20:]):
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == self.system_id:
                    self.velocity_ned = [m.vx, m.vy, m.vz]
                    break
        elif self.custom_mode == self.land_mode:
            self.velocity_ned = [0.0, 0.0, 2.0]
        elif self.takeoff_up_m is not None and self.armed:
            self.velocity_ned = [0.0, 0.0, -3.0 if self.up_m < self.takeoff_up_m else 0.0]
        else:
            self.velocity_ned = [0.0, 0.0, 0.0]
        self.north_m += self.velocity_ned[0] * dt
        self.east_m += self.velocity_ned[1] * dt
        self.up_m = max(0.0, self.up_m - self.velocity_ned[2] * dt)
        if climbing and self.takeoff_up_m is not None:
            self.up_m = min(self.up_m, self.takeoff_up_m)
        if self.custom_mode == self.land_mode and self.up_m <= 0.0 and self.armed:
            self.base_mode &= ~128  # auto-disarm on touchdown
            self.takeoff_up_m = None
