"""The live terminal view of a flight, rendering :class:`~swarmctl.state.SwarmSnapshot`.

On a terminal: a fixed-width table redrawn in place (rich ``Live``) (per vehicle: phase, mode, position,
altitude, speed, neighbours, link quality, heartbeat age, flags; swarm:
elapsed, phase, waypoint, compactness, counts). Vehicles in trouble (crashed,
lost, stale) are listed first, and rows are capped to the terminal height so
250 vehicles stay readable and cheap. When stdout is not a terminal (CI, a pipe,
a log file): one plain status line per ``plain_interval_s`` of flight time, plus
one line whenever a vehicle's phase or trouble flags change.

``update()`` is synchronous and cheap: it keeps the latest snapshot and redraws
at most ``refresh_hz`` (by snapshot time), so the control loop can call it every tick.
"""

from __future__ import annotations

import sys
from types import TracebackType
from typing import IO

from rich.console import Console
from rich.live import Live
from rich.text import Text

from swarmctl.state import SwarmSnapshot, VehicleSnapshot

__all__ = ["SwarmView", "plain_line", "render", "vehicle_flags"]


def vehicle_flags(v: VehicleSnapshot) -> str:
    flags = [name for name in ("crashed", "lost", "stale", "arrived") if getattr(v, name)]
    return ",".join(flags)


def _trouble_rank(v: VehicleSnapshot) -> int:
    return 0 if v.crashed else 1 if v.lost else 2 if v.stale else 3


def _counts(snap: SwarmSnapshot) -> str:
    n = len(snap.vehicles)
    parts = [f"{n} vehicles"]
    for flag in ("arrived", "stale", "lost", "crashed"):
        k = sum(1 for v in snap.vehicles if getattr(v, flag))
        if k:
            parts.append(f"{k} {flag}")
    return ", ".join(parts)


def _waypoint(snap: SwarmSnapshot) -> str:
    if snap.waypoint_count == 0:
        return "-"
    shown = min(snap.waypoint_index + 1, snap.waypoint_count)
    return f"{shown}/{snap.waypoint_count}"


def plain_line(snap: SwarmSnapshot, mission_name: str = "") -> str:
    """One status line for logs and pipes."""
    name = f"{mission_name} " if mission_name else ""
    phases: dict[str, int] = {}
    for v in snap.vehicles:
        phases[v.phase] = phases.get(v.phase, 0) + 1
    phase_text = " ".join(f"{p}:{k}" for p, k in sorted(phases.items()))
    return (f"{name}t={snap.elapsed_s:7.1f} s  phase {snap.phase or '-'}  wp {_waypoint(snap)}  "
            f"compactness {snap.compactness_m:.1f} m  {_counts(snap)}  [{phase_text}]")


# (title, width, right-aligned); the vehicle column's width follows the longest id
_COLUMNS = (("sys", 4, True), ("phase", 9, False), ("mode", 10, False), ("arm", 3, False),
            ("north m", 8, True), ("east m", 8, True), ("alt m", 6, True),
            ("speed m/s", 9, True), ("nbrs", 4, True), ("link", 5, True), ("hb s", 5, True),
            ("flags", 0, False))


def _row(cells: tuple[str, ...], id_width: int) -> str:
    parts = [cells[0].ljust(id_width)]
    for (_, width, right), cell in zip(_COLUMNS, cells[1:], strict=True):
        w = max(width, len(cell))
        parts.append(cell.rjust(w) if right else cell.ljust(w))
    return "  ".join(parts).rstrip()


def render(snap: SwarmSnapshot, mission_name: str = "", max_rows: int = 40) -> Text:
    """The live view: a header line and one fixed-width line per vehicle (trouble first).

    Plain formatted lines in one Text, not a rich Table: a Table measures every cell
    and costs about 1 ms per row to draw, which would stall the control loop.
    """
    out = Text(no_wrap=True, overflow="ellipsis")
    if mission_name:
        out.append(f"{mission_name}  ", style="bold")
    out.append(f"elapsed {snap.elapsed_s:.1f} s   phase {snap.phase or '-'}   "
               f"waypoint {_waypoint(snap)}   compactness {snap.compactness_m:.1f} m   ")
    out.append(_counts(snap) + "\n", style="bold")
    ordered = sorted(snap.vehicles, key=lambda v: (_trouble_rank(v), v.system_id))
    shown = ordered[:max_rows]
    id_width = max([len("vehicle")] + [len(v.vehicle_id) for v in shown])
    out.append(_row(("vehicle", *(c[0] for c in _COLUMNS)), id_width) + "\n", style="bold")
    for v in shown:
        n, e, d = v.position_ned_m
        cells = (v.vehicle_id, str(v.system_id), v.phase, v.mode, "yes" if v.armed else "no",
                 f"{n:.1f}", f"{e:.1f}", f"{-d:.1f}", f"{v.speed_m_s:.1f}",
                 str(v.neighbour_count), f"{100 * v.link_quality:.0f}%",
                 f"{v.heartbeat_age_s:.1f}", vehicle_flags(v))
        style = "red" if v.crashed or v.lost else "yellow" if v.stale else ""
        out.append(_row(cells, id_width) + "\n", style=style)
    if len(ordered) > max_rows:
        out.append(f"... and {len(ordered) - max_rows} more vehicles\n", style="dim")
    out.rstrip()
    return out


class SwarmView:
    """``with SwarmView(name) as view: view.update(snapshot)``; plain lines when not a TTY."""

    def __init__(
        self,
        mission_name: str = "",
        *,
        stream: IO[str] | None = None,
        console: Console | None = None,
        live: bool | None = None,
        refresh_hz: float = 4.0,
        plain_interval_s: float = 5.0,
    ) -> None:
        self.mission_name = mission_name
        self.console = console or Console(file=stream or sys.stdout)
        self.live = self.console.is_terminal if live is None else live
        self._min_gap_s = 1.0 / refresh_hz
        self._plain_interval_s = plain_interval_s
        self._last_draw_s: float | None = None
        self._last_plain_s: float | None = None
        self._last_state: dict[str, tuple[str, str]] = {}
        self._live: Live | None = None
        self.latest: SwarmSnapshot | None = None

    def __enter__(self) -> SwarmView:
        if self.live:
            self._live = Live(console=self.console, auto_refresh=False, transient=False)
            self._live.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        if self._live is not None:
            if self.latest is not None:
                # stop() draws once more: make that the latest snapshot, however recent
                self._live.update(self._renderable(self.latest), refresh=False)
            self._live.stop()
            self._live = None

    def update(self, snap: SwarmSnapshot) -> None:
        self.latest = snap
        if self.live:
            if (self._last_draw_s is not None
                    and snap.time_s - self._last_draw_s < self._min_gap_s * 0.999):
                return
            self._last_draw_s = snap.time_s
            if self._live is not None:
                self._live.update(self._renderable(snap), refresh=True)
            return
        self._plain_events(snap)
        if (self._last_plain_s is None
                or snap.time_s - self._last_plain_s >= self._plain_interval_s * 0.999):
            self._last_plain_s = snap.time_s
            self.console.print(plain_line(snap, self.mission_name), markup=False,
                               highlight=False, soft_wrap=True)

    def _renderable(self, snap: SwarmSnapshot) -> Text:
        # leave room for the header, column titles and the "more" line
        rows = max(5, self.console.size.height - 4)
        return render(snap, self.mission_name, max_rows=rows)

    def _plain_events(self, snap: SwarmSnapshot) -> None:
        for v in snap.vehicles:
            state = (v.phase, vehicle_flags(v))
            before = self._last_state.get(v.vehicle_id)
            self._last_state[v.vehicle_id] = state
            if before is None or before == state:
                continue
            change = []
            if before[0] != state[0]:
                change.append(f"phase {before[0]} -> {state[0]}")
            if before[1] != state[1]:
                change.append(f"flags {before[1] or '-'} -> {state[1] or '-'}")
            self.console.print(f"t={snap.elapsed_s:7.1f} s  {v.vehicle_id}: {'; '.join(change)}",
                               markup=False, highlight=False, soft_wrap=True)
