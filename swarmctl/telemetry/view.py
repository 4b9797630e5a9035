"""The live terminal view of a flight, rendering :class:`~swarmctl.state.SwarmSnapshot`.

On a terminal: a fixed-width table redrawn in place (rich ``Live``) (per vehicle: phase, mode, position,
altitude, speed, neighbours, link quality, heartbeat age, telemetry age (of the
newest position measurement), TIMESYNC round trip, packets and samples rejected by
the link's trust checks, flags; swarm: elapsed, phase, waypoint, compactness,
counts, bad packets and rejected ones). Vehicles in trouble (crashed,
lost, stale) are listed first, and rows are capped to the terminal height so
250 vehicles stay readable and cheap. When stdout is not a terminal (CI, a pipe,
a log file): one plain status line per ``plain_interval_s`` of flight time, plus
one line whenever a vehicle's phase or trouble flags change.

``update()`` is synchronous and cheap: it keeps the latest snapshot and redraws
at most ``refresh_hz`` (by snapshot time), so the control loop can call it every tick.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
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
    # link trust (docs/mavlink.md): packets dropped as malformed or wrongly signed, and
    # packets and samples of the vehicles not used (another address, implausible)
    if snap.bad_packets:
        parts.append(f"{snap.bad_packets} bad packets")
    rejected = snap.rejected
    if rejected:
        parts.append(f"{rejected} rejected")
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


@dataclass(frozen=True)
class _Column:
    title: str
    width: int
    right: bool
    keep: int      # on a narrow terminal the lowest ``keep`` goes first


_COLUMNS = (
    _Column("vehicle", 7, False, 99), _Column("sys", 3, True, 0),
    _Column("phase", 7, False, 8), _Column("mode", 8, False, 5), _Column("arm", 3, False, 1),
    _Column("north m", 7, True, 6), _Column("east m", 7, True, 6), _Column("alt m", 5, True, 7),
    _Column("m/s", 4, True, 5), _Column("nbrs", 4, True, 3), _Column("link", 4, True, 4),
    _Column("hb s", 4, True, 2), _Column("age s", 5, True, 4), _Column("rtt ms", 6, True, 2),
    _Column("rej", 3, True, 3), _Column("flags", 5, False, 9),
)


def _m(x: float) -> str:
    return f"{round(x, 1) + 0.0:.1f}"  # + 0.0 turns -0.0 into 0.0


def _age(age_s: float | None) -> str:
    return "-" if age_s is None or not math.isfinite(age_s) else f"{age_s:.2f}"


def _rtt(rtt_s: float | None) -> str:
    return "-" if rtt_s is None or not math.isfinite(rtt_s) else f"{1000 * rtt_s:.0f}"


def _cells(v: VehicleSnapshot) -> tuple[str, ...]:
    n, e, d = v.position_ned_m
    return (v.vehicle_id, str(v.system_id), v.phase, v.mode, "yes" if v.armed else "no",
            _m(n), _m(e), _m(-d), _m(v.speed_m_s), str(v.neighbour_count),
            f"{100 * v.link_quality:.0f}%", _m(v.heartbeat_age_s), _age(v.telemetry_age_s),
            _rtt(v.rtt_s), str(v.rejected) if v.rejected else "-", vehicle_flags(v))


def _layout(rows: list[tuple[str, ...]], width: int | None) -> list[tuple[int, int, bool]]:
    """(column index, width, right) of the columns that fit in ``width`` characters."""
    cols = [(i, max([c.width, len(c.title)] + [len(r[i]) for r in rows]), c.right)
            for i, c in enumerate(_COLUMNS)]
    if width is not None:
        while len(cols) > 1 and sum(w for _, w, _ in cols) + 2 * (len(cols) - 1) > width:
            cols.remove(min(cols, key=lambda col: _COLUMNS[col[0]].keep))
    return cols


def _line(cells: tuple[str, ...], layout: list[tuple[int, int, bool]]) -> str:
    return "  ".join(cells[i].rjust(w) if right else cells[i].ljust(w)
                     for i, w, right in layout).rstrip()


def render(snap: SwarmSnapshot, mission_name: str = "", max_rows: int = 40,
           width: int | None = None) -> Text:
    """The live view: a header line and one fixed-width line per vehicle (trouble first).

    Plain formatted lines in one Text, not a rich Table: a Table measures every cell
    and costs about 1 ms per row to draw, which would stall the control loop. On a
    terminal narrower than the full table, the least useful columns are left out
    (system id, armed, heartbeat age, round trip, neighbours, ...), never the flags.
    """
    ordered = sorted(snap.vehicles, key=lambda v: (_trouble_rank(v), v.system_id))
    shown = ordered[:max_rows]
    rows = [_cells(v) for v in shown]
    layout = _layout(rows, width)
    lines: list[tuple[str, str]] = [
        (f"{mission_name}  {snap.elapsed_s:.1f} s  {snap.phase or '-'}  "
         f"waypoint {_waypoint(snap)}  compactness {snap.compactness_m:.1f} m  "
         f"{_counts(snap)}", "bold"),
        (_line(tuple(c.title for c in _COLUMNS), layout), "bold"),
    ]
    for v, cells in zip(shown, rows, strict=True):
        lines.append((_line(cells, layout),
                      "red" if v.crashed or v.lost else "yellow" if v.stale else ""))
    if len(ordered) > max_rows:
        lines.append((f"... and {len(ordered) - max_rows} more vehicles", "dim"))
    out = Text()
    for k, (line, style) in enumerate(lines):
        # cut here: rich wraps long lines even with no_wrap, which would scroll the view
        if width is not None and len(line) > width:
            line = line[: max(0, width - 1)] + "…"
        out.append(line.strip() if k == 0 and not mission_name else line, style=style)
        if k < len(lines) - 1:
            out.append("\n")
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
        size = self.console.size
        return render(snap, self.mission_name, max_rows=max(5, size.height - 4),
                      width=size.width)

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
