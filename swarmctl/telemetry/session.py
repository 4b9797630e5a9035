"""One flight's telemetry, wired from the mission: tlog, trace, MQTT, terminal view, summary.

``swarmctl fly`` needs all of :mod:`swarmctl.telemetry` together; this module owns
that wiring so the command stays short::

    async with FlightTelemetry(mission, summary_path=args.summary) as telemetry:
        telemetry.attach(network=net, loop=flight.loop)   # tlog tap, trace tick hook
        ...                                               # each tick (or display period):
        telemetry.update(flight.snapshot())               # view + MQTT + summary
        for command in telemetry.commands():              # operator commands from MQTT
            ...
        summary = telemetry.finish(timing=..., ...)       # summary, trace, tlog; text on screen

What is enabled follows the mission's ``log`` and ``mqtt`` sections.

Safe exit: ``finish`` writes the summary JSON first, atomically (``log.summary``'s
file in the log directory, then the ``--summary PATH`` copy), then ends the trace
(streamed to its file during the flight) and closes the tlog, best-effort. A log
that cannot be written (a full disk, during the flight or at its end) is one error
line in the log naming the file and the OS error (a trace that stopped during the
flight also said so then, in one warning line), is listed in the summary's
``log_errors`` (the summary files are rewritten, atomically again, when a log fails
after them), and never raises out of ``finish`` or changes the flight's outcome.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol

import numpy as np

from swarmctl.errors import UserError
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
        # the --summary copy; the log directory's own summary comes first (log.summary)
        self.summary_path = Path(summary_path) if summary_path is not None else None
        targets = [self.paths.summary] if mission.log.summary else []
        if self.summary_path is not None and self.summary_path not in targets:
            targets.append(self.summary_path)
        self.summary_paths: tuple[Path, ...] = tuple(targets)
        self.stream = stream or sys.stdout
        self.tlog: TlogWriter | None = None
        self.trace: TraceRecorder | None = None
        self.view: SwarmView | None = (SwarmView(mission.name, stream=self.stream, live=live)
                                       if view else None)
        self.accumulator = SummaryAccumulator(
            mission.name, self.started, conflict_distance_m=mission.failsafe.min_separation_m)
        self.bridge: Any = None  # MqttBridge, imported only when the mission uses MQTT
        self.summary: FlightSummary | None = None
        self.log_errors: list[str] = []   # one line per log that could not be written
        self._written: list[Path] = []    # summary files and trace, written whole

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
                    path=self.paths.trace,  # streamed there as the flight goes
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
        if self.trace is not None:
            self.trace.close()  # after finish: already closed; else what was recorded, whole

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
        """Write the summary JSON, then the trace and the tlog; print the summary.

        ``overrides`` go to :meth:`SummaryAccumulator.finish` (duration_s,
        min_separation_m, timing, notes...). Never raises for a log that cannot be
        written (see the module docstring); ``log_errors`` lists them.
        """
        if self.view is not None:
            self.view.close()
        self._written = []
        # logs that stopped during the flight (each said so then, in one warning line)
        if self.tlog is not None and self.tlog.error is not None:
            self._log_error(self.tlog.error)
        if self.trace is not None and self.trace.error is not None:
            self._log_error(self.trace.error)
        summary = replace(self.accumulator.finish(**overrides), log_errors=tuple(self.log_errors))
        # 1. the summary, first and atomically: whatever fails next, it is on disk
        summaries = [p for p in self.summary_paths if self._write_summary(summary, p)]
        # 2. the logs, best-effort
        if self.trace is not None and len(self.trace):
            self._save_trace()
        if self.tlog is not None:
            self.tlog.close()  # the last flush
            if self.tlog.error is not None:
                self._log_error(self.tlog.error, logged=True)
        # 3. a log (or a summary copy) that failed after the summary went out: record it there
        if len(self.log_errors) > len(summary.log_errors):
            summary = replace(summary, log_errors=tuple(self.log_errors))
            for p in summaries:
                self._write_summary(summary, p)  # on error the first version stays, whole
            # a failed rewrite is reported (log, screen), not in the file
            summary = replace(summary, log_errors=tuple(self.log_errors))
        self.summary = summary
        if print_summary:
            print(summary.text(), file=self.stream)
            written = [str(p) for p in self.written_files()]
            if written:
                print(f"  files: {', '.join(written)}", file=self.stream)
        return summary

    def _log_error(self, message: str, *, logged: bool = False) -> None:
        if message in self.log_errors:
            return
        self.log_errors.append(message)
        if not logged:
            log.error("%s", message)

    def _write_summary(self, summary: FlightSummary, path: Path) -> bool:
        try:
            summary.write_json(path)
        except UserError as err:  # an OSError, as one line naming the file
            self._log_error(str(err))
            return False
        except Exception as err:  # a bug must not lose the other files or the outcome
            log.exception("%s: cannot write the summary", path)
            self._log_error(f"{path}: cannot write the summary: {type(err).__name__}: {err}",
                            logged=True)
            return False
        if path not in self._written:
            self._written.append(path)
        return True

    def _save_trace(self) -> None:
        assert self.trace is not None
        path = self.paths.trace
        try:
            self.trace.save(path)
        except UserError as err:
            self._log_error(str(err))
            return
        except Exception as err:
            log.exception("%s: cannot write the trace", path)
            self._log_error(f"{path}: cannot write the trace: {type(err).__name__}: {err}",
                            logged=True)
            return
        dropped = f" ({self.trace.dropped} dropped: the disk was behind)" if self.trace.dropped else ""
        log.info("trace of %d ticks written to %s%s", len(self.trace), path, dropped)
        self._written.append(path)

    def written_files(self) -> list[Path]:
        """The files of this flight written whole: tlog, trace, summaries (after ``finish``)."""
        files: list[Path] = []
        if self.tlog is not None and self.tlog.frames and not self.tlog.failed:
            files.append(self.paths.tlog)
        if self.paths.trace in self._written:
            files.append(self.paths.trace)
        files += [p for p in self.summary_paths if p in self._written]
        return files
