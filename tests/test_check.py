"""`swarmctl check`: summary and exit 0 for a valid mission, one error line and exit 2 otherwise."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from swarmctl.cli import main

REPO = Path(__file__).resolve().parents[1]

VALID = """
name: small
origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 400}
vehicles:
  - {id: a, url: "udpin://127.0.0.1:14540", system_id: 1}
  - {id: b, url: "udpin://127.0.0.1:14540", system_id: 2, autopilot: ardupilot, altitude_m: 14}
waypoints: [{north_m: 30, east_m: 0}]
geofence: {polygon: [[-50, -50], [50, -50], [50, 50], [-50, 50]], ceiling_m: 40}
mqtt: {port: 1884}
"""


def test_valid_mission_prints_summary_and_exits_0(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "small.yaml"
    path.write_text(VALID)
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "mission 'small' is valid" in out
    assert "2 (1 ardupilot, 1 px4) on 1 link(s), 1 shared" in out
    assert "2 layers 10-14 m" in out
    assert "ceiling 40 m" in out
    assert "127.0.0.1:1884" in out


def test_quiet_prints_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "small.yaml"
    path.write_text(VALID)
    assert main(["check", "-q", str(path)]) == 0
    assert capsys.readouterr().out == ""


def test_invalid_mission_is_one_line_and_exit_2(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(VALID.replace("system_id: 2", "system_id: 1"))
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0] == (f"swarmctl check: error: {path}: vehicles[1].system_id: system id 1 of "
                        "'b' is already used by 'a'; system ids must be unique in the swarm")


def test_real_cli_process_missing_file_no_traceback(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "check", str(tmp_path / "missing.yaml")],
        capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().endswith("missing.yaml: no such mission file")


def test_real_cli_process_on_the_demo_mission() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "check", str(REPO / "missions" / "demo.yaml")],
        capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "6 (6 px4)" in proc.stdout


def test_verbose_lists_vehicles_and_waypoints(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "small.yaml"
    path.write_text(VALID)
    assert main(["check", "-v", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [ln.split() for ln in lines if ln.startswith("  a ") or ln.startswith("  b ")]
    assert rows == [["a", "1", "px4", "10", "no", "udpin://127.0.0.1:14540"],
                    ["b", "2", "ardupilot", "14", "no", "udpin://127.0.0.1:14540"]]
    assert any(ln.split() == ["wp0", "30.0", "0.0", "5"] for ln in lines)
