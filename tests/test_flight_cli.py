"""``swarmctl fly`` user errors: one line on stderr, exit code 2, nothing flown or written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from swarmctl.mission import read_yaml

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmctl", "fly", *args, "--no-view"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip


def _write(tmp_path: Path, doc) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


def test_sitl_flag_without_a_sitl_section(tmp_path):
    doc = read_yaml(MISSIONS / "shared-port.yaml")
    del doc["sitl"]
    doc["log"] = {"directory": str(tmp_path / "logs")}
    r = _run(str(_write(tmp_path, doc)), "--sitl")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "sitl" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "logs").exists()


def test_sitl_needs_consecutive_ports_or_one_shared_port(tmp_path):
    doc = read_yaml(MISSIONS / "shared-port.yaml")
    doc["vehicles"] = [
        {"id": "a", "url": "udpin://127.0.0.1:30001", "system_id": 1},
        {"id": "b", "url": "udpin://127.0.0.1:30005", "system_id": 2},
    ]
    doc["log"] = {"directory": str(tmp_path / "logs")}
    r = _run(str(_write(tmp_path, doc)), "--sitl")
    assert r.returncode == 2
    assert "consecutive udpin ports" in r.stderr and "Traceback" not in r.stderr
    assert not list((tmp_path / "logs").glob("*.tlog"))


def test_invalid_mission_is_refused_before_flying(tmp_path):
    r = _run(str(tmp_path / "missing.yaml"))
    assert r.returncode == 2 and "no such mission file" in r.stderr
