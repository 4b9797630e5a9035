"""Safe exits: the summary is written first and atomically; every other log is best-effort.

Full disks are real here: a log file symlinked to /dev/full (every write: ENOSPC), or a
tlog whose descriptor is pointed at /dev/full mid-flight (the disk filling up under it).
The flights go through FlightTelemetry as ``swarmctl fly`` uses it.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import socket
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from swarmctl.errors import UserError
from swarmctl.link.network import Network
from swarmctl.mission import parse_mission
from swarmctl.telemetry.session import FlightTelemetry
from swarmctl.telemetry.summary import SummaryAccumulator
from swarmctl.trace import Trace
from tests.telemetry.test_recorder import T0, _free_udp_port, _ticks, encoder, heartbeat, read_tlog
from tests.telemetry.test_session import mission_dict, read_json
from tests.telemetry.test_view_summary import swarm, vehicle

STARTED = datetime(2026, 1, 1, tzinfo=UTC)
ENOSPC = os.strerror(28)  # "No space left on device"

pytestmark = pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")


def _stem(log_dir: Path) -> Path:
    return log_dir / "wired-20260101-000000"


def _arrive(telemetry: FlightTelemetry, t: float) -> None:
    telemetry.update(swarm(t, tuple(vehicle(i, arrived=True) for i in range(1, 5))))


def _refusing(path: Path) -> Path:
    """``path`` refuses every write (ENOSPC), as a file on a full disk does."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to("/dev/full")
    return path


def _complete(data: dict[str, Any]) -> None:
    """A whole summary of the 4-vehicle flight where everyone arrived."""
    assert data["mission"] == "wired" and data["success"] is True
    assert data["arrived_count"] == data["vehicle_count"] == 4
    assert [v["vehicle_id"] for v in data["vehicles"]] == ["px4-1", "px4-2", "px4-3", "px4-4"]
    assert data["duration_s"] == 9.5


def _errors(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


async def test_a_trace_on_a_full_disk_loses_neither_summary_nor_outcome(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    logs = tmp_path / "logs"
    trace_path = _refusing(Path(f"{_stem(logs)}.trace.npz"))
    copy = tmp_path / "copy" / "summary.json"
    out = io.StringIO()
    network, loop = SimpleNamespace(taps=[]), SimpleNamespace(tick_hooks=[])
    async with FlightTelemetry(parse_mission(mission_dict(logs, None)), stream=out,
                               summary_path=copy, view=False, started=STARTED) as telemetry:
        telemetry.attach(network=network, loop=loop)
        assert telemetry.trace is not None
        summary_first: list[bool] = []
        save = telemetry.trace.save

        def spy(path: str | Path) -> Path:
            summary_first.append(Path(f"{_stem(logs)}.summary.json").exists() and copy.exists())
            return save(path)

        telemetry.trace.save = spy  # type: ignore[method-assign]
        for k, tick in enumerate(_ticks(5)):
            network.taps[0]("in", heartbeat(encoder(1)), T0 + k)
            loop.tick_hooks[0](tick)
            _arrive(telemetry, tick.time_s)
        summary = telemetry.finish(duration_s=9.5)  # must not raise
    assert summary_first == [True], "the summaries are on disk before the trace is written"
    assert summary.success
    [error] = summary.log_errors
    assert str(trace_path) in error and "cannot write the trace" in error and ENOSPC in error
    for path in (Path(f"{_stem(logs)}.summary.json"), copy):
        data = read_json(path)
        _complete(data)
        assert data["log_errors"] == [error], "rewritten once the trace failed"
    assert _errors(caplog) == [error], "one line on the log naming the file and the error"
    assert len(read_tlog(_stem(logs).with_suffix(".tlog"))) == 5, "the tlog is unaffected"
    text = out.getvalue()
    assert f"log error: {error}" in text
    files = text.split("files: ")[1]
    assert "summary.json" in files and ".tlog" in files and "trace.npz" not in files
    assert not list(logs.glob(".*.tmp")) and not list(copy.parent.glob(".*.tmp"))


async def test_a_tlog_filling_up_mid_flight_stops_only_the_tlog(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Over a real UDP link: the disk fills while frames flow in and out; the network goes on."""
    logs = tmp_path / "logs"
    port = _free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    mav = encoder(4)
    loop = SimpleNamespace(tick_hooks=[])
    try:
        async with FlightTelemetry(parse_mission(mission_dict(logs, None)), stream=io.StringIO(),
                                   view=False, started=STARTED) as telemetry:
            async with Network(heartbeat_hz=1.0) as net:
                telemetry.attach(network=net, loop=loop)
                await net.open(f"udpin://127.0.0.1:{port}")
                tlog = telemetry.tlog
                assert tlog is not None
                sock.sendto(heartbeat(mav), ("127.0.0.1", port))
                async with asyncio.timeout(5):
                    while 4 not in net.vehicles:  # noqa: ASYNC110 - no event for arrival
                        await asyncio.sleep(0.01)
                assert tlog.frames >= 1  # the first frame is flushed at once
                # the disk fills up: the tlog's descriptor now refuses every byte (ENOSPC)
                full = os.open("/dev/full", os.O_WRONLY)
                try:
                    os.dup2(full, tlog._file.fileno())  # type: ignore[union-attr]
                finally:
                    os.close(full)
                async with asyncio.timeout(10):
                    while not tlog.failed:  # the next flush, about a second of traffic later
                        sock.sendto(heartbeat(mav), ("127.0.0.1", port))
                        assert net.send_velocity_ned(4, (1.0, 0.0, 0.0))  # out: the tap again
                        await asyncio.sleep(0.02)
                frames = tlog.frames
                received = net.vehicles[4].stats.received
                for _ in range(20):  # the link goes on: heard, sent, nothing more recorded
                    sock.sendto(heartbeat(mav), ("127.0.0.1", port))
                    assert net.send_velocity_ned(4, (1.0, 0.0, 0.0))
                    await asyncio.sleep(0.01)
                async with asyncio.timeout(5):
                    while net.vehicles[4].stats.received < received + 20:  # noqa: ASYNC110
                        await asyncio.sleep(0.01)
                assert tlog.frames == frames
            for tick in _ticks(3):
                loop.tick_hooks[0](tick)
            _arrive(telemetry, 1.0)
            summary = telemetry.finish(duration_s=9.5, print_summary=False)
    finally:
        sock.close()
    errors = _errors(caplog)
    assert len(errors) == 1, errors  # reported once, not once per frame
    assert str(tlog.path) in errors[0] and "cannot write the tlog" in errors[0] and ENOSPC in errors[0]
    assert summary.success and summary.log_errors == (tlog.error,)
    data = read_json(Path(f"{_stem(logs)}.summary.json"))
    _complete(data)
    assert data["log_errors"] == [tlog.error], "known before the summary: written with it"
    assert Trace.load(Path(f"{_stem(logs)}.trace.npz")).ticks == 3
    assert read_tlog(tlog.path)[0].get_type() == "HEARTBEAT", "what was flushed before stays"
    assert tlog.path not in telemetry.written_files()


async def test_a_summary_copy_that_cannot_be_written_is_listed_in_the_summary(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    logs = tmp_path / "logs"
    (tmp_path / "file").write_text("")
    copy = tmp_path / "file" / "summary.json"  # under a regular file: cannot exist
    async with FlightTelemetry(parse_mission(mission_dict(logs, None)), stream=io.StringIO(),
                               summary_path=copy, view=False, started=STARTED) as telemetry:
        _arrive(telemetry, 1.0)
        summary = telemetry.finish(duration_s=9.5, print_summary=False)
    [error] = summary.log_errors
    assert str(copy) in error and "cannot write the summary" in error
    assert _errors(caplog) == [error]
    data = read_json(Path(f"{_stem(logs)}.summary.json"))
    _complete(data)
    assert data["log_errors"] == [error]


async def test_with_every_log_failing_the_flight_still_ends_with_its_summary_on_screen(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    logs = tmp_path / "logs"
    for suffix in (".tlog", ".trace.npz"):
        _refusing(Path(f"{_stem(logs)}{suffix}"))
    # a directory in the summary's place: no file replaces it, even for root
    os.mkdir(f"{_stem(logs)}.summary.json")
    out = io.StringIO()
    network, loop = SimpleNamespace(taps=[]), SimpleNamespace(tick_hooks=[])
    async with FlightTelemetry(parse_mission(mission_dict(logs, None)), stream=out,
                               view=False, started=STARTED) as telemetry:
        telemetry.attach(network=network, loop=loop)
        for k, tick in enumerate(_ticks(3)):
            network.taps[0]("in", heartbeat(encoder(1)), T0 + k)  # the first write fails
            loop.tick_hooks[0](tick)
        _arrive(telemetry, 1.0)
        summary = telemetry.finish(duration_s=9.5)
    kinds = [e.split("cannot write the ")[1].split(":")[0] for e in summary.log_errors]
    assert kinds == ["tlog", "summary", "trace"]  # in the order they happened
    assert _errors(caplog) == list(summary.log_errors)
    assert summary.success and "arrived 4/4" in out.getvalue()
    assert "files:" not in out.getvalue()
    assert not [p for p in logs.iterdir() if p.name.endswith(".tmp")]


# --- atomic summary ------------------------------------------------------------------------


def _summary(name: str) -> Any:
    acc = SummaryAccumulator(name)
    acc.observe(swarm(0.0, (vehicle(1, arrived=True),)))
    return acc.finish(duration_s=1.0)


def test_a_failed_summary_write_leaves_the_old_file_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "s.json"
    _summary("old").write_json(path)
    before = path.read_bytes()

    def broken_fsync(fd: int) -> None:
        raise OSError(5, os.strerror(5))  # EIO after the new content went to the temp file

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(UserError, match="cannot write the summary"):
        _summary("new").write_json(path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["s.json"], "no temporary file left behind"


@pytest.mark.parametrize("crash_in", ["write", "fsync", "replace"])
def test_a_crash_while_writing_the_summary_leaves_the_old_file_whole(
        tmp_path: Path, crash_in: str) -> None:
    """The process dies (os._exit: no cleanup) half-way through the temp file, before its
    fsync, or before the rename: the summary on disk is the old one, whole."""
    path = tmp_path / "s.json"
    _summary("old").write_json(path)
    before = path.read_bytes()
    script = f"""
import os, sys
import swarmctl.telemetry.atomic as atomic
from tests.telemetry.test_safe_exit import _summary
crash_in = {crash_in!r}
if crash_in == "write":
    real_fdopen = os.fdopen
    class HalfFile:
        def __init__(self, f): self.f = f
        def __enter__(self): return self
        def __exit__(self, *exc): self.f.close()
        def write(self, data):
            self.f.write(data[: len(data) // 2]); self.f.flush(); os._exit(9)
    atomic.os.fdopen = lambda fd, mode: HalfFile(real_fdopen(fd, mode))
elif crash_in == "fsync":
    atomic.os.fsync = lambda fd: os._exit(9)
else:
    atomic.os.replace = lambda a, b: os._exit(9)
_summary("new").write_json(sys.argv[1])
"""
    proc = subprocess.run([sys.executable, "-c", script, str(path)], cwd=Path(__file__).parents[2],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 9, proc.stderr
    assert path.read_bytes() == before
    assert json.loads(before)["mission"] == "old"
    leftovers = [p for p in os.listdir(tmp_path) if p != "s.json"]
    assert all(p.startswith(".s.json.") and p.endswith(".tmp") for p in leftovers), leftovers
    _summary("newer").write_json(path)  # the next write is not disturbed by a leftover
    assert read_json(path)["mission"] == "newer"
