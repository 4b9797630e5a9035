"""System tier: the ``swarmctl fly --sitl`` command as a user runs it (subprocesses, real UDP)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from swarmctl.mission import read_yaml
from tests.system.harness import MISSIONS, free_port_block

pytestmark = [pytest.mark.system, pytest.mark.timeout(150)]


def _mission_file(tmp_path: Path, **changes) -> Path:
    doc = read_yaml(MISSIONS / "shared-port.yaml")
    port = free_port_block(1)
    doc["vehicles"][0]["url"] = f"udpin://127.0.0.1:{port}"
    doc["log"] = {"directory": str(tmp_path / "logs")}
    doc.update(changes)
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


def _fly(path: Path, summary: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "fly", str(path), "--sitl", "--no-view",
         "--summary", str(summary), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait_for_flocking(proc: subprocess.Popen[str]) -> list[str]:
    """Read the -v log until the flock phase starts (the vehicles are airborne then)."""
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "flocking with" in line:
            return lines
    raise AssertionError("flight ended before flocking: " + "".join(lines[-5:]))


def test_fly_sitl_completes_and_writes_summary_tlog_and_trace(tmp_path):
    path = _mission_file(tmp_path)
    summary = tmp_path / "summary.json"
    proc = _fly(path, summary)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "arrived 5/5" in out
    data = json.loads(summary.read_text())
    assert len(data["vehicles"]) == 5
    assert all(v["arrived"] for v in data["vehicles"])
    logs = tmp_path / "logs"
    tlogs = list(logs.glob("*.tlog"))
    assert len(tlogs) == 1 and tlogs[0].stat().st_size > 10_000
    assert list(logs.glob("*.trace.npz"))
    # The .tlog reads back with pymavlink: heartbeats from the vehicles, setpoints from us.
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlogs[0]))
    kinds = set()
    while (m := mlog.recv_match()) is not None:
        kinds.add((m.get_type(), m.get_srcSystem()))
    assert ("HEARTBEAT", 1) in kinds and ("SET_POSITION_TARGET_LOCAL_NED", 255) in kinds


def test_ctrl_c_lands_everyone_then_exits(tmp_path):
    path = _mission_file(
        tmp_path, waypoints=[{"name": "far", "north_m": 120.0, "east_m": 0.0}],
        geofence=None,
    )  # fmt: skip
    summary = tmp_path / "summary.json"
    proc = _fly(path, summary)
    time.sleep(9.0)  # somewhere in takeoff or flocking; either way Ctrl-C must land them
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=90)
    assert proc.returncode == 1, err  # stopped before the last waypoint
    assert "Ctrl-C" in err
    data = json.loads(summary.read_text())
    assert any("Ctrl-C" in n for n in data["notes"])
    assert not any(v["arrived"] for v in data["vehicles"])
    assert all(v["final_phase"] in ("landing", "landed") for v in data["vehicles"]), data["vehicles"]


def test_second_ctrl_c_exits_at_once(tmp_path):
    path = _mission_file(tmp_path)
    proc = _fly(path, tmp_path / "summary.json", "-v")
    _wait_for_flocking(proc)  # airborne: the first Ctrl-C starts a landing that takes seconds
    proc.send_signal(signal.SIGINT)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, err
    assert "interrupted twice" in err
