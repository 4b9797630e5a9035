"""Terminal view (rich table on a terminal, plain lines otherwise) and the flight summary."""

from __future__ import annotations

import io
import json
import math
from datetime import UTC, datetime
from pathlib import Path

import pytest
from rich.console import Console

from swarmctl.errors import UserError
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.telemetry.summary import SummaryAccumulator
from swarmctl.telemetry.view import SwarmView, plain_line, render


def vehicle(i: int, *, north: float = 0.0, phase: str = "flock", age: float | None = 0.25,
            rtt: float | None = 0.48, **flags: bool) -> VehicleSnapshot:
    return VehicleSnapshot(vehicle_id=f"px4-{i}", system_id=i, phase=phase, mode="OFFBOARD",
                           armed=flags.pop("armed", True),
                           position_ned_m=(north, 3.0 * i, -10.0),
                           velocity_ned_m_s=(3.0, 4.0, 0.0), neighbour_count=2,
                           link_quality=0.97, heartbeat_age_s=0.2, telemetry_age_s=age,
                           rtt_s=rtt, **flags)


def swarm(t: float, vehicles: tuple[VehicleSnapshot, ...], *, wp: int = 0,
          compactness: float = 4.5) -> SwarmSnapshot:
    return SwarmSnapshot(time_s=t, elapsed_s=t, vehicles=vehicles, compactness_m=compactness,
                         waypoint_index=wp, waypoint_count=2, phase="flock")


def text_of(renderable: object, width: int = 160) -> str:
    console = Console(width=width, record=True, file=io.StringIO(), color_system=None)
    console.print(renderable)
    return console.export_text()


# --- view ----------------------------------------------------------------------------------


def test_render_shows_every_column_and_puts_trouble_first() -> None:
    snap = swarm(12.5, (vehicle(1), vehicle(2, stale=True), vehicle(3, lost=True)), wp=1)
    out = text_of(render(snap, "demo"))
    lines = out.splitlines()
    assert "demo" in lines[0] and "12.5 s" in lines[0] and "waypoint 2/2" in lines[0]
    assert "compactness 4.5 m" in lines[0] and "1 stale, 1 lost" in lines[0]
    for title in ("vehicle", "phase", "mode", "north m", "alt m", "m/s", "nbrs", "link", "flags"):
        assert title in lines[1]
    rows = [ln for ln in lines if ln.startswith("px4-")]
    assert [r.split()[0] for r in rows] == ["px4-3", "px4-2", "px4-1"]
    first = rows[2].split()
    # px4-1: north 0.0, east 3.0, alt 10.0, speed 5.0, 2 neighbours, 97 % link, heartbeat
    # 0.2 s old, newest position measured 0.25 s ago, TIMESYNC round trip 480 ms
    assert first[5:14] == ["0.0", "3.0", "10.0", "5.0", "2", "97%", "0.2", "0.25", "480"]
    assert "age s" in lines[1] and "rtt ms" in lines[1]


def test_render_shows_unknown_age_and_round_trip_as_dashes() -> None:
    out = text_of(render(swarm(1.0, (vehicle(1, age=None, rtt=None),))))
    row = next(ln for ln in out.splitlines() if ln.startswith("px4-1")).split()
    assert row[11:14] == ["0.2", "-", "-"]


def test_render_drops_the_least_useful_columns_on_a_narrow_terminal() -> None:
    snap = swarm(1.0, (vehicle(1), vehicle(2, lost=True)))
    wide = text_of(render(snap, width=200)).splitlines()
    narrow = text_of(render(snap, width=60), width=60).splitlines()
    assert "sys" in wide[1] and "hb s" in wide[1]
    titles = narrow[1].split()
    assert "sys" not in titles and "hb" not in titles and "arm" not in titles
    assert "rtt" not in titles  # the round trip goes before the telemetry age
    assert titles[0] == "vehicle" and titles[-1] == "flags"
    assert all(len(line) <= 60 for line in narrow[1:])
    assert narrow[2].split()[-1] == "lost"


def test_render_caps_rows_for_big_swarms() -> None:
    snap = swarm(1.0, tuple(vehicle(i) for i in range(1, 251)))
    out = text_of(render(snap, max_rows=10))
    assert sum(1 for ln in out.splitlines() if ln.startswith("px4-")) == 10
    assert "... and 240 more vehicles" in out


def test_plain_view_prints_periodic_lines_and_changes_when_not_a_tty() -> None:
    stream = io.StringIO()
    with SwarmView("demo", stream=stream, plain_interval_s=1.0) as view:
        assert not view.live, "a StringIO is not a terminal"
        for k in range(41):  # 2 s at 20 Hz
            t = 0.05 * k
            v2 = vehicle(2, stale=t >= 1.5)
            view.update(swarm(t, (vehicle(1, phase="flock" if t < 0.5 else "land"), v2)))
    lines = stream.getvalue().splitlines()
    status = [ln for ln in lines if ln.startswith("demo t=")]
    assert len(status) == 3  # t = 0, 1, 2 s
    assert "compactness 4.5 m" in status[0] and "2 vehicles" in status[0]
    assert any("px4-1: phase flock -> land" in ln for ln in lines)
    assert any("px4-2: flags - -> stale" in ln for ln in lines)
    assert "\x1b[" not in stream.getvalue(), "no escape codes in plain output"


def test_live_view_on_a_terminal_redraws_at_most_refresh_hz() -> None:
    stream = io.StringIO()
    console = Console(file=stream, force_terminal=True, width=150, height=30)
    with SwarmView("demo", console=console, refresh_hz=2.0) as view:
        assert view.live
        for k in range(21):  # 1 s at 20 Hz -> 3 draws (0, 0.5, 1.0)
            view.update(swarm(0.05 * k, (vehicle(1, north=float(k)),)))
    out = stream.getvalue()
    assert out.count("compactness") == 4  # + the final draw on close
    assert "20.0" in out  # the last north position made it to the screen


def test_plain_line_without_waypoints() -> None:
    snap = SwarmSnapshot(time_s=0.0, elapsed_s=0.0, vehicles=(vehicle(1, phase="arm"),))
    assert "wp -" in plain_line(snap) and "[arm:1]" in plain_line(snap)


# --- summary -------------------------------------------------------------------------------


def test_summary_counts_arrivals_crashes_losses_and_figures(tmp_path: Path) -> None:
    acc = SummaryAccumulator("demo", datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC))
    acc.observe(swarm(0.0, (vehicle(1, age=0.2, rtt=0.4), vehicle(2), vehicle(3, age=None, rtt=None)),
                      compactness=4.0))
    # px4-2 comes within 1.2 m of px4-1 (at east 3.0) while px4-3 is lost
    close = VehicleSnapshot("px4-2", 2, "flock", "OFFBOARD", True, (0.0, 4.2, -10.0),
                            (0.0, 0.0, 0.0))
    acc.observe(swarm(1.0, (vehicle(1), close, vehicle(3, lost=True)), compactness=6.0))
    acc.observe(swarm(2.0, (vehicle(1, arrived=True), vehicle(2, crashed=True),
                            vehicle(3, lost=True, phase="hold")), wp=1, compactness=8.0))
    s = acc.finish(timing={"jitter_p50_s": 0.0004, "jitter_p99_s": 0.0021,
                           "compute_p99_s": 0.001},
                   vehicle_notes={"px4-3": "telemetry 5.0 s old"})
    assert s.arrived == ("px4-1",) and s.crashed == ("px4-2",) and s.lost == ("px4-3",)
    assert not s.success
    assert s.vehicles[2].first_lost_s == 1.0 and s.vehicles[2].final_phase == "hold"
    # crashed and lost vehicles do not count as flying: t=2 s has one flyer, so no figures
    assert s.mean_compactness_m == pytest.approx(5.0)  # (4 + 6) / 2
    assert s.min_separation_m == pytest.approx(1.2)
    assert s.waypoints_reached == 2 and s.duration_s == 2.0

    d = json.loads(s.write_json(tmp_path / "out" / "summary.json").read_text())
    assert d["arrived_count"] == 1 and d["crashed"] == ["px4-2"] and d["lost"] == ["px4-3"]
    assert d["started_utc"] == "2026-01-02T03:04:05Z"
    assert d["vehicles"][2]["outcome"] == "lost"
    assert d["vehicles"][2]["note"] == "telemetry 5.0 s old"
    assert d["timing"]["jitter_p99_s"] == 0.0021
    # telemetry age and round trip per vehicle (px4-1: 0.2 s then 0.25 s twice, round trips
    # 0.4 s then 0.48 s twice); px4-3 unknown at first, then known while lost
    assert d["vehicles"][0]["telemetry_age_median_s"] == 0.25
    assert d["vehicles"][0]["telemetry_age_max_s"] == 0.25
    assert d["vehicles"][0]["rtt_median_s"] == 0.48 and d["vehicles"][0]["rtt_max_s"] == 0.48
    assert d["vehicles"][2]["telemetry_age_median_s"] == 0.25
    assert s.vehicles[0].rtt_median_s == pytest.approx(0.48)

    text = s.text()
    assert "arrived 1/3, crashed 1 (px4-2), lost 1 (px4-3)" in text
    assert "mean compactness 5.0 m, min separation 1.20 m" in text
    assert "jitter p50 0.40 ms, p99 2.10 ms" in text
    assert "telemetry age: median 0.25 s, max 0.25 s (px4-1)" in text
    assert "TIMESYNC round trip: median 480 ms, max 480 ms (px4-1)" in text
    assert "px4-3: lost, ended in hold (telemetry 5.0 s old)" in text


def test_controller_figures_override_observed_ones() -> None:
    acc = SummaryAccumulator("x")
    acc.observe(swarm(0.0, (vehicle(1, arrived=True), vehicle(2, arrived=True))))
    s = acc.finish(duration_s=42.0, mean_compactness_m=7.5, min_separation_m=1.25)
    assert (s.duration_s, s.mean_compactness_m, s.min_separation_m) == (42.0, 7.5, 1.25)
    assert s.success and "NOT" not in s.text()


def test_summary_of_a_lone_vehicle_is_valid_json_without_nan() -> None:
    acc = SummaryAccumulator("solo")
    acc.observe(swarm(0.0, (vehicle(1),)))
    s = acc.finish()
    assert math.isnan(s.mean_compactness_m) and math.isinf(s.min_separation_m)
    d = json.loads(s.to_json())  # strict JSON: NaN/inf would not parse as null
    assert d["mean_compactness_m"] is None and d["min_separation_m"] is None
    assert "mean compactness -, min separation -" in s.text()


def test_summary_write_failure_is_one_user_error(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    s = SummaryAccumulator("x").finish()
    with pytest.raises(UserError, match="cannot write the summary"):
        s.write_json(tmp_path / "f" / "s.json")


def test_pairs_closer_than_the_mission_minimum_are_reported_as_conflicts() -> None:
    acc = SummaryAccumulator("x", conflict_distance_m=1.5)
    near = VehicleSnapshot("px4-2", 2, "flock", "OFFBOARD", True, (0.0, 4.0, -10.0),
                           (0.0, 0.0, 0.0))
    nearer = VehicleSnapshot("px4-2", 2, "flock", "OFFBOARD", True, (0.0, 3.8, -10.0),
                             (0.0, 0.0, 0.0))
    grounded = VehicleSnapshot("px4-3", 3, "flock", "OFFBOARD", False, (0.0, 3.1, -10.0),
                               (0.0, 0.0, 0.0))
    acc.observe(swarm(0.0, (vehicle(1), vehicle(2))))     # 3 m apart: fine
    acc.observe(swarm(1.0, (vehicle(1), near, grounded)))  # px4-1 at east 3.0: 1.0 m
    acc.observe(swarm(2.0, (vehicle(1), nearer, grounded)))  # 0.8 m; px4-3 is disarmed
    s = acc.finish()
    assert [c[:2] for c in s.conflicts] == [("px4-1", "px4-2")]
    assert s.conflicts[0][2] == pytest.approx(0.8)
    assert "separation conflicts: 1 pair(s) closer than 1.5 m (px4-1/px4-2 0.80 m)" in s.text()
    d = json.loads(s.to_json())
    assert d["conflicts"] == [{"vehicles": ["px4-1", "px4-2"], "closest_m": pytest.approx(0.8)}]
    assert SummaryAccumulator("y").finish().conflicts == ()
