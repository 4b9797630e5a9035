"""bench/fault_matrix_fast.py: the fault matrix's fast-time cells (a few, short)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from bench.fault_matrix import CELLS, GPS_CORRELATION_S, Cell, main
from bench.fault_matrix_fast import FastRow, fast_spec, fast_table, run_fast_cells

BY_NAME = {c.name: c for c in CELLS}
SHORT = ("procedure.frame_cap=250",)  # 25 s episodes


@pytest.fixture(scope="module")
def rows() -> list[FastRow]:
    cells = [BY_NAME["baseline"], BY_NAME["lat1000"]]
    return run_fast_cells(cells, ("adaptive", "conventional"), episodes=3, workers=1, overrides=SHORT)


def test_a_cell_puts_its_whole_condition_on_the_scenario() -> None:
    spec = fast_spec(BY_NAME["worst"], episodes=7)
    assert spec.name == "fault-matrix" and spec.episodes == 7 and spec.units == "m"
    assert (spec.link.latency_ms, spec.link.jitter_ms, spec.link.loss, spec.link.commands) == (
        500.0, 800.0, 0.3, True)  # fmt: skip
    assert (spec.sensing.gps_noise_m, spec.sensing.gps_correlation_s) == (2.0, GPS_CORRELATION_S)
    assert spec.dynamics.wind == (5.0, 0.0) and spec.guard.enabled
    plain = fast_spec(BY_NAME["baseline"], guard=False)
    assert not plain.degraded  # the clean cell with the guard off is the scenario as shipped


def test_rows_cover_every_cell_and_scheme(rows: list[FastRow]) -> None:
    assert [(r.cell, r.scheme) for r in rows] == [
        ("baseline", "adaptive"), ("baseline", "conventional"),
        ("lat1000", "adaptive"), ("lat1000", "conventional")]  # fmt: skip
    for r in rows:
        assert r.min_separation_required_m == 2.0
        for f in (r.guard_on, r.guard_off):
            assert f is not None and f.episodes == 3 and f.drones == 10
            assert 0 <= f.arrived <= 30 and 0 <= f.capped <= 3
            assert 0 < f.duration_median_s <= f.duration_max_s <= 25.0
            assert f.crashed == f.crashed_drone + f.crashed_obstacle
        assert r.guard_off is not None and r.guard_off.guard_interventions == 0
        assert r.guard_on.guard_interventions > 0
        d = r.to_dict()
        assert d["safe"] == r.safe and set(d["guard_on"]) >= {"crashed_drone", "min_separation_m", "arrived"}


def test_the_guard_keeps_separation_where_latency_breaks_it(rows: list[FastRow]) -> None:
    slow = [r for r in rows if r.cell == "lat1000"]
    for r in slow:
        assert r.guard_off is not None
        assert r.guard_on.crashed == 0 and r.safe
        assert r.guard_on.min_separation_m >= r.min_separation_required_m
        assert r.guard_off.crashed >= r.guard_on.crashed
    # 1 s one-way with the guard off: drones collide in these episodes (8 drones when written).
    assert sum(r.guard_off.crashed for r in slow if r.guard_off is not None) > 0
    assert min(r.guard_on.min_separation_m for r in slow) > min(
        r.guard_off.min_separation_m for r in slow if r.guard_off is not None)  # fmt: skip


def test_table_has_a_line_per_row_and_marks_failures(rows: list[FastRow]) -> None:
    lines = fast_table(rows).splitlines()
    assert len(lines) == 2 + len(rows)
    assert lines[0].startswith("| cell | condition | scheme |") and "guard off" in lines[0]
    assert all(line.count("|") == lines[0].count("|") for line in lines)
    assert "**" not in "".join(lines)  # every row safe: nothing in bold
    bad = replace(rows[0].guard_on, crashed_drone=2, min_separation_m=1.5)
    failing = replace(rows[0], guard_on=bad, guard_off=None)
    assert not failing.safe
    line = fast_table([failing]).splitlines()[2]
    assert "**2 / 0**" in line and "**1.50 m**" in line and "guard off" not in fast_table([failing])
    empty = replace(bad, crashed_drone=0, min_separation_m=math.inf)  # no pair ever checked
    assert "| - |" in fast_table([replace(failing, guard_on=empty)])


def test_command_line_rejects_unknown_cells_and_runs_fast_only(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--fast-only", "--cells", "nope"]) == 2
    assert main(["--fast-only", "--cells", "baseline", "--schemes", "adaptive", "--episodes", "1",
                 "--workers", "1", "--no-guard-off", "--fast-set", SHORT[0]]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "| baseline |" in out and "fast time: 1 rows x 1 episodes" in out
    assert Cell("x").describe().startswith("0 ms")


def test_doc_option_writes_the_fast_block(tmp_path: Path) -> None:
    doc = tmp_path / "page.md"
    block = "<!-- fault-matrix:fast -->\nold\n<!-- /fault-matrix:fast -->\n"
    doc.write_text(f"intro\n{block}rest\n", encoding="utf-8")
    assert main(["--fast-only", "--cells", "baseline", "--schemes", "adaptive", "--episodes", "1",
                 "--workers", "1", "--no-guard-off", "--fast-set", SHORT[0],
                 "--doc", str(doc)]) == 0  # fmt: skip
    text = doc.read_text(encoding="utf-8")
    assert "old" not in text and "| baseline |" in text
    assert text.startswith("intro\n") and text.endswith("rest\n")
