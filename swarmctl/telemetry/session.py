"""One flight's telemetry, wired from the mission: tlog, trace, MQTT, terminal view, summary.

``swarmctl fly`` needs all of :mod:`swarmctl.telemetry` together; this module owns
that wiring so the command stays short::

    async with FlightTelemetry(mission, summary_path=args.summary) as telemetry:
        telemetry.attach(network=net, loop=flight.loop)   # tlog tap, trace tick hook
        ...                                               # each tick (or display period):
        telemetry.update(flight.snapshot())               # view + MQTT + summary
        for command in telemetry.commands():              # operator commands from MQTT
            ...
        summary = telemetry.finish(timing=..., ...)       # trace + summary files, text on screen

What is enabled follows the mission's ``log`` and ``mqtt`` sections.
"""

from __future__ import annotations

import logging
import sys
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol

import numpy as np

from swarmctl.mission.schema import Mission
from swarmctl.state import SwarmSnapshot
from swarmctl.telemetry.commands import OperatorCommand
from swarmctl.telemetry.recorder import (
    FlightLogPaths,
    TickLike,
    TlogWriter,
    TraceRecorder,
    flight_log_paths,
)
from swarmctl.telemetry.summary import FlightSummary, SummaryAccumulator
from swarmctl.telemetry.view import SwarmView

__all__ = ["FlightTelemetry"]

log = logging.getLogger(__name__)


class _Tapped(Protocol):
    @property
    def taps(self) -> list[Any]: ...


class _Hooked(Protocol):
    @property
    def tick_hooks(self) -> list[Any]: ...


class FlightTelemetry:
    """``async with FlightTelemetry(mission) as t:``; see the module docstring."""

    def __init__(
        self,
        mission: Mission,
        *,
        summary_path: str | Path | None = None,
        view: bool = True,
        stream: IO[str] | None = None,
        live: bool | None = None,
        started: datetime | None = None,
    ) -> None:
        self.mission = mission
        self.started = (started or datetime.now(UTC)).astimezone(UTC)
        self.paths: FlightLogPaths = flight_log_paths(mission.log, mission.name, self.started)
        self.summary_path = Path(summary_path) if summary_path is not None else (
            self.paths.summary if mission.log.summary else None)
        self.stream = stream or sys.stdout
        self.tlog: TlogWriter | None = None
        self.trace: TraceRecorder | None = None
        self.view: SwarmView | None = (SwarmView(mission.name, stream=self.stream, live=live)
                                       if view else None)
        self.accumulator = SummaryAccumulator(
            mission.name, self.started, conflict_distance_m=mission.failsafe.min_separation_m)
        self.bridge: Any = None  # MqttBridge, imported only when the mission uses MQTT
        self.summary: FlightSummary | None = None

    async def __aenter__(self) -> FlightTelemetry:
        m = self.mission
        try:
            if m.log.tlog:
                self.tlog = TlogWriter(self.paths.tlog)
            if m.log.trace:
                spacing = m.flocking.obstacle_spacing_m
                pts = [s.boundary_points(spacing) for s in m.obstacles]
                self.trace = TraceRecorder(
                    [v.id for v in m.vehicles],
                    obstacle_points_ne_m=np.concatenate(pts) if pts else None,
                    altitude_m=m.altitude_m,
                )
            if m.mqtt is not None:
                from swarmctl.telemetry.mqtt import MqttBridge

                self.bridge = MqttBridge(m.mqtt, [v.id for v in m.vehicles],
                                         mission_name=m.name)
                await self.bridge.__aenter__()
            if self.view is not None:
                self.view.__enter__()
        except BaseException:
            await self._close()
            raise
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self._close()

    async def _close(self) -> None:
        if self.view is not None:
            self.view.close()
        if self.bridge is not None:
            await self.bridge.close()
            self.bridge = None
        if self.tlog is not None:
            self.tlog.close()

    def attach(self, *, network: _Tapped | None = None, loop: _Hooked | None = None) -> None:
        """Tap the network for the tlog and hook the control loop's ticks for the trace."""
        if network is not None and self.tlog is not None:
            network.taps.append(self.tlog)
        if loop is not None and self.trace is not None:
            loop.tick_hooks.append(self.trace)

    def on_tick(self, record: TickLike) -> None:
        """For a caller that feeds ticks itself instead of ``attach(loop=...)``."""
        if self.trace is not None:
            self.trace.on_tick(record)

    def update(self, snapshot: SwarmSnapshot) -> None:
        """Every tick or display period: cheap, never blocks."""
        self.accumulator.observe(snapshot)
        if self.view is not None:
            self.view.update(snapshot)
        if self.bridge is not None:
            self.bridge.offer(snapshot)

    def commands(self) -> list[OperatorCommand]:
        """Operator commands received since the last call (MQTT), oldest first."""
        out: list[OperatorCommand] = []
        if self.bridge is not None:
            while not self.bridge.commands.empty():
                out.append(self.bridge.commands.get_nowait())
        return out

    def finish(self, *, print_summary: bool = True, **overrides: Any) -> FlightSummary:
        """Save the trace and the summary JSON, print the summary; ``overrides`` go to
        :meth:`SummaryAccumulator.finish` (duration_s, min_separation_m, timing, notes...)."""
        if self.view is not None:
            self.view.close()
        summary = self.accumulator.finish(**overrides)
        self.summary = summary
        if self.trace is not None and len(self.trace):
            path = self.trace.save(self.paths.trace)
            log.info("trace of %d ticks written to %s", len(self.trace), path)
        if self.summary_path is not None:
            summary.write_json(self.summary_path)
        if print_summary:
            print(summary.text(), file=self.stream)
            written = [str(p) for p in self.written_files()]
            if written:
                print(f"  files: {', '.join(written)}", file=self.stream)
        return summary

    def written_files(self) -> list[Path]:
        files: list[Path] = []
        if self.tlog is not None and self.tlog.frames:
            files.append(self.paths.tlog)
        if self.trace is not None and self.paths.trace.exists():
            files.append(self.paths.trace)
        if self.summary_path is not None and self.summary_path.exists():
            files.append(self.summary_path)
        return files
