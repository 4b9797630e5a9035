"""The MQTT bridge: swarm telemetry out, operator commands in, over aiomqtt.

Owns the broker connection and its lifetime. The control loop calls
:meth:`MqttBridge.offer` with a :class:`~swarmctl.state.SwarmSnapshot` as often
as it likes; ``offer`` is synchronous and O(1), keeps one snapshot per
``1 / rate_hz`` of *snapshot* time, and puts it in a small bounded queue that
drops the oldest entry when the broker cannot keep up (counted in
:attr:`MqttBridge.stats`). A background task publishes the queue; another turns
``<prefix>/command`` and ``<prefix>/vehicles/<id>/command`` payloads into
:class:`OperatorCommand` s on :attr:`MqttBridge.commands`. A malformed command
is one logged line and a reply on ``<prefix>/command/error``, never an
exception. A lost broker is retried with a randomised, growing delay; the
retained ``<prefix>/status`` goes offline through the last will. Topics and
payloads: docs/telemetry.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import random
import re
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import aiomqtt

from swarmctl.mission.schema import MqttSpec
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.telemetry.commands import CommandError, OperatorCommand, parse_command
from swarmctl.telemetry.jsonsafe import dumps

__all__ = ["BridgeStats", "MqttBridge", "Topics"]

log = logging.getLogger(__name__)

_YIELD_EVERY = 4  # vehicle messages published between event-loop yields


@dataclass(frozen=True)
class Topics:
    """Every topic the bridge uses, from one prefix."""

    prefix: str

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def swarm_state(self) -> str:
        return f"{self.prefix}/swarm/state"

    @property
    def swarm_vehicles(self) -> str:
        return f"{self.prefix}/swarm/vehicles"

    def vehicle_state(self, vehicle_id: str) -> str:
        return f"{self.prefix}/vehicles/{vehicle_id}/state"

    @property
    def command(self) -> str:
        return f"{self.prefix}/command"

    @property
    def vehicle_commands(self) -> str:
        return f"{self.prefix}/vehicles/+/command"

    @property
    def command_ack(self) -> str:
        return f"{self.prefix}/command/ack"

    @property
    def command_error(self) -> str:
        return f"{self.prefix}/command/error"

    def command_vehicle(self, topic: str) -> str | None:
        """The vehicle id of a per-vehicle command topic, None for the swarm topic."""
        head = f"{self.prefix}/vehicles/"
        if topic.startswith(head) and topic.endswith("/command"):
            return topic[len(head):-len("/command")]
        return None


@dataclass
class BridgeStats:
    offered: int = 0          # snapshots handed to offer()
    accepted: int = 0         # kept by the rate limit
    dropped: int = 0          # accepted but pushed out of the full queue (drop-oldest)
    published: int = 0        # snapshots published (2 messages + 1 per vehicle topic)
    messages: int = 0         # MQTT messages published
    connects: int = 0
    connect_failures: int = 0
    commands: int = 0         # valid operator commands
    rejected: int = 0         # malformed / refused commands


class MqttBridge:
    """``async with MqttBridge(spec, ids) as bridge:`` then ``bridge.offer(snapshot)``."""

    def __init__(
        self,
        spec: MqttSpec,
        vehicle_ids: Sequence[str],
        *,
        mission_name: str = "",
        queue_size: int = 8,
        reconnect_initial_s: float = 0.5,
        reconnect_max_s: float = 30.0,
        on_command: Callable[[OperatorCommand], None] | None = None,
        rng: random.Random | None = None,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        self.spec = spec
        self.topics = Topics(spec.topic_prefix)
        self.vehicle_ids = tuple(vehicle_ids)
        self.mission_name = mission_name
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "-", mission_name).strip("-") or "mission"
        self.client_id = spec.client_id or f"swarmctl-{safe}-{os.getpid()}"
        self.stats = BridgeStats()
        self.commands: asyncio.Queue[OperatorCommand] = asyncio.Queue(maxsize=64)
        self.connected = asyncio.Event()
        self._on_command = on_command
        self._period_s = 1.0 / spec.rate_hz
        self._last_accepted_s: float | None = None
        self._pending: deque[SwarmSnapshot] = deque()
        self._queue_size = queue_size
        self._wakeup = asyncio.Event()
        self._stop = asyncio.Event()
        self._reconnect_initial_s = reconnect_initial_s
        self._reconnect_max_s = reconnect_max_s
        self._rng = rng or random.Random()
        self._task: asyncio.Task[None] | None = None

    # --- the control loop's side: never blocks -------------------------------------------------
    def offer(self, snapshot: SwarmSnapshot) -> bool:
        """Queue a snapshot for publishing if one is due; True if it was kept."""
        self.stats.offered += 1
        last = self._last_accepted_s
        # 0.1 % slack so snapshots on a 20 Hz grid land on a 2 Hz grid despite float error
        if last is not None and snapshot.time_s - last < self._period_s * 0.999:
            return False
        self._last_accepted_s = snapshot.time_s
        self.stats.accepted += 1
        if len(self._pending) >= self._queue_size:
            self._pending.popleft()
            self.stats.dropped += 1
        self._pending.append(snapshot)
        self._wakeup.set()
        return True

    # --- lifetime ----------------------------------------------------------------------------------
    async def __aenter__(self) -> MqttBridge:
        self._task = asyncio.create_task(self.run(), name="mqtt-bridge")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def close(self, timeout_s: float = 3.0) -> None:
        """Flush what is queued, publish status offline, disconnect (or give up after timeout)."""
        self._stop.set()
        self._wakeup.set()
        task, self._task = self._task, None
        if task is None:
            return
        try:
            await asyncio.wait_for(asyncio.shield(task), timeout_s)
        except TimeoutError:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def run(self) -> None:
        """Connect, publish and listen until close(); reconnect after any broker failure."""
        attempt = 0
        while not self._stop.is_set():
            connects_before = self.stats.connects
            reason = ""
            try:
                await self._session()
                return
            except* (aiomqtt.MqttError, OSError) as group:
                reason = _first_line(group.exceptions[0])
            except* Exception as group:
                # a bug here must cost the flight its telemetry, never the flight itself
                log.error("MQTT bridge failed; reconnecting", exc_info=group.exceptions[0])
                reason = f"internal error: {_first_line(group.exceptions[0])}"
            finally:
                self.connected.clear()
            if self._stop.is_set():
                return
            if self.stats.connects > connects_before:
                attempt = 0  # a session was up: start the back-off again from the bottom
            self.stats.connect_failures += 1
            ceiling = min(self._reconnect_max_s, self._reconnect_initial_s * 2.0**attempt)
            delay = ceiling / 2 + self._rng.uniform(0.0, ceiling / 2)
            attempt += 1
            log.warning("MQTT broker %s:%d: %s; retrying in %.1f s",
                        self.spec.host, self.spec.port, reason, delay)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), delay)

    async def _session(self) -> None:
        will = aiomqtt.Will(self.topics.status, self._status(False, "connection lost"),
                            qos=1, retain=True)
        async with aiomqtt.Client(
            self.spec.host, self.spec.port, identifier=self.client_id, will=will,
            username=self.spec.username or None, password=self.spec.password,
            keepalive=10, timeout=5.0,
        ) as client:
            self.stats.connects += 1
            await client.publish(self.topics.status, self._status(True), qos=1, retain=True)
            if self.spec.commands:
                await client.subscribe(self.topics.command, qos=1)
                await client.subscribe(self.topics.vehicle_commands, qos=1)
            self.connected.set()
            log.info("MQTT connected to %s:%d as %s", self.spec.host, self.spec.port,
                     self.client_id)
            async with asyncio.TaskGroup() as tasks:
                listener = (tasks.create_task(self._listen(client), name="mqtt-commands")
                            if self.spec.commands else None)
                await self._publish_until_stopped(client)
                await client.publish(self.topics.status, self._status(False, "stopped"),
                                     qos=1, retain=True)
                if listener is not None:
                    listener.cancel()

    # --- telemetry out -----------------------------------------------------------------------------
    async def _publish_until_stopped(self, client: aiomqtt.Client) -> None:
        while True:
            # clear before draining: an offer() during the drain sets it again
            self._wakeup.clear()
            while self._pending:
                await self._publish_snapshot(client, self._pending.popleft())
            if self._stop.is_set():
                return
            await self._wakeup.wait()

    async def _publish_snapshot(self, client: aiomqtt.Client, snap: SwarmSnapshot) -> None:
        qos = self.spec.qos
        await client.publish(self.topics.swarm_state, swarm_payload(snap), qos=qos)
        bodies: list[str] = []
        for k, v in enumerate(snap.vehicles):
            body = vehicle_payload(v, snap.time_s)
            bodies.append(body)
            if self.spec.vehicle_topics:
                await client.publish(self.topics.vehicle_state(v.vehicle_id), body, qos=qos)
                self.stats.messages += 1
                if k % _YIELD_EVERY == _YIELD_EVERY - 1:
                    # a QoS 0 publish completes without suspending (one socket write each):
                    # without this, 250 vehicles would hold the event loop, and the control
                    # tick, for tens of milliseconds
                    await asyncio.sleep(0)
            elif k % (8 * _YIELD_EVERY) == 8 * _YIELD_EVERY - 1:
                await asyncio.sleep(0)
        # every vehicle in one message: one socket write however big the swarm
        await client.publish(self.topics.swarm_vehicles,
                             f'{{"time_s":{dumps(snap.time_s)},"vehicles":[{",".join(bodies)}]}}',
                             qos=qos)
        self.stats.published += 1
        self.stats.messages += 2

    def _status(self, online: bool, reason: str = "") -> str:
        body: dict[str, Any] = {
            "online": online,
            "mission": self.mission_name,
            "client_id": self.client_id,
            "vehicles": list(self.vehicle_ids),
            "rate_hz": self.spec.rate_hz,
        }
        if reason:
            body["reason"] = reason
        return dumps(body)

    # --- commands in --------------------------------------------------------------------------------
    async def _listen(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            await self._handle(client, str(message.topic), message.payload, message.retain)

    async def _handle(self, client: aiomqtt.Client, topic: str, payload: Any,
                      retained: bool) -> None:
        raw = payload if isinstance(payload, bytes | bytearray) else str(payload or "").encode()
        try:
            if retained:
                # a retained "land" would replay on every reconnect: refuse it
                raise CommandError("retained commands are ignored; publish without retain")
            command = parse_command(bytes(raw), self.vehicle_ids,
                                    self.topics.command_vehicle(topic))
            self.commands.put_nowait(command)
        except CommandError as err:
            await self._reject(client, topic, err.reason, err.request_id)
            return
        except asyncio.QueueFull:
            await self._reject(client, topic, "command queue full; try again", None)
            return
        self.stats.commands += 1
        log.info("operator command %s for %s", command.action, command.vehicle_id or "all")
        await client.publish(self.topics.command_ack, dumps(command.to_dict()), qos=1)
        if self._on_command is not None:
            try:
                self._on_command(command)
            except Exception:
                log.exception("operator command handler failed for %s", command.to_dict())

    async def _reject(self, client: aiomqtt.Client, topic: str, reason: str,
                      request_id: str | None) -> None:
        self.stats.rejected += 1
        log.warning("MQTT command on %s rejected: %s", topic, reason)
        body = {"topic": topic, "error": reason, "id": request_id}
        await client.publish(self.topics.command_error, dumps(body), qos=1)


def vehicle_payload(v: VehicleSnapshot, time_s: float) -> str:
    """``<prefix>/vehicles/<id>/state``; built by hand because dataclasses.asdict is slow."""
    return dumps({
        "vehicle_id": v.vehicle_id,
        "system_id": v.system_id,
        "phase": v.phase,
        "mode": v.mode,
        "armed": v.armed,
        "position_ned_m": list(v.position_ned_m),
        "velocity_ned_m_s": list(v.velocity_ned_m_s),
        "speed_m_s": v.speed_m_s,
        "neighbour_count": v.neighbour_count,
        "link_quality": v.link_quality,
        "heartbeat_age_s": v.heartbeat_age_s,
        "telemetry_age_s": v.telemetry_age_s,
        "rtt_s": v.rtt_s,
        "guard_interventions": v.guard_interventions,
        "stale": v.stale,
        "lost": v.lost,
        "crashed": v.crashed,
        "arrived": v.arrived,
        "time_s": time_s,
    })


def swarm_payload(snap: SwarmSnapshot) -> str:
    """``<prefix>/swarm/state``: the swarm fields and counts; vehicles go on their own topics."""
    body = snap.to_dict()
    vehicles = body.pop("vehicles")
    body["vehicle_count"] = len(vehicles)
    for flag in ("stale", "lost", "crashed", "arrived"):
        body[f"{flag}_count"] = sum(1 for v in snap.vehicles if getattr(v, flag))
    body["vehicle_ids"] = [v.vehicle_id for v in snap.vehicles]
    return dumps(body)


def _first_line(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return text.splitlines()[0]
