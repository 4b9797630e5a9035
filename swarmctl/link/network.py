"""The network object: owns the transports, routes decoded MAVLink to per-vehicle state.

Incoming packets are decoded per byte source, then routed by (system id, message
id) through ``_HANDLERS``; a message type without a handler is ignored. Received
bytes reach the decoder through :attr:`Network.backlog` (swarmctl/link/backlog.py),
where they wait while the control loop's next tick is due. The
network also sends the ground station's heartbeat (``heartbeat_hz``, 10 by default; a
round over many links yields to the event loop every 16), numbers and signs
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

Trust (docs/mavlink.md, "Link trust"): a vehicle is bound to the address it was
first heard from; a packet for it from anywhere else is rejected and counted
(``VehicleState.rejected["source"]``), unless the link is signed and the packet's
signature is newer than any heard from the vehicle (then it moves there). Every
GLOBAL_POSITION_INT is judged by :class:`~swarmctl.link.trust.PositionCheck`
(rate, clock, speed, displacement) before it is used. Sources are remembered only
after a valid packet, at most ``peer_cap`` of them, and forgotten after
``peer_expiry_s`` of silence (a ``tcpin`` link holds at most ``peer_cap`` connections,
never evicting a vehicle's); heartbeats and TIMESYNC go only to vehicles (with a
mission: only to its vehicles, ``expect``), never to every address heard.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from swarmctl.link.backlog import ReceiveBacklog
from swarmctl.link.clock import Clock, WallClock
from swarmctl.link.codec import Decoder, Encoder, Link, MavMessage, mavlink, timesync_fields
from swarmctl.link.transport import Peer, TcpServerTransport, Transport, open_transport
from swarmctl.link.trust import PositionCheck, TrustLimits
from swarmctl.link.vehicle import MAX_REJECTED_SOURCES, GlobalPosition, SensedRanges, VehicleState
from swarmctl.urls import Endpoint, parse_url

__all__ = ["CommandResult", "Network", "Tap"]

log = logging.getLogger(__name__)

# A tap sees every packet: ("in" | "out", raw MAVLink bytes, wall time in s since epoch).
Tap = Callable[[str, bytes, float], None]

_GCS_TYPE = mavlink.MAV_TYPE_GCS
_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
# type_mask bits are "ignore" flags: keep only vx, vy, vz (ignore position, accel, yaw, yaw rate).
VELOCITY_TYPE_MASK = 0x0DC7
# TIMESYNC requests: this often until a vehicle has answered a few (or ignored many), so an
# estimate exists within a second of connecting; then every 1 / timesync_hz.
_TIMESYNC_FAST_PERIOD_S = 0.1
_TIMESYNC_FAST_ANSWERS = 8
_TIMESYNC_FAST_REQUESTS = 30
_HEARTBEAT_LINKS_PER_YIELD = 16  # links sent a HEARTBEAT between event-loop yields
# Trust: a rejection is reported once per vehicle and reason (Network.problems), then logged
# at most this often (controller seconds) with the count since.
_REJECTION_LOG_PERIOD_S = 10.0
_MAX_DUPLICATE_SOURCES = 16
_GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_WHAT = {
    "source": "packet from another address",
    "rate": "position above 5x its stream rate",
    "clock_back": "position stamped back in time",
    "clock_ahead": "position stamped ahead of its clock",
    "speed": "position with an impossible speed",
    "jump": "position inconsistent with its velocity",
}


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
    # (A heartbeat from another address than the vehicle's never gets here: Network._route.)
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


def _geodetic_ok(lat_e7: int, lon_e7: int) -> bool:
    """A latitude and longitude in degE7 that exist (int32 fields reach 214 degrees)."""
    return -900_000_000 <= lat_e7 <= 900_000_000 and -1_800_000_000 <= lon_e7 <= 1_800_000_000


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))


def _handle_global_position(net: Network, v: VehicleState, msg: MavMessage, src: tuple[str, Peer]) -> None:
    if not _geodetic_ok(msg.lat, msg.lon):
        net.invalid_values(v, msg)
        return
    now = net.clock.now()
    check = v.trust
    rate_hz = v.requested_rates_hz.get(_GLOBAL_POSITION_INT)
    if not check.rate_ok(now, rate_hz):
        net.reject(v, "rate", f"{v.stats.rate_hz:.0f} packets/s, requested {rate_hz or 0:g} Hz", src)
        return
    boot_ms = int(msg.time_boot_ms)
    vehicle_time_s: float | None = None
    step: tuple[float, bool] | None = None
    if boot_ms != 0:  # 0: a sender that does not stamp its samples; date them by arrival
        step = v.boot_time.peek(boot_ms)
        if step is None:
            v.positions_dropped += 1  # not newer than the sample we hold: reordered or repeated
            return
        vehicle_time_s = step[0]
    lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
    velocity = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
    rejection, new_clock = check.judge(
        now, vehicle_time_s, step is not None and step[1], lat, lon, alt, velocity, v.gps_h_acc_m, rate_hz
    )
    if rejection is not None:
        net.reject(v, rejection.reason, rejection.detail, src)
        return
    sample_time = now
    if step is not None and vehicle_time_s is not None:
        v.boot_time.commit(boot_ms, step)
        if step[1]:
            log.info("vehicle %d: time_boot_ms went back: rebooted, its clock offset is reset", v.system_id)
            v.timesync.reset()
        v.timesync.add_arrival(vehicle_time_s, now)
        sample_time = min(v.timesync.to_controller_time(vehicle_time_s), now)
    check.accept(now, vehicle_time_s, lat, lon, alt, velocity, new_clock)
    hdg = None if msg.hdg == 65535 else msg.hdg / 100.0
    v.global_position = GlobalPosition(
        lat_deg=lat,
        lon_deg=lon,
        alt_amsl_m=alt,
        relative_alt_m=msg.relative_alt * 1e-3,
        velocity_ned_m_s=velocity,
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
    if not _finite(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz):
        net.invalid_values(v, msg)
        return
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
    if not _geodetic_ok(msg.latitude, msg.longitude):
        net.invalid_values(v, msg)
        return
    v.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)


def _handle_origin(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    if not _geodetic_ok(msg.latitude, msg.longitude):
        net.invalid_values(v, msg)
        return
    v.ekf_origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)


def _handle_attitude(net: Network, v: VehicleState, msg: MavMessage, _: Any) -> None:
    if not math.isfinite(msg.yaw):
        net.invalid_values(v, msg)  # (it would turn every body-frame range scan into NaN)
        return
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
    if not _finite(step_deg, msg.angle_offset):
        net.invalid_values(v, msg)
        return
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


def _signing_timestamp(msg: MavMessage) -> int:
    """The signing timestamp of a signed MAVLink 2 frame (10 us units), 0 for an unsigned one."""
    buf = msg.get_msgbuf()
    if len(buf) < 25 or buf[0] != 0xFD or not buf[2] & 0x01:
        return 0
    return int.from_bytes(bytes(buf[-12:-6]), "little")


def _source_text(src: tuple[str, Peer]) -> str:
    """A source for messages: "HOST:PORT on LINK", or the link itself for a point-to-point one."""
    key, peer = src
    return key if peer is None else f"{peer[0]}:{peer[1]} on {key}"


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
        trust_limits: TrustLimits | None = None,
        peer_cap: int | None = None,
        peer_expiry_s: float = 30.0,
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
        # Sources that sent a valid packet, per link (peers of listening links), and when each
        # was last heard (least recently heard first): at most peer_cap, forgotten after
        # peer_expiry_s of silence unless a vehicle is bound to it.
        self._peers: dict[str, set[tuple[str, int]]] = {}
        self._heard: OrderedDict[tuple[str, Peer], float] = OrderedDict()
        self._decoders: dict[tuple[str, Peer], Decoder] = {}
        self._peer_cap = peer_cap
        self.peer_expiry_s = peer_expiry_s
        self.peers_dropped = 0  # sources forgotten: over the cap, or silent too long
        self.vehicles: dict[int, VehicleState] = {}
        # The mission's system ids (expect); once there is one, packets of other ids are only
        # counted here (system id -> packets), no state is kept for them.
        self.expected: set[int] = set()
        self.foreign_system_ids: dict[int, int] = {}
        self._trust_limits = trust_limits or TrustLimits()
        self._rejection_log: dict[tuple[int, str], tuple[float, int]] = {}
        self._rejections = 0
        self.expected_autopilot: dict[int, int] = {}
        self.problems: list[str] = []
        self.taps: list[Tap] = []
        # Called with (system id, PARAM_VALUE) for every PARAM_VALUE heard.
        self.param_listeners: list[Callable[[int, MavMessage], None]] = []
        self.bad_packets = 0
        self.unexpected_acks = 0
        # What arrives while a control tick is due waits here (the control loop holds the gate).
        self.backlog = ReceiveBacklog(self._on_bytes, report=self.report)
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
        self.backlog.clear()

    async def open(self, url: str | Endpoint) -> Transport:
        """Open (or reuse: vehicles sharing a URL share the transport) the link ``url`` names."""
        endpoint = url if isinstance(url, Endpoint) else parse_url(url)
        existing = self.transports.get(endpoint.key)
        if existing is not None:
            return existing
        transport = await open_transport(endpoint, self.backlog.receive)
        if isinstance(transport, TcpServerTransport):
            # Connections are sources too: at most the peer cap, a vehicle's never evicted.
            key = endpoint.key
            transport.capacity = lambda: self.peer_cap
            transport.keep = lambda peer: (key, peer) in self._bound_sources()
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
        self.expected.add(system_id)
        return self.vehicle(system_id)

    def vehicle(self, system_id: int) -> VehicleState:
        v = self.vehicles.get(system_id)
        if v is None:
            v = self.vehicles[system_id] = VehicleState(system_id, trust=PositionCheck(self._trust_limits))
        return v

    @property
    def trust_limits(self) -> TrustLimits:
        return self._trust_limits

    @trust_limits.setter
    def trust_limits(self, limits: TrustLimits) -> None:
        """The bounds of every vehicle's position checks (the flight sets them from its mission)."""
        self._trust_limits = limits
        for v in self.vehicles.values():
            v.trust.limits = limits

    @property
    def peer_cap(self) -> int:
        """Sources remembered at most: 2 per vehicle of the mission + 16 (at least 32)."""
        if self._peer_cap is not None:
            return self._peer_cap
        return max(32, 2 * len(self.expected) + 16)

    @property
    def rejected_total(self) -> int:
        """Packets and samples rejected by the trust checks, over every vehicle."""
        return sum(v.rejected_total for v in self.vehicles.values())

    def reject(self, v: VehicleState, reason: str, detail: str, src: tuple[str, Peer]) -> None:
        """Count a packet or sample of ``v`` not used (``reason``: swarmctl.link.trust.REASONS)
        and say so: the first of each reason goes to ``problems``, then one warning line
        per ``_REJECTION_LOG_PERIOD_S`` with the count since."""
        v.rejected[reason] = v.rejected.get(reason, 0) + 1
        self._rejections += 1
        where = _source_text(src)
        sources = v.rejected_sources
        if where in sources or len(sources) < MAX_REJECTED_SOURCES:
            sources[where] = sources.get(where, 0) + 1
        else:
            sources["other"] = sources.get("other", 0) + 1
        now = self.clock.now()
        key = (v.system_id, reason)
        last = self._rejection_log.get(key)
        what = _WHAT.get(reason, reason)
        if last is None:
            self._rejection_log[key] = (now, v.rejected[reason])
            self.report(f"vehicle {v.system_id}: {what} rejected, from {where}: {detail}")
        elif now - last[0] >= _REJECTION_LOG_PERIOD_S:
            self._rejection_log[key] = (now, v.rejected[reason])
            log.warning("vehicle %d: %d more %s rejected in %.0f s; the latest from %s: %s",
                        v.system_id, v.rejected[reason] - last[1], what, now - last[0], where, detail)

    def report(self, problem: str) -> None:
        log.warning("%s", problem)
        self.problems.append(problem)

    def invalid_values(self, v: VehicleState, msg: MavMessage) -> None:
        """A well-formed message with values no vehicle sends (a latitude past 90 degrees, a
        NaN position or yaw): dropped, counted with the bad packets."""
        self.bad_packets += 1
        log.debug("vehicle %d: dropping %s with impossible values", v.system_id, msg.get_type())

    # ------------------------------------------------------------ receiving

    def _on_bytes(self, data: bytes, peer: Peer, transport: Transport) -> None:
        key = transport.endpoint.key
        dkey = (key, peer)
        decoder = self._decoders.get(dkey)
        if decoder is None:
            decoder = Decoder(self._signing_key)
            if not transport.is_datagram:  # a stream's partial packet waits for its next bytes
                self._decoders[dkey] = decoder
        before = decoder.bad
        msgs = decoder.feed_datagram(data) if transport.is_datagram else decoder.feed(data)
        self.bad_packets += decoder.bad - before
        if not msgs:
            return
        # A source becomes a peer (heartbeats go to it) and keeps a decoder only once it has
        # sent a valid packet: garbage from anywhere must not grow these or draw heartbeats.
        if dkey not in self._decoders:
            self._decoders[dkey] = decoder
        if peer is not None:
            heard = self._heard
            if dkey in heard:
                heard.move_to_end(dkey)
            else:
                self._peers[key].add(peer)
                if len(heard) >= self.peer_cap:
                    self._drop_peers(self.peer_cap - 1)
            heard[dkey] = self.clock.now()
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
            if self.expected:  # not one of the mission's: counted, no state kept
                if sysid not in self.foreign_system_ids:
                    log.warning("system id %d heard on %s; the mission does not fly it", sysid,
                                transport.endpoint.key)
                self.foreign_system_ids[sysid] = self.foreign_system_ids.get(sysid, 0) + 1
                return
            v = self.vehicle(sysid)
        src = (transport.endpoint.key, peer)
        signature = _signing_timestamp(msg) if self._signing_key is not None else 0
        if v.transport is None:
            v.transport, v.peer = transport, peer  # bound to the first address it is heard from
        elif (v.transport.endpoint.key, v.peer) != src:
            if not self._moves(v, src, transport, signature):
                self._reject_source(v, msg, src)
                return
            log.warning("vehicle %d: moved from %s to %s (%s)", sysid, _source_text(
                (v.transport.endpoint.key, v.peer)), _source_text(src),
                "a newer signed packet" if signature else "its connection closed")
            v.transport, v.peer = transport, peer
            v.moves += 1
        if signature > v.newest_signature:
            v.newest_signature = signature
        now = self.clock.now()
        rejections = self._rejections
        heard = v.last_heartbeat is not None  # heard from, once it has said what it is
        try:
            _HANDLERS.get(msg.get_msgId(), _ignore)(self, v, msg, src)
        except Exception:  # a malformed field must not stop the link
            log.exception("vehicle %d: cannot handle %s", sysid, msg.get_type())
        if self._rejections == rejections:
            # A packet the trust checks rejected is not the vehicle's: not in its link
            # statistics (a forger's sequence numbers would read as losses), not a sign of life.
            v.stats.on_packet(msg.get_srcComponent(), msg.get_seq(), now)
            if heard:
                v.last_heard = now

    def _moves(self, v: VehicleState, src: tuple[str, Peer], transport: Transport, signature: int) -> bool:
        """Whether a packet of ``v`` from ``src`` (not its address) moves it there.

        Signed link: when its signature is newer than any heard from the vehicle (a copy of
        an old packet, replayed from elsewhere, is not). Unsigned: never, unless the vehicle's
        own connection has closed (a vehicle reconnecting to a ``tcpin`` link).
        """
        if self._signing_key is not None:
            return signature > v.newest_signature
        bound = v.transport
        return bound is transport and not bound.has_peer(v.peer)

    def _reject_source(self, v: VehicleState, msg: MavMessage, src: tuple[str, Peer]) -> None:
        """A packet for ``v`` from another address than its own: not used, counted, reported.
        An autopilot's heartbeat from there also makes it a duplicate system id (which
        fails the vehicle's connect phase)."""
        bound = (v.transport.endpoint.key if v.transport is not None else "", v.peer)
        if (
            msg.get_msgId() == 0
            and msg.type != _GCS_TYPE
            and msg.autopilot != _AUTOPILOT_INVALID
            and src not in v.duplicate_sources
            and len(v.duplicate_sources) < _MAX_DUPLICATE_SOURCES
        ):
            v.duplicate_sources.add(src)
            self.report(f"vehicle {v.system_id}: duplicate system id (also heard from {src})")
        self.reject(v, "source", f"{msg.get_type()}; the vehicle is bound to {_source_text(bound)}", src)

    def _bound_sources(self) -> set[tuple[str, Peer]]:
        return {(v.transport.endpoint.key, v.peer) for v in self.vehicles.values() if v.transport is not None}

    def _drop_peers(self, keep: int) -> None:
        """Forget the least recently heard sources no vehicle is bound to, down to ``keep``."""
        bound = self._bound_sources()
        for dkey in list(self._heard):
            if len(self._heard) <= keep:
                break
            if dkey not in bound:
                self._forget(dkey)

    def _expire_peers(self, now: float) -> None:
        """Forget sources silent for ``peer_expiry_s``, and the decoders of closed ``tcpin``
        connections that never sent a valid packet (no vehicle's own, in either case)."""
        horizon = now - self.peer_expiry_s
        stale = [k for k, t in self._heard.items() if t < horizon]
        closed = []
        for dkey in self._decoders:
            key, peer = dkey
            transport = self.transports.get(key)
            gone = transport is None or not transport.has_peer(peer)
            if peer is not None and dkey not in self._heard and gone:
                closed.append(dkey)
        if not stale and not closed:
            return
        bound = self._bound_sources()
        for dkey in stale:
            if dkey not in bound:
                self._forget(dkey)
        for dkey in closed:
            if dkey not in bound:
                self._decoders.pop(dkey, None)

    def _forget(self, dkey: tuple[str, Peer]) -> None:
        key, peer = dkey
        self._heard.pop(dkey, None)
        self._decoders.pop(dkey, None)
        peers = self._peers.get(key)
        if peers is not None and peer is not None:
            peers.discard(peer)
        self.peers_dropped += 1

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

    def _send_heartbeat_on(self, transport: Transport, peers: set[Peer] | None = None) -> None:
        """Our HEARTBEAT on one link; ``peers``: its vehicles' addresses if the caller has them
        (``_vehicle_peers``), else found here."""
        msg = mavlink.MAVLink_heartbeat_message(
            _GCS_TYPE, _AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        if transport.addresses_peers:
            # One frame per vehicle address (vehicles sharing one get one), numbered on that
            # address's stream; never to a source that is no vehicle's.
            if peers is None:
                peers = self._vehicle_peers().get(transport, set())
            for peer in peers:
                self._emit(transport, peer, self._encoder.pack(msg, self.link_of(transport, peer)))
        else:
            self._emit(transport, None, self._encoder.pack(msg, self.link_of(transport, None)))

    def _vehicle_peers(self) -> dict[Transport, set[Peer]]:
        """Each link's vehicle addresses, in one pass over the vehicles (not one per link:
        250 vehicles on ports of their own made that 62,500 steps per heartbeat)."""
        peers: dict[Transport, set[Peer]] = {}
        for v in self.vehicles.values():
            if v.transport is not None and v.peer is not None:
                peers.setdefault(v.transport, set()).add(v.peer)
        return peers

    async def _heartbeat_loop(self) -> None:
        deadline = self.clock.now()
        while True:
            peers = self._vehicle_peers()
            for k, t in enumerate(list(self.transports.values())):
                if k and k % _HEARTBEAT_LINKS_PER_YIELD == 0:
                    # let a control tick that falls due mid-round run (a round over 250
                    # links is milliseconds); who is where may have changed meanwhile
                    await asyncio.sleep(0)
                    peers = self._vehicle_peers()
                if self.transports.get(t.endpoint.key) is t:  # not closed meanwhile
                    self._send_heartbeat_on(t, peers.get(t, set()))
            self._expire_peers(self.clock.now())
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
            result = await self.command_long(
                system_id,
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                (msg_id, interval_us),
                timeout_s=timeout_s,
            )
            v = self.vehicles.get(system_id)
            if result.accepted and v is not None and hz > 0.0:
                v.requested_rates_hz[int(msg_id)] = float(hz)  # the position rate check's
            out.append(result)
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

