"""The phases: what the supervisor runs for a vehicle in each state, each confirmed by telemetry.

connect, preflight, arm (ArduPilot: GUIDED first), take off, enter (stream
setpoints, then OFFBOARD / GUIDED), and the stop commands (land, hold, return).
Each is a coroutine that returns ``(attempts, detail)`` or raises
:class:`PhaseError`; none changes a vehicle's state: the supervisor turns the
outcome into a PHASE_OK / PHASE_FAILED event for the vehicle's state machine.
Commands are decided from telemetry as well as the ACK (:mod:`.confirm`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Awaitable, Callable
from typing import Any

from swarmctl.control import FlockVehicle
from swarmctl.flight.confirm import (
    CommandFailedError,
    Confirmation,
    arm_confirmation,
    confirmed_command,
    disarm_confirmation,
    mode_confirmation,
    takeoff_confirmation,
)
from swarmctl.flight.report import PhaseResult
from swarmctl.link.autopilots import AutopilotProfile, GenericMode
from swarmctl.link.clock import Clock
from swarmctl.link.codec import mavlink
from swarmctl.link.network import Network
from swarmctl.mission import Mission, PhaseLimit
from swarmctl.vehicle_fsm import StopAction

__all__ = ["PhaseError", "Phases", "generic_mode"]

log = logging.getLogger(__name__)

# Messages the controller needs, and at what rate (Hz); GLOBAL_POSITION_INT follows the control rate.
# LOCAL_POSITION_NED only relates each EKF origin to the shared frame: a low rate does.
# ATTITUDE is stopped: GLOBAL_POSITION_INT.hdg places body-frame OBSTACLE_DISTANCE scans, and at
# 250 vehicles every stream costs ~10 us per message in pymavlink's decoder.
_STREAMS_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 2.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,  # h_acc: the GNSS error the separation check allows for
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.0,  # 0 = stop the stream (autopilots send it by default)
}
# Sensors that must be healthy when present: gyro, accel, GPS.
_REQUIRED_SENSORS = 0x1 | 0x2 | 0x20
_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
_HOME_REQUEST_PERIOD_S = 2.0  # as MAVSDK does


class PhaseError(Exception):
    def __init__(self, result: PhaseResult) -> None:
        self.result = result
        super().__init__(f"{result.phase}: {result.detail}")


def generic_mode(action: StopAction) -> GenericMode:
    mode: GenericMode = "return" if action == "rtl" else action
    return mode


Spawn = Callable[[str, Awaitable[Any]], object]


class Phases:
    """The phase bodies of one flight (mission, network, clock; ``spawn`` for side requests)."""

    def __init__(
        self, mission: Mission, network: Network, clock: Clock, period_s: float, spawn: Spawn
    ) -> None:
        self.mission = mission
        self.network = network
        self.clock = clock
        self.period_s = period_s
        self.spawn = spawn

    # ------------------------------------------------------------ preparation

    async def connect(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        s = fv.state
        if not await self.network.wait_for(lambda: s.last_heartbeat is not None, limit.timeout_s):
            raise _fail("connect", f"no heartbeat within {limit.timeout_s:g} s")
        if s.autopilot_mismatch:
            raise _fail(
                "connect",
                f"heartbeat autopilot {s.autopilot} is not {fv.profile.name} ({fv.profile.mav_autopilot})",
            )
        if s.duplicate_sources:
            raise _fail("connect", "system id claimed by two sources")
        return 1, fv.profile.mode_name(s.custom_mode)

    async def preflight(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        sid = fv.state.system_id
        rates = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.mission.control_rate_hz}
        rates.update(_STREAMS_HZ)
        if self.mission.flocking.sensed_obstacles:
            rates[mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE] = 5.0
        results = await self.network.request_message_intervals(sid, rates, timeout_s=0.5)
        refused = [r for r in results if not r.accepted]
        s = fv.state
        deadline = self.clock.now() + limit.timeout_s
        next_home = self.clock.now()
        while True:
            now = self.clock.now()
            if s.home is None and now >= next_home:
                self.spawn(
                    f"home-request-{fv.spec.id}",
                    self.network.request_message(sid, mavlink.MAVLINK_MSG_ID_HOME_POSITION),
                )
                next_home = now + _HOME_REQUEST_PERIOD_S
            unhealthy = s.sensors_present & _REQUIRED_SENSORS & ~s.sensors_health
            if s.global_position is not None and s.home is not None and not unhealthy:
                break
            if now >= deadline:
                missing = [
                    name
                    for name, bad in (
                        ("position", s.global_position is None),
                        ("home", s.home is None),
                        (f"healthy sensors (bits {unhealthy:#x})", bool(unhealthy)),
                    )
                    if bad
                ]
                raise _fail("preflight", f"no {', '.join(missing)} within {limit.timeout_s:g} s")
            await self.clock.sleep(0.05)
        details = [f"{len(refused)} stream request(s) refused"] if refused else []
        details += await self._autopilot_failsafes(fv)
        return 1, "; ".join(details)

    async def _autopilot_failsafes(self, fv: FlockVehicle) -> list[str]:
        """The autopilot's own ground-station-loss failsafes meet the mission's requirement."""
        from swarmctl.flight.autopilot_failsafes import check_autopilot_failsafes

        fs = self.mission.failsafe
        problems, _values = await check_autopilot_failsafes(
            self.network, fv.state.system_id, fv.profile.name, fs
        )
        if not problems:
            return []
        if fs.require_autopilot_failsafes:
            raise _fail("preflight", "; ".join(problems))
        for p in problems:
            self.network.report(f"{fv.spec.id}: WARNING: {p} (failsafe.require_autopilot_failsafes is off)")
        return [f"WARNING: {p}" for p in problems]

    async def flock_mode(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        """OFFBOARD / GUIDED (ArduPilot enters GUIDED before arming)."""
        return await self.set_mode(fv, "flock", limit, "mode")

    async def arm(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        return await self._command(
            fv, "arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), arm_confirmation(fv.state), limit
        )

    async def takeoff(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        s = fv.state
        if s.home is None:
            raise _fail("takeoff", "no home position")
        home_amsl = s.home[2]
        target_amsl = self.mission.origin.alt_m + fv.altitude_m
        rel = target_amsl - home_amsl
        tolerance = max(0.5, 0.1 * rel)
        param7 = fv.profile.takeoff_param7(rel, home_amsl)
        nan = math.nan
        params = (0.0, 0.0, 0.0, nan, nan, nan, param7)
        try:
            return await self._command(
                fv, "takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, params,
                takeoff_confirmation(s, target_amsl, tolerance), limit,
            )  # fmt: skip
        except PhaseError as err:
            gp = s.global_position
            on_ground = s.landed_state == _ON_GROUND or (gp is not None and gp.alt_amsl_m < home_amsl + 0.5)
            if s.armed or not on_ground:
                raise
            # Disarmed on the ground before lifting off (COM_DISARM_PRFLT / DISARM_DELAY, 10 s:
            # on a lossy link the armed bit arrives late): arm once more, then take off.
            first = err.result.detail
        n, _ = await self.arm(fv, self.mission.phases.arm)
        attempts, detail = await self._command(
            fv, "takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, params,
            takeoff_confirmation(s, target_amsl, tolerance), limit,
        )  # fmt: skip
        note = f"disarmed on the ground ({first}); armed again in {n} attempt(s)"
        return attempts + 1, "; ".join(x for x in (note, detail) if x)

    async def enter(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        """Setpoints stream (the vehicle is in a streaming state now); then OFFBOARD / GUIDED."""
        # A margin over the autopilot's minimum: the stream starts at the next tick.
        await self.clock.sleep(fv.profile.prestream_s * 1.2 + 2 * self.period_s)
        return await self.set_mode(fv, "flock", limit, "mode")

    # ------------------------------------------------------------ stop commands

    async def stop(self, fv: FlockVehicle, action: StopAction, *, short: bool = False) -> tuple[int, str]:
        """Land (and confirm on the ground, disarmed), hold or return; ``short``: one quick try."""
        limit = self.mission.phases.mode
        if short:
            limit = PhaseLimit(min(limit.timeout_s, 2.0), 0)
        mode = generic_mode(action)
        attempts, detail = await self.set_mode(fv, mode, limit, mode)
        if action != "land":
            return attempts, detail
        s = fv.state
        land = self.mission.phases.land
        if not await self.network.wait_for(
            lambda: s.landed_state == _ON_GROUND or not s.armed, land.timeout_s
        ):
            raise _fail("land", f"not on the ground after {land.timeout_s:g} s", attempts)
        if s.armed:
            # PX4 and ArduPilot disarm by themselves after landing; ask anyway, confirm it.
            await self._command(
                fv, "land", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,),
                disarm_confirmation(s), PhaseLimit(5.0, land.retries),
            )  # fmt: skip
        return attempts, detail

    # ------------------------------------------------------------ commands

    async def set_mode(
        self, fv: FlockVehicle, mode: GenericMode, limit: PhaseLimit, phase: str
    ) -> tuple[int, str]:
        p: AutopilotProfile = fv.profile
        s = fv.state
        return await self._command(
            fv, phase, mavlink.MAV_CMD_DO_SET_MODE, p.set_mode_params(mode, s.armed),
            mode_confirmation(s, p, mode), limit,
        )  # fmt: skip

    async def _command(
        self,
        fv: FlockVehicle,
        phase: str,
        command: int,
        params: tuple[float, ...],
        confirmation: Confirmation,
        limit: PhaseLimit,
    ) -> tuple[int, str]:
        try:
            return await confirmed_command(
                self.network, fv.state.system_id, command, params, confirmation,
                timeout_s=limit.timeout_s, retries=limit.retries,
            )  # fmt: skip
        except CommandFailedError as err:
            raise PhaseError(PhaseResult(phase, False, err.attempts, err.detail)) from None


def _fail(phase: str, detail: str, attempts: int = 1) -> PhaseError:
    return PhaseError(PhaseResult(phase, False, attempts, detail))
