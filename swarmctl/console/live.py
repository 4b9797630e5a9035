"""The console of a live flight: a :class:`ConsoleServer` wired to a :class:`Flight`.

``swarmctl fly --web`` builds one. It gives the server the mission's map (hello), the
current target and sensed obstacle points with each snapshot, the flight's phase
changes and problems as events, and hands the commands pages send back to the
flight's command path (the same one MQTT commands take).
"""

from __future__ import annotations

import secrets
import ssl
from typing import Any

import numpy as np

from swarmctl.console.protocol import hello_message
from swarmctl.console.server import ConsoleServer
from swarmctl.flight import Flight
from swarmctl.mission.schema import Mission
from swarmctl.state import SwarmSnapshot
from swarmctl.telemetry.commands import OperatorCommand
from swarmctl.urls import is_loopback_host
from swarmctl.vehicle_fsm import State, Transition

__all__ = ["LiveConsole"]

_MAX_SENSED_POINTS = 2000   # per snapshot, over every vehicle
_SENSED_MAX_AGE_S = 1.0
_WARNING_STATES = frozenset({State.STALE, State.LOST, State.FAILED})


class LiveConsole:
    """``console = LiveConsole(mission, flight, host=..., port=...); await console.start()``."""

    def __init__(
        self,
        mission: Mission,
        flight: Flight,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        rate_hz: float = 10.0,
        tile_url: str | None = None,
        ssl_context: ssl.SSLContext | None = None,
        token: str | None = None,
    ) -> None:
        self.flight = flight
        self.token = token if token is not None else secrets.token_urlsafe(18)
        self.server = ConsoleServer(
            hello_message(mission, token_required=True, tile_url=tile_url),
            token=self.token, host=host, port=port, vehicle_ids=[v.id for v in mission.vehicles],
            rate_hz=rate_hz, ssl_context=ssl_context, extras=self._extras, clock=flight.clock.now,
        )
        self._problems_seen = 0
        flight.on_transition.append(self._on_transition)

    @property
    def warnings(self) -> list[str]:
        """What to tell the operator about the address before serving."""
        out = []
        if not is_loopback_host(self.server.host) and self.server.ssl_context is None:
            out.append(f"the console listens on {self.server.host}, not loopback, without TLS: "
                       "the token and the telemetry cross the network in clear text "
                       "(give --web-cert and --web-key)")
        return out

    async def start(self) -> str:
        await self.server.start()
        return self.server.url_with_token

    async def close(self) -> None:
        await self.server.close()

    def update(self, snapshot: SwarmSnapshot) -> None:
        """Each snapshot (the flight's snapshot feed, 4 Hz): the snapshot, new problems."""
        problems = self.flight.network.problems
        for text in problems[self._problems_seen:]:
            self.server.event(snapshot.time_s, text, "warning")
        self._problems_seen = len(problems)
        self.server.offer(snapshot)

    def frame(self, snapshot: SwarmSnapshot | None) -> None:
        """One frame of the flight's snapshot feed (swarmctl/flight/feed.py): the snapshot when
        there is one, else the vehicles' motion."""
        if snapshot is not None:
            self.update(snapshot)
        else:
            self.motion()

    def motion(self) -> None:
        """A frame between snapshots: every vehicle's position and velocity from the newest
        control tick (two array copies; no per-vehicle work on the flight's side)."""
        rec = self.flight.loop.last_record
        if rec is not None:
            self.server.offer_motion(self.flight.clock.now(), rec.position_ned_m,
                                     rec.velocity_ned_m_s)

    def commands(self) -> list[OperatorCommand]:
        out: list[OperatorCommand] = []
        while not self.server.commands.empty():
            out.append(self.server.commands.get_nowait())
        return out

    def refused(self, command: OperatorCommand, why: str, now_s: float) -> None:
        """A command the flight could not carry out (after it was acknowledged)."""
        self.server.event(now_s, f"command {command.action} for {command.vehicle_id or 'all'}: {why}",
                          "warning")

    def _on_transition(self, fv: Any, t: Transition) -> None:
        if t.before == t.after:
            return
        why = f" ({t.event.reason})" if t.event.reason else ""
        level = "warning" if t.after in _WARNING_STATES else "info"
        self.server.event(self.flight.clock.now(), f"{fv.spec.id}: {t.before} -> {t.after}{why}", level)

    def _extras(self) -> dict[str, Any]:
        """The target and the sensed obstacle points, when a snapshot is kept (4 Hz in swarmctl fly)."""
        rec = self.flight.loop.last_record
        if rec is None:
            return {}
        target = None if rec.target_ne_m is None else [float(x) for x in rec.target_ne_m[:2]]
        now = self.flight.clock.now()
        parts = []
        for i, fv in enumerate(self.flight.vehicles):
            s = fv.state.sensed
            if s is None or not s.distance_m.size or now - s.time > _SENSED_MAX_AGE_S:
                continue
            d = s.distance_m[np.isfinite(s.distance_m)]
            b = s.bearing_ned_rad[np.isfinite(s.distance_m)]
            parts.append(rec.position_ned_m[i, :2] + d[:, None] * np.stack([np.cos(b), np.sin(b)], -1))
        sensed = np.concatenate(parts)[:_MAX_SENSED_POINTS] if parts else None
        return {"target_ne_m": target, "sensed_points_ne_m": sensed}
