"""The network object: owns the transports, routes decoded MAVLink to per-vehicle state.

Incoming packets are decoded per byte source, then routed by (system id, message
id) through ``_HANDLERS``; a message type without a handler is ignored. The
network also sends the ground station's 1 Hz heartbeat, numbers and signs
outgoing packets (per destination: each peer of a listening link, or the one far
end of any other link, has its own sequence numbers and signing link id, see
:meth:`Network.link_of`), matches COMMAND_ACKs to outstanding commands (futures with
timeout and retries), and flags two kinds of trouble: two sources claiming one
system id, and a vehicle whose heartbeat names another autopilot than expected.

Time: it asks every vehicle heard for TIMESYNC (10 Hz for the first answers,
then ``timesync_hz``), answers the vehicles' own TIMESYNC requests, and dates
each GLOBAL_POSITION_INT by the vehicle's ``time_boot_ms`` through that
vehicle's :class:`~swarmctl.link.timesync.TimesyncEstimator`; samples not newer
than the last one kept (duplicates, reordering) are dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from swarmctl.link.clock import Clock, WallClock
from swarmctl.link.codec import Decoder, Encoder, Link, MavMessage, mavlink, timesync_fields
from swarmctl.link.transport import Peer, Transport, open_transport
from swarmctl.link.vehicle import GlobalPosition, SensedRanges, VehicleState
from swarmctl.urls import Endpoint, parse_url

__all__ = ["CommandResult", "Network", "Tap"]

log = logging.getLogger(__name__)

# A tap sees every packet: ("in" | "out", raw MAVLink bytes, wall time in s since epoch).
Tap = Callable[[str, bytes, float], None]

_GCS_TYPE = mavlink.MAV_TYPE_GCS
_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
_DUPLICATE_WINDOW_S = 3.0
_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
# type_mask bits are "ignore" flags: keep only vx, vy, vz (ignore position, accel, yaw, yaw rate).
VELOCITY_TYPE_MASK = 0x0DC7
# TIMESYNC requests: this often until a vehicle has answered a few (or ignored many), so an
# estimate exists within a second of connecting; then every 1 / timesync_hz.
_TIMESYNC_FAST_PERIOD_S = 0.1
_TIMESYNC_FAST_ANSWERS = 8
_TIMESYNC_FAST_REQUESTS = 30


@dataclass(frozen=True)
class CommandResult:
    """Outcome of one COMMAND_LONG: ``result`` is a MAV_RESULT, or None if never acknowledged."""

    system_id: int
    command: int
    result: int | None
    attempts: int

    @property
    def accepted(self) -> bool:
        return bool(self.result == mavlink.MAV_RESULT_ACCEPTED)

    @property
    def in_progress(self) -> bool:
        """The vehicle said IN_PROGRESS and no final COMMAND_ACK came within the in-progress wait."""
        return bool(self.result == _RESULT_IN_PROGRESS)

    def describe(self) -> str:
        if self.result is None:
            return f"no COMMAND_ACK after {self.attempts} attempt(s)"
        if self.result == _RESULT_IN_PROGRESS:
            return f"IN_PROGRESS, no final COMMAND_ACK (after {self.attempts} attempt(s))"
        enum = mavlink.enums["MAV_RESULT"].get(self.result)
        return enum.name if enum is not None else f"MAV_RESULT {self.result}"


def _handle_heartbeat(net: Network, v: VehicleState, msg: MavMessage, src: tuple[str, Peer]) -> None:
    if msg.type == _GCS_TYPE or msg.autopilot == _AUTOPILOT_INVALID:
        return  # another ground station or a non-autopilot component
    now = net.clock.now()
    if (
        v.transport is not None
        and (v.transport.endpoint.key, v.peer) != src
        and v.heartbeat_age_s(now) < _DUPLICATE_WINDOW_S
    ):
        if src not in v.duplicate_sources:
            v.duplicate_sources.add(src)
            net.report(f"vehicle {v.system_id}: duplicate system id (also heard from {src})")
        return
    v.component_id = msg.get_srcComponent()
    v.autopilot = msg.autopilot
    v.vehicle_type = msg.type
    v.base_mode = msg.base_mode
    v.custom_mode = msg.custom_mode
    v.system_status = msg.system_status
    if v.first_heartbeat is None:
        v.first_heartbeat = now
    v.last_heartbeat = now
    expected = net.expected_autopilot.get(v.system_id)
    if expected is not None and msg.autopilot != expected and not v.autopilot_mismatch:
        v.autopilot_mismatch = True
        net.report(
            f"vehicle {v.system_id}: heartbeat autopilot {msg.autopilot} "
            f"is not the expected {expected}"
        )


def _handle_global_position(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    now = net.clock.now()
    boot_ms = int(msg.time_boot_ms)
    vehicle_time_s: float | None = None
    sample_time = now
    if boot_ms != 0:  # 0: a sender that does not stamp its samples; date them by arrival
        unwrapped = v.boot_time.unwrap(boot_ms)
        if unwrapped is None:
            v.positions_dropped += 1  # not newer than the sample we hold: reordered or repeated
            return
        vehicle_time_s, rebooted = unwrapped
        if rebooted:
            log.info("vehicle %d: time_boot_ms went back: rebooted, its clock offset is reset", v.system_id)
            v.timesync.reset()
        v.timesync.add_arrival(vehicle_time_s, now)
        sample_time = min(v.timesync.to_controller_time(vehicle_time_s), now)
    hdg = None if msg.hdg == 65535 else msg.hdg / 100.0
    v.global_position = GlobalPosition(
        lat_deg=msg.lat * 1e-7,
        lon_deg=msg.lon * 1e-7,
        alt_amsl_m=msg.alt * 1e-3,
        relative_alt_m=msg.relative_alt * 1e-3,
        velocity_ned_m_s=(msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
        heading_deg=hdg,
        time=now,
        time_boot_ms=boot_ms or None,
        vehicle_time_s=vehicle_time_s,
        sample_time=sample_time,
    )


def _handle_timesync(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    tc1, ts1, target_system, target_component = timesync_fields(msg)
    if tc1 == 0:
        # A request from the vehicle: answer as PX4 answers one (mavlink_timesync.cpp): tc1 =
        # our clock in ns, ts1 echoed, addressed to the requester (timesync protocol v2).
        if target_system in (0, net.system_id):
            net._answer_timesync(v, ts1, msg.get_srcComponent())
        return
    # An answer: v2 answers are addressed to the requester; ArduPilot's (v1) are broadcast.
    # ts1 must be one of ours for this vehicle (the estimator checks), so a broadcast answer
    # to another ground station's request is ignored.
    if target_system in (0, net.system_id) and target_component in (0, net.component_id):
        v.timesync.add_timesync(tc1, ts1, net.clock.now())


def _handle_local_position(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    v.local_position_ned_m = (msg.x, msg.y, msg.z)
    v.local_velocity_ned_m_s = (msg.vx, msg.vy, msg.vz)
    v.local_time = net.clock.now()


def _handle_extended_sys_state(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    v.landed_state = msg.landed_state


def _handle_sys_status(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    v.sensors_present = msg.onboard_control_sensors_present
    v.sensors_health = msg.onboard_control_sensors_health


def _handle_gps_raw(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    # h_acc is a MAVLink 2 extension (mm); 0 when absent or not known.
    h_acc_mm = getattr(msg, "h_acc", 0) or 0
    v.gps_h_acc_m = h_acc_mm * 1e-3 if h_acc_mm > 0 else None


def _handle_home(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    v.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)


def _handle_origin(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    v.ekf_origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)


def _handle_attitude(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    v.yaw_rad = msg.yaw


def _handle_statustext(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
    v.status_texts = [*v.status_texts[-19:], text]
    log.info("vehicle %d: %s", v.system_id, text)


def _handle_obstacle_distance(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    import numpy as np

    distances_cm = np.asarray(msg.distances, dtype=np.float64)
    n = distances_cm.size
    step_deg = float(msg.increment_f) if msg.increment_f > 0.0 else float(msg.increment)
    if step_deg <= 0.0:
        return
    bearing_deg = float(msg.angle_offset) + step_deg * np.arange(n)
    # Body-frame scans turn with the vehicle; world-frame (LOCAL_NED) scans do not.
    if msg.frame in (mavlink.MAV_FRAME_BODY_FRD, 0):
        yaw = v.yaw_rad
        if yaw is None and v.global_position is not None and v.global_position.heading_deg is not None:
            yaw = math.radians(v.global_position.heading_deg)
        if yaw is None:
            return  # cannot place the scan without a heading
        bearing = np.radians(bearing_deg) + yaw
    else:
        bearing = np.radians(bearing_deg)
    # UINT16_MAX = no sensor there; max_distance + 1 = nothing seen; below min = unknown.
    valid = (distances_cm < 65535) & (distances_cm <= msg.max_distance) & (
        distances_cm >= msg.min_distance
    )
    v.sensed = SensedRanges(bearing[valid], distances_cm[valid] * 0.01, net.clock.now())


def _handle_command_ack(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    net._on_ack(v.system_id, msg.command, msg.result)


def _handle_param_value(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    # Parameter reads (swarmctl.link.params.read_params) listen while they wait.
    for listener in list(net.param_listeners):
        listener(v.system_id, msg)


_Handler = Callable[["Network", VehicleState, MavMessage, tuple[str, Peer]], None]

_HANDLERS: dict[int, _Handler] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: _handle_heartbeat,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _handle_global_position,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _handle_local_position,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _handle_extended_sys_state,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: _handle_sys_status,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: _handle_gps_raw,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: _handle_home,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _handle_origin,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: _handle_attitude,
    mavlink.MAVLINK_MSG_ID_STATUSTEXT: _handle_statustext,
    mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: _handle_obstacle_distance,
    mavlink.MAVLINK_MSG_ID_COMMAND_ACK: _handle_command_ack,
    mavlink.MAVLINK_MSG_ID_PARAM_VALUE: _handle_param_value,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: _handle_timesync,
}


def _ignore(net: Network, v: VehicleState, msg: MavMessage, src: tuple[str, Peer]) -> None:
    return None


class _Pending:
    def __init__(self) -> None:
        self.future: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        # Controller time of the first MAV_RESULT_IN_PROGRESS, None until one arrives.
        self.in_progress_since: float | None = None


class Network:
    """All MAVLink links of one flight. Use ``async with Network(...) as net:``."""

    def __init__(
        self,
        *,
        clock: Clock | None = None,
        system_id: int = 255,
        component_id: int = 190,
        signing_key: bytes | None = None,
        heartbeat_hz: float = 1.0,
        timesync_hz: float = 1.0,
    ) -> None:
        self.clock: Clock = clock or WallClock()
        self.system_id = system_id
        self.component_id = component_id
        # TIMESYNC requests per vehicle and second once it has answered a few; 0: none sent.
        self._timesync_period_s = 1.0 / timesync_hz if timesync_hz > 0.0 else None
        self._encoder = Encoder(system_id, component_id, signing_key)
        self._signing_key = signing_key
        self._heartbeat_period_s = 1.0 / heartbeat_hz
        self.transports: dict[str, Transport] = {}
        self._peers: dict[str, set[tuple[str, int]]] = {}
        self._decoders: dict[tuple[str, Peer], Decoder] = {}
        self.vehicles: dict[int, VehicleState] = {}
        self.expected_autopilot: dict[int, int] = {}
        self.problems: list[str] = []
        self.taps: list[Tap] = []
        # Called with (system id, PARAM_VALUE) for every PARAM_VALUE heard.
        self.param_listeners: list[Callable[[int, MavMessage], None]] = []
        self.bad_packets = 0
        self.unexpected_acks = 0
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._command_locks: dict[tuple[int, int], asyncio.Lock] = {}
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._timesync_task: asyncio.Task[None] | None = None
        self._boot = self.clock.now()

    # ------------------------------------------------------------ lifetime

    async def __aenter__(self) -> Network:
        self._heartbeat_task = asyncio.create_task(self._heartbeat_loop(), name="gcs-heartbeat")
        if self._timesync_period_s is not None:
            self._timesync_task = asyncio.create_task(self._timesync_loop(), name="gcs-timesync")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def close(self) -> None:
        for task in (self._heartbeat_task, self._timesync_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self._heartbeat_task = self._timesync_task = None
        for p in self._pending.values():
            if not p.future.done():
                p.future.cancel()
        for t in self.transports.values():
            t.close()
        self.transports.clear()

    async def open(self, url: str | Endpoint) -> Transport:
        """Open (or reuse: vehicles sharing a URL share the transport) the link ``url`` names."""
        endpoint = url if isinstance(url, Endpoint) else parse_url(url)
        existing = self.transports.get(endpoint.key)
        if existing is not None:
            return existing
        transport = await open_transport(endpoint, self._on_bytes)
        self.transports[endpoint.key] = transport
        self._peers[endpoint.key] = set()
        if endpoint.scheme not in ("udpin", "tcpin"):
            # Let the far side learn our address now rather than after a second.
            self._send_heartbeat_on(transport)
        return transport

    def expect(self, system_id: int, autopilot: int | None = None) -> VehicleState:
        """Declare a vehicle the mission flies; ``autopilot`` is the MAV_AUTOPILOT it must report."""
        if autopilot is not None:
            self.expected_autopilot[system_id] = autopilot
        return self.vehicle(system_id)

    def vehicle(self, system_id: int) -> VehicleState:
        v = self.vehicles.get(system_id)
        if v is None:
            v = self.vehicles[system_id] = VehicleState(system_id)
        return v

    def report(self, problem: str) -> None:
        log.warning("%s", problem)
        self.problems.append(problem)

    # ------------------------------------------------------------ receiving

    def _on_bytes(self, data: bytes, peer: Peer, transport: Transport) -> None:
        key = transport.endpoint.key
        if peer is not None:
            self._peers[key].add(peer)
        dkey = (key, peer)
        decoder = self._decoders.get(dkey)
        if decoder is None:
            decoder = self._decoders[dkey] = Decoder(self._signing_key)
        before = decoder.bad
        msgs = decoder.feed_datagram(data) if transport.is_datagram else decoder.feed(data)
        self.bad_packets += decoder.bad - before
        for msg in msgs:
            self._route(msg, transport, peer)

    def _route(self, msg: MavMessage, transport: Transport, peer: Peer) -> None:
        sysid = msg.get_srcSystem()
        if sysid == self.system_id or sysid == 0:
            return
        if self.taps:
            raw = bytes(msg.get_msgbuf())
            for tap in self.taps:
                tap("in", raw, time.time())
        v = self.vehicles.get(sysid)
        if v is None:
            v = self.vehicle(sysid)
        now = self.clock.now()
        v.stats.on_packet(msg.get_srcComponent(), msg.get_seq(), now)
        src = (transport.endpoint.key, peer)
        if v.transport is None or (
            v.heartbeat_age_s(now) >= _DUPLICATE_WINDOW_S and msg.get_msgId() == 0
        ):
            v.transport, v.peer = transport, peer
        elif (v.transport.endpoint.key, v.peer) != src and msg.get_msgId() != 0:
            return  # telemetry from a second claimant of this id: do not mix it in
        if v.last_heartbeat is not None:  # heard from, once it has said what it is
            v.last_heard = now
        try:
            _HANDLERS.get(msg.get_msgId(), _ignore)(self, v, msg, src)
        except Exception:  # a malformed field must not stop the link
            log.exception("vehicle %d: cannot handle %s", sysid, msg.get_type())

    # ------------------------------------------------------------ sending

    def _emit(self, transport: Transport, peer: Peer, data: bytes) -> None:
        transport.send(data, peer)
        if self.taps:
            for tap in self.taps:
                tap("out", data, time.time())

    def link_of(self, transport: Transport, peer: Peer) -> Link:
        """The outgoing stream to one destination: its sequence numbers and signing link id.

        A destination is what one receiver sees: a peer of a listening link (udpin,
        tcpin), or the far end of any other link (udpout, tcp, serial: ``peer`` is
        ignored there, as the transport ignores it). Vehicles behind one destination
        (a shared port, a radio, a router) share its stream; a vehicle on a port of its
        own sees only its own frames, numbered without gaps.
        """
        return self._encoder.link((transport.endpoint.key, peer if transport.addresses_peers else None))

    def send(self, system_id: int, msg: MavMessage) -> bool:
        """Send to the link a vehicle was heard on; False if it has not been heard yet."""
        v = self.vehicles.get(system_id)
        if v is None or v.transport is None:
            return False
        self._emit(v.transport, v.peer, self._encoder.pack(msg, self.link_of(v.transport, v.peer)))
        return True

    def _send_heartbeat_on(self, transport: Transport) -> None:
        msg = mavlink.MAVLink_heartbeat_message(
            _GCS_TYPE, _AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        if transport.addresses_peers:
            # One frame per peer, numbered on that peer's stream.
            for peer in list(self._peers.get(transport.endpoint.key, ())):
                self._emit(transport, peer, self._encoder.pack(msg, self.link_of(transport, peer)))
        else:
            self._emit(transport, None, self._encoder.pack(msg, self.link_of(transport, None)))

    async def _heartbeat_loop(self) -> None:
        deadline = self.clock.now()
        while True:
            for t in list(self.transports.values()):
                self._send_heartbeat_on(t)
            deadline += self._heartbeat_period_s
            await self.clock.sleep_until(deadline)

    def time_boot_ms(self) -> int:
        return int((self.clock.now() - self._boot) * 1000) & 0xFFFFFFFF

    # ------------------------------------------------------------ time

    async def _timesync_loop(self) -> None:
        period_s = self._timesync_period_s
        assert period_s is not None
        tick_s = min(_TIMESYNC_FAST_PERIOD_S, period_s)
        deadline = self.clock.now()
        while True:
            now = self.clock.now()
            for v in list(self.vehicles.values()):
                # Vehicles only (heard a heartbeat from an autopilot), on the link they are heard on.
                if v.transport is None or v.last_heartbeat is None:
                    continue
                ts = v.timesync
                fast = ts.samples < _TIMESYNC_FAST_ANSWERS and ts.requests < _TIMESYNC_FAST_REQUESTS
                wait_s = _TIMESYNC_FAST_PERIOD_S if fast else period_s
                if ts.last_request_s is None or now - ts.last_request_s >= 0.999 * wait_s:
                    self.send_timesync_request(v.system_id)
            deadline = max(deadline + tick_s, now)
            await self.clock.sleep_until(deadline)

    def send_timesync_request(self, system_id: int) -> bool:
        """TIMESYNC request (tc1 = 0, ts1 = our clock in ns) addressed to one vehicle."""
        v = self.vehicles.get(system_id)
        if v is None or v.transport is None:
            return False
        ts1 = v.timesync.request(self.clock.now())
        link = self.link_of(v.transport, v.peer)
        self._emit(v.transport, v.peer, self._encoder.timesync(0, ts1, system_id, v.component_id, link))
        return True

    def _answer_timesync(self, v: VehicleState, ts1: int, component_id: int) -> None:
        if v.transport is None:
            return
        tc1 = max(1, round(self.clock.now() * 1e9))  # tc1 = 0 would read as a request
        link = self.link_of(v.transport, v.peer)
        self._emit(v.transport, v.peer, self._encoder.timesync(tc1, ts1, v.system_id, component_id, link))

    def send_velocity_ned(self, system_id: int, velocity_ned_m_s: Iterable[float]) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED, velocity only (type_mask 0x0DC7), frame LOCAL_NED."""
        return self.send_velocities_ned([system_id], [tuple(velocity_ned_m_s)])[0]

    def send_velocities_ned(
        self, system_ids: Sequence[int], velocities_ned_m_s: Sequence[Sequence[float]]
    ) -> list[bool]:
        """The control loop's batch form of :meth:`send_velocity_ned`: one tick, many vehicles.

        One time_boot_ms per batch, and the codec's direct setpoint framing: at 250
        vehicles x 20 Hz, pymavlink's generic pack was most of a tick.
        """
        boot_ms = self.time_boot_ms()
        out = []
        frame = self._encoder.velocity_setpoint
        link_of = self.link_of
        for sid, (vn, ve, vd) in zip(system_ids, velocities_ned_m_s, strict=True):
            v = self.vehicles.get(sid)
            if v is None or v.transport is None:
                out.append(False)
                continue
            data = frame(
                boot_ms, sid, v.component_id, (float(vn), float(ve), float(vd)), VELOCITY_TYPE_MASK,
                link=link_of(v.transport, v.peer),
            )  # fmt: skip
            self._emit(v.transport, v.peer, data)
            out.append(True)
        return out

    # ------------------------------------------------------------ commands

    def _on_ack(self, system_id: int, command: int, result: int) -> None:
        pending = self._pending.get((system_id, command))
        if pending is None or pending.future.done():
            self.unexpected_acks += 1
            log.info("vehicle %d: unexpected COMMAND_ACK for command %d", system_id, command)
            return
        if result == _RESULT_IN_PROGRESS:
            if pending.in_progress_since is None:
                pending.in_progress_since = self.clock.now()
            return
        pending.future.set_result(result)

    async def command_long(
        self,
        system_id: int,
        command: int,
        params: Iterable[float] = (),
        *,
        timeout_s: float = 1.0,
        retries: int = 3,
        in_progress_timeout_s: float | None = None,
        confirmation: int = 0,
    ) -> CommandResult:
        """Send COMMAND_LONG and wait for its COMMAND_ACK; resend (confirmation + 1) on silence.

        ``MAV_RESULT_IN_PROGRESS`` means the vehicle has the command and is working on
        it: from then on nothing is resent, and the wait for the final ACK extends to
        ``in_progress_timeout_s`` (controller time, counted from the first IN_PROGRESS;
        default 3 x ``timeout_s``). If no final ACK comes by then, the result is
        IN_PROGRESS (:attr:`CommandResult.in_progress`), for telemetry to decide.

        ``confirmation`` is the first copy's confirmation field: a caller that resends
        by itself (one copy per call, ``retries=0``) passes how many copies it sent before.

        Commands of the same number to the same vehicle run one at a time, because an
        ack names only the command, not which request it answers.
        """
        p = [float(x) for x in params]
        p += [0.0] * (7 - len(p))
        in_progress_wait_s = 3.0 * timeout_s if in_progress_timeout_s is None else in_progress_timeout_s
        key = (system_id, command)
        lock = self._command_locks.setdefault(key, asyncio.Lock())
        async with lock:
            attempts = 0
            pending = _Pending()
            self._pending[key] = pending
            try:
                for copy in range(retries + 1):
                    attempts += 1
                    v = self.vehicles.get(system_id)
                    msg = mavlink.MAVLink_command_long_message(
                        system_id, v.component_id if v else 1, command, (confirmation + copy) % 256, *p
                    )
                    self.send(system_id, msg)
                    result = await self._ack_within(pending, timeout_s)
                    if result is not None:
                        return CommandResult(system_id, command, result, attempts)
                    if pending.in_progress_since is not None:
                        break  # the vehicle has it: wait for the final ACK, do not resend
                if pending.in_progress_since is None:
                    return CommandResult(system_id, command, None, attempts)
                remaining_s = pending.in_progress_since + in_progress_wait_s - self.clock.now()
                result = await self._ack_within(pending, remaining_s)
                if result is None:
                    result = _RESULT_IN_PROGRESS
                return CommandResult(system_id, command, result, attempts)
            finally:
                del self._pending[key]

    async def _ack_within(self, pending: _Pending, timeout_s: float) -> int | None:
        """The final MAV_RESULT of ``pending`` if it arrives within ``timeout_s`` (controller time)."""
        if timeout_s <= 0.0 and not pending.future.done():
            return None
        try:
            async with asyncio.timeout(self.clock.wall_s(max(0.0, timeout_s))):
                return await asyncio.shield(pending.future)
        except TimeoutError:
            return None

    async def request_message_intervals(
        self, system_id: int, rates_hz: Mapping[int, float], *, timeout_s: float = 1.0
    ) -> list[CommandResult]:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each message id (rate <= 0 stops the stream)."""
        out = []
        for msg_id, hz in rates_hz.items():
            interval_us = -1.0 if hz <= 0.0 else 1e6 / hz
            out.append(
                await self.command_long(
                    system_id,
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                    (msg_id, interval_us),
                    timeout_s=timeout_s,
                )
            )
        return out

    async def request_message(self, system_id: int, msg_id: int) -> CommandResult:
        """MAV_CMD_REQUEST_MESSAGE: ask once for a message (HOME_POSITION, AUTOPILOT_VERSION)."""
        return await self.command_long(system_id, mavlink.MAV_CMD_REQUEST_MESSAGE, (msg_id,))

    async def wait_for(
        self, predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.05
    ) -> bool:
        """Poll ``predicate`` until true or ``timeout_s`` (controller time) passes."""
        deadline = self.clock.now() + timeout_s
        while not predicate():
            if self.clock.now() >= deadline:
                return False
            await self.clock.sleep(poll_s)
        return True

