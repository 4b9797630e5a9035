"""Ground truth and crash events as JSON lines (the subprocess-friendly log)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from sitl_sim.truthlog import TruthLog
from tests.sitl.client import fly_up
from tests.sitl.conftest import Factory, config


async def test_crash_events_and_snapshots_are_logged(make_sim: Factory, tmp_path: Path) -> None:
    sim, client = await make_sim(
        config(vehicles=2, flavour="ardupilot", starts=[(0.0, 0.0, 0.0), (0.0, 12.0, 0.0)])
    )
    p1, p2 = sim.vehicle_ports
    path = tmp_path / "truth.jsonl"
    with TruthLog(sim, path) as log:
        log.snapshot()
        await fly_up(sim, client, 1, port=p1)
        await fly_up(sim, client, 2, port=p2)
        for _ in range(60):
            client.velocity(1, 0.0, 3.0, 0.0, port=p1)
            client.velocity(2, 0.0, -3.0, 0.0, port=p2)
            await sim.advance(0.1)
    records = [json.loads(line) for line in path.read_text().splitlines()]
    crashes = [r for r in records if r.get("event") == "crash"]
    assert sorted(r["system_id"] for r in crashes) == [1, 2]
    assert {r["cause"] for r in crashes} == {"vehicle 1", "vehicle 2"}
    first, last = records[0]["truth"], records[-1]["truth"]
    assert [v["system_id"] for v in first] == [1, 2]
    assert first[1]["position_ned_m"] == [0.0, 12.0, 0.0]
    assert all(v["crashed"] for v in last)


def test_cli_writes_the_log(tmp_path: Path) -> None:
    path = tmp_path / "run.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_sim", "-n", "2", "--base-port", "0", "--speedup", "10",
         "--log", str(path), "--log-rate", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert proc.stdout is not None
    for _ in range(3):
        proc.stdout.readline()  # banner, then "ready"
    # wait for a few snapshots (sim time runs 10x)
    while not path.exists() or path.read_text().count("\n") < 4:
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=10)
    assert proc.returncode == 0
    records = [json.loads(line) for line in path.read_text().splitlines()]
    times = [r["t"] for r in records if "truth" in r]
    assert len(times) >= 4 and times == sorted(times)
    assert [v["system_id"] for v in records[0]["truth"]] == [1, 2]
