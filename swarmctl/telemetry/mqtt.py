"""The MQTT bridge: swarm telemetry out, operator commands in, over aiomqtt.

Owns the broker connection and its lifetime. The control loop calls
:meth:`MqttBridge.offer` with a :class:`~swarmctl.state.SwarmSnapshot` as often
as it likes; ``offer`` is synchronous and O(1), keeps one snapshot per
``1 / rate_hz`` of *snapshot* time, and puts it in a small bounded queue that
drops the oldest entry when the broker cannot keep up (counted in
:attr:`MqttBridge.stats`). A background task publishes the queue; another reads
``<prefix>/cmd/<sender>/<action>``: a command is authorised against the mission's
allow-list before its payload is read, and its payload is bounded in size and nesting
before it is parsed (:mod:`swarmctl.telemetry.commands`). An accepted command becomes
an :class:`OperatorCommand` on :attr:`MqttBridge.commands` and a reply on
``<prefix>/command/ack``; a refused one is one logged line, a counter
(``stats.refused``) and a reply with the reason on ``<prefix>/command/error``, never
an exception, so no payload can end the session. The connection can use TLS (a CA,
a client certificate, the hostname checked) and a username and password; a broker
that refuses the login or a certificate that does not verify is one clear line per
attempt. A lost broker is retried with a randomised, growing delay; the retained
``<prefix>/status`` goes offline through the last will. Topics, payloads and the
broker configuration commands need: docs/telemetry.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import random
import re
import ssl
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import aiomqtt
from aiomqtt.exceptions import MqttConnectError

from swarmctl.mission.mqtt import mqtt_warnings
from swarmctl.mission.schema import MqttSpec
from swarmctl.schema import clip
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.telemetry.commands import CommandError, OperatorCommand, authorise, parse_command
from swarmctl.telemetry.jsonsafe import dumps

__all__ = ["BridgeStats", "MqttBridge", "Topics"]

log = logging.getLogger(__name__)

_YIELD_EVERY = 4  # vehicle messages published between event-loop yields
_INCOMING_QUEUE = 256  # commands waiting to be read; aiomqtt drops (and logs) beyond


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
    def commands(self) -> str:
        """The subscription: ``<prefix>/cmd/<sender>/<action>``, one level each."""
        return f"{self.prefix}/cmd/+/+"

    def command(self, sender: str, action: str) -> str:
        return f"{self.prefix}/cmd/{sender}/{action}"

    @property
    def command_ack(self) -> str:
        return f"{self.prefix}/command/ack"

    @property
    def command_error(self) -> str:
        return f"{self.prefix}/command/error"

    def sender_and_action(self, topic: str) -> tuple[str, str] | None:
        """(sender, action) of a command topic, None for any other topic."""
        head = f"{self.prefix}/cmd/"
        if not topic.startswith(head):
            return None
        sender, slash, action = topic[len(head):].partition("/")
        if not slash or "/" in action:
            return None
        return sender, action


@dataclass
class BridgeStats:
    offered: int = 0          # snapshots handed to offer()
    accepted: int = 0         # kept by the rate limit
    dropped: int = 0          # accepted but pushed out of the full queue (drop-oldest)
    published: int = 0        # snapshots published (2 messages + 1 per vehicle topic)
    messages: int = 0         # MQTT messages published
    connects: int = 0
    connect_failures: int = 0
    commands: int = 0         # accepted operator commands
    rejected: int = 0         # refused commands, every reason
    refused: dict[str, int] = field(default_factory=dict)  # refused commands by reason code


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
        self.last_error = ""      # why the last connection attempt or session failed ("" once up)
        # paho's own error lines (a TLS alert after the handshake) go here, not to the log:
        # a failed attempt quotes the last one in its single line
        self._client_log = _CapturingLogger(f"{__name__}.client")
        for warning in mqtt_warnings(spec):
            log.warning("MQTT: %s", warning)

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
            async with asyncio.timeout(timeout_s):  # not wait_for: it can lose a cancellation (3.11)
                await asyncio.shield(task)
        except TimeoutError:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self.stats.rejected:
            counts = ", ".join(f"{code} {n}" for code, n in sorted(self.stats.refused.items()))
            log.warning("MQTT: %d operator command(s) refused (%s)", self.stats.rejected, counts)

    async def run(self) -> None:
        """Connect, publish and listen until close(); reconnect after any broker failure."""
        attempt = 0
        while not self._stop.is_set():
            connects_before = self.stats.connects
            try:
                await self._session()
                return
            except* (aiomqtt.MqttError, OSError) as group:
                reason, serious = self._describe(group.exceptions[0])
            except* Exception as group:
                # a bug here must cost the flight its telemetry, never the flight itself
                log.error("MQTT bridge failed; reconnecting", exc_info=group.exceptions[0])
                reason, serious = f"internal error: {_first_line(group.exceptions[0])}", False
            finally:
                self.connected.clear()
                self._client_log.forward = False
            if self._stop.is_set():
                return
            self.last_error = reason
            if self.stats.connects > connects_before:
                attempt = 0  # a session was up: start the back-off again from the bottom
            self.stats.connect_failures += 1
            ceiling = min(self._reconnect_max_s, self._reconnect_initial_s * 2.0**attempt)
            delay = ceiling / 2 + self._rng.uniform(0.0, ceiling / 2)
            attempt += 1
            # a refused login or a certificate that does not verify will not fix itself: ERROR
            log.log(logging.ERROR if serious else logging.WARNING,
                    "MQTT broker %s:%d: %s; retrying in %.1f s",
                    self.spec.host, self.spec.port, reason, delay)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(delay):
                    await self._stop.wait()

    def _describe(self, err: BaseException) -> tuple[str, bool]:
        """One line for a failed connection or session, and whether it needs a person."""
        heard, self._client_log.last = self._client_log.last, ""
        spec = self.spec
        if isinstance(err, MqttConnectError):
            # mosquitto answers MQTT 3.1.1 logins it refuses with "not authorised" (5) whether
            # the user is unknown or the password wrong
            code = _first_line(err)
            if not spec.username:
                return (f"the broker refused an anonymous login ({code}); set mqtt.username and "
                        "mqtt.password_file or mqtt.password_env"), True
            source = f" from {spec.password_source}" if spec.password_source else " (none given)"
            return (f"the broker refused the login as {spec.username!r} ({code}): a wrong "
                    f"password{source}, or a user the broker does not know or admit"), True
        text = _first_line(err)
        detail = re.sub(r"\s*\(_ssl\.c:\d+\)", "", text)
        tls = spec.tls
        if "CERTIFICATE_VERIFY_FAILED" in text:
            why = detail.split("certificate verify failed:", 1)[-1].strip().rstrip(".")
            if "mismatch" in why:
                return (f"TLS: the broker's certificate is not valid for {spec.host!r} ({why}); "
                        "connect by a name the certificate lists (mqtt.host)"), True
            ca = tls.ca_file if tls is not None and tls.ca_file is not None else None
            against = f"the CA in mqtt.tls.ca_file ({ca})" if ca else "the system's trusted CAs"
            return (f"TLS: the broker's certificate does not verify against {against} "
                    f"({why})"), True
        if "[SSL" in text or "[X509" in text:
            return f"TLS: {detail}", True
        if heard and ("SSL" in heard or "alert" in heard):
            heard = re.sub(r"\s*\(_ssl\.c:\d+\)", "", heard)
            hint = ""
            if "certificate required" in heard:
                hint = "; the broker wants a client certificate: set mqtt.tls.cert_file and key_file"
            return f"{detail}: the TLS connection failed: {heard}{hint}", True
        if tls is None and "timed out" in text:
            return f"{detail} (no answer to CONNECT: if port {spec.port} expects TLS, set mqtt.tls)", False
        if tls is not None and ("reset by peer" in text or "WRONG_VERSION_NUMBER" in text):
            return f"{detail} (is port {spec.port} a TLS listener?)", False
        return detail, False

    async def _session(self) -> None:
        will = aiomqtt.Will(self.topics.status, self._status(False, "connection lost"),
                            qos=1, retain=True)
        tls_params, tls_insecure = None, None
        if self.spec.tls is not None:
            t = self.spec.tls
            tls_params = aiomqtt.TLSParameters(
                ca_certs=None if t.ca_file is None else str(t.ca_file),
                certfile=None if t.cert_file is None else str(t.cert_file),
                keyfile=None if t.key_file is None else str(t.key_file),
                cert_reqs=ssl.CERT_REQUIRED,
                keyfile_password="",  # never a prompt on the terminal for an encrypted key
            )
            tls_insecure = not t.check_hostname
        async with aiomqtt.Client(
            self.spec.host, self.spec.port, identifier=self.client_id, will=will,
            username=self.spec.username or None, password=self.spec.password,
            keepalive=10, timeout=5.0, logger=self._client_log,
            tls_params=tls_params, tls_insecure=tls_insecure,
            max_queued_incoming_messages=_INCOMING_QUEUE,
        ) as client:
            self.stats.connects += 1
            self.last_error = ""
            await client.publish(self.topics.status, self._status(True), qos=1, retain=True)
            # subscribed with commands off too: a command then gets "disabled" as its reply
            granted = await client.subscribe(self.topics.commands, qos=1)
            if any(_code(g) >= 0x80 for g in granted):
                log.log(logging.ERROR if self.spec.commands else logging.INFO,
                        "MQTT: the broker refused the subscription to %s (its ACL must let %r "
                        "read it); no operator command can arrive", self.topics.commands,
                        self.spec.username or "anonymous")
            self.connected.set()
            self._client_log.forward = True
            log.info("MQTT connected to %s:%d as %s%s", self.spec.host, self.spec.port,
                     self.client_id, " over TLS" if self.spec.tls is not None else "")
            async with asyncio.TaskGroup() as tasks:
                listener = tasks.create_task(self._listen(client), name="mqtt-commands")
                await self._publish_until_stopped(client)
                await client.publish(self.topics.status, self._status(False, "stopped"),
                                     qos=1, retain=True)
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
        """One command: accepted (queued, acked) or refused (counted, replied); never raises
        but for the connection itself (publishing the reply)."""
        where = self.topics.sender_and_action(topic)
        sender, action = where if where is not None else (None, None)
        try:
            command = self._accept(sender, action, payload, retained)
            self.commands.put_nowait(command)
        except CommandError as err:
            await self._reject(client, topic, err, sender, action)
            return
        except asyncio.QueueFull:
            await self._reject(client, topic, CommandError("command queue full; try again",
                                                           code="queue_full"), sender, action)
            return
        except Exception as err:  # a bug in validation: this command is refused, the session goes on
            log.exception("MQTT command on %s: validation failed", _printable(topic))
            await self._reject(client, topic, CommandError(
                f"internal error: {type(err).__name__}", code="internal"), sender, action)
            return
        self.stats.commands += 1
        log.info("operator command %s for %s from %s", command.action,
                 command.vehicle_id or "all", _printable(command.sender or "?"))
        # the handler first, then the ack: whoever sees the ack sees the command in effect
        # (publishing awaits the broker, and the operator's copy of the ack can arrive first)
        if self._on_command is not None:
            try:
                self._on_command(command)
            except Exception:
                log.exception("operator command handler failed for %s", command.to_dict())
        await client.publish(self.topics.command_ack, dumps(command.to_dict()), qos=1)

    def _accept(self, sender: str | None, action: str | None, payload: Any,
                retained: bool) -> OperatorCommand:
        """Refusals first, cheapest first; the payload is read only for an authorised sender."""
        if sender is None or action is None:
            raise CommandError("not a command topic; publish on "
                               f"{self.topics.command('<sender>', '<action>')}")
        if retained:
            # a retained "land" would replay on every reconnect: refuse it
            raise CommandError("retained commands are ignored; publish without retain",
                               code="retained")
        authorise(sender, action, enabled=self.spec.commands, allowed=self.spec.senders(action))
        raw = payload if isinstance(payload, bytes | bytearray) else str(payload or "").encode()
        return parse_command(bytes(raw), self.vehicle_ids, action=action, sender=sender,
                             max_bytes=self.spec.max_payload_bytes,
                             max_depth=self.spec.max_json_depth)

    async def _reject(self, client: aiomqtt.Client, topic: str, err: CommandError,
                      sender: str | None, action: str | None) -> None:
        self.stats.rejected += 1
        self.stats.refused[err.code] = self.stats.refused.get(err.code, 0) + 1
        log.warning("MQTT command on %s refused (%s): %s", _printable(topic), err.code,
                    _printable(err.reason))
        body = {"topic": clip(topic, 200), "error": err.reason, "code": err.code,
                "id": err.request_id, "sender": None if sender is None else clip(sender, 200),
                "action": None if action is None else clip(action, 60)}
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
        "rejected": v.rejected,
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


def _code(granted: Any) -> int:
    """A SUBACK entry as its number: paho gives a ReasonCode (or an int with MQTT 3.1.1)."""
    return int(getattr(granted, "value", granted))


def _printable(text: str, limit: int = 120) -> str:
    """``text`` for one log line: control characters escaped, cut to ``limit``."""
    cut = clip(text, limit)
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in cut)


class _CapturingLogger(logging.Logger):
    """The logger handed to aiomqtt/paho: keeps its last warning or error line in ``last``.

    Not registered with :mod:`logging`: during a connection attempt paho's socket errors
    surface in the bridge's one line per attempt, not as lines of their own; once a
    session is up (``forward``), they go to this module's log as well.
    """

    def __init__(self, name: str) -> None:
        super().__init__(name, logging.WARNING)
        self.last = ""
        self.forward = False
        self.propagate = False

    def handle(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage().strip()
        except Exception:  # a bad format string in a library's call
            text = str(record.msg)
        self.last = _printable(text.splitlines()[0] if text else "", 200)
        if self.forward:
            log.log(record.levelno, "MQTT client: %s", self.last)
