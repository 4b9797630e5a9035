"""Bounded memory on long flights (issue 11, item 4): streaming tick statistics, the trace
streamed to disk in chunks, and a recorder that stops (and says so) when the disk is full.

No timing assertions: memory is measured by tracemalloc and by the recorder's buffers.
"""

from __future__ import annotations

import errno
import io
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
import tracemalloc
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import swarmctl.telemetry.recorder as recorder_module
from swarmctl.control import TickTiming
from swarmctl.errors import UserError
from swarmctl.flocking import RULES
from swarmctl.mission import parse_mission
from swarmctl.stats import StreamingQuantiles, TickSeries
from swarmctl.telemetry.recorder import TraceRecorder
from swarmctl.telemetry.session import FlightTelemetry
from swarmctl.trace import Trace
from tests.telemetry.test_session import mission_dict, read_json
from tests.telemetry.test_view_summary import swarm, vehicle

ENOSPC = os.strerror(errno.ENOSPC)
REPO = Path(__file__).resolve().parents[2]

# --- streaming quantiles -----------------------------------------------------------------


def _datasets() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(11)
    n = 100_000
    return {
        # tick compute times: a log-normal body around 2 ms with a heavy tail
        "lognormal": rng.lognormal(np.log(2e-3), 0.6, n),
        # jitter: mostly tens of microseconds, some ms-long stalls, exact zeros
        "jitter": np.where(rng.random(n) < 0.02, rng.exponential(5e-3, n),
                           rng.exponential(5e-5, n)) * (rng.random(n) > 0.05),
        "uniform": rng.uniform(0.0, 0.05, n),
        "two_values": rng.choice([0.003, 0.123], n, p=[0.97, 0.03]),
        "short": rng.exponential(1e-3, 7),
    }


QS = (0.0, 0.001, 0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999, 1.0)


@pytest.mark.parametrize("name", list(_datasets()))
@pytest.mark.parametrize("accuracy", [0.005, 0.02])
def test_streaming_quantiles_match_numpy_within_the_relative_accuracy(name: str, accuracy: float) -> None:
    """Stated tolerance: |estimate - numpy.percentile| <= accuracy x numpy's value, for values
    above the sketch's 1 ns floor (below it, within 1 ns), for every quantile; max exact."""
    data = _datasets()[name]
    sketch = StreamingQuantiles(accuracy)
    for x in data.tolist():
        sketch.add(x)
    assert sketch.count == data.size and sketch.max == data.max() and sketch.min == data.min()
    assert sketch.mean() == pytest.approx(data.mean(), rel=1e-9)
    for q in QS:
        exact = float(np.percentile(data, 100 * q))
        got = sketch.quantile(q)
        assert abs(got - exact) <= accuracy * abs(exact) + sketch.min_value, (q, got, exact)


def test_streaming_quantiles_memory_does_not_depend_on_the_stream() -> None:
    sketch = StreamingQuantiles()
    bins = sketch.bins
    for x in np.random.default_rng(1).exponential(1e-3, 50_000).tolist():
        sketch.add(x)
    assert sketch.bins == bins == len(sketch._counts) < 3000
    assert np.isnan(StreamingQuantiles().quantile(0.5))
    with pytest.raises(ValueError):
        sketch.quantile(1.5)


def test_tick_series_is_exact_while_short_and_bounded_when_long() -> None:
    s = TickSeries(capacity=1000)
    rng = np.random.default_rng(3)
    first = rng.lognormal(-6.0, 0.5, 800)
    for x in first.tolist():
        s.append(x)
    assert len(s) == 800 and list(s) == first.tolist()
    assert s.quantile(0.99) == np.percentile(first, 99)  # exact while every value is held
    assert s[100:103] == first[100:103].tolist() and s[-1] == first[-1]
    more = rng.lognormal(-6.0, 0.5, 49_200)
    for x in more.tolist():
        s.append(x)
    everything = np.concatenate([first, more])
    assert len(s) == 50_000 and s.held == 1000 and s._ring.shape == (1000,)
    assert list(s) == everything[-1000:].tolist()
    assert s[49_990:] == everything[49_990:].tolist(), "absolute positions, as in a list"
    with pytest.raises(IndexError):
        s[100:200]  # long gone from the ring
    assert s.max == everything.max() and s.mean() == pytest.approx(everything.mean())
    for q in (0.5, 0.99):
        assert s.quantile(q) == pytest.approx(np.percentile(everything, 100 * q), rel=0.005)


def test_tick_timing_summary_reports_the_same_figures_in_bounded_memory() -> None:
    timing = TickTiming()
    rng = np.random.default_rng(5)
    jitter = rng.exponential(3e-4, 30_000)
    compute = rng.lognormal(np.log(2.5e-3), 0.4, 30_000)
    for j, c in zip(jitter.tolist(), compute.tolist(), strict=True):
        timing.jitter_s.append(j)
        timing.compute_s.append(c)
        timing.period_s.append(0.05 + j)
    out = timing.summary()
    assert set(out) == {"ticks", "period_mean_s", "jitter_p50_s", "jitter_p99_s", "jitter_max_s",
                        "compute_p50_s", "compute_p99_s", "overruns"}
    assert out["ticks"] == 30_000 and out["jitter_max_s"] == jitter.max()
    assert out["period_mean_s"] == pytest.approx(0.05 + jitter.mean())
    for key, data, q in (("jitter_p50_s", jitter, 50), ("jitter_p99_s", jitter, 99),
                         ("compute_p50_s", compute, 50), ("compute_p99_s", compute, 99)):
        assert out[key] == pytest.approx(np.percentile(data, q), rel=0.005), key
    assert all(s.held <= s.capacity for s in (timing.jitter_s, timing.period_s, timing.compute_s))
    empty = TickTiming().summary()
    assert empty["ticks"] == 0 and all(np.isnan(empty[k]) for k in ("jitter_p99_s", "jitter_max_s"))


# --- the trace, streamed ---------------------------------------------------------------------


def _synthetic(n: int) -> tuple[SimpleNamespace, SimpleNamespace]:
    """One tick's record (reused with a new time: the test allocates nothing per tick)."""
    rng = np.random.default_rng(7)
    out = SimpleNamespace(weights={r: rng.random(n) for r in RULES},
                          vectors={r: rng.normal(size=(n, 2)) for r in RULES})
    rec = SimpleNamespace(time_s=0.0, position_ned_m=rng.normal(size=(n, 3)),
                          velocity_ned_m_s=rng.normal(size=(n, 3)), active=np.ones(n, dtype=bool),
                          output=out, target_ne_m=np.array([100.0, 0.0]))
    return rec, out


def test_the_recorders_memory_does_not_grow_with_ticks(tmp_path: Path) -> None:
    """10 vehicles, 64 KiB chunks: 6 000 ticks (12 MB of records) go to the file while the
    memory traced after 1 000 ticks and after 6 000 differs by the recorder's chunk buffers
    (at most ``buffers`` of them, allocated as the writer needs them) and less than one chunk
    more (the writer's state)."""
    n, chunk = 10, 64 * 1024
    rec = TraceRecorder([f"v{i}" for i in range(n)], path=tmp_path / "long.trace.npz",
                        chunk_bytes=chunk, drop_when_behind=False)
    tick, _ = _synthetic(n)
    tracemalloc.start()
    try:
        for k in range(6000):
            tick.time_s = 0.05 * k
            rec.on_tick(tick)
            if k == 999:
                early, _ = tracemalloc.get_traced_memory()
                early_chunks = rec.memory_bytes
        late, _ = tracemalloc.get_traced_memory()
        late_chunks = rec.memory_bytes
    finally:
        tracemalloc.stop()
    row = rec._dtype.itemsize  # type: ignore[union-attr]
    assert 6000 * row > 12_000_000, "the flight's records, for scale"
    # What else may differ: the writer thread's compressor state and the piece it is writing
    # (under load it is caught mid-chunk), bounded by one chunk: against 10 MB of records.
    assert late - early - (late_chunks - early_chunks) < chunk, (early, late, early_chunks, late_chunks)
    assert late_chunks <= rec.max_buffers * chunk, "at most `buffers` chunks held"
    rec.save(tmp_path / "long.trace.npz")
    with np.load(tmp_path / "long.trace.npz") as z:
        assert int(z["tick_count"]) == 6000 and int(z["format_version"]) == 2
    tr = Trace.load(tmp_path / "long.trace.npz")
    assert tr.ticks == 6000 and tr.time_s[-1] == pytest.approx(0.05 * 5999)
    assert np.all(np.diff(tr.time_s) > 0)
    assert np.array_equal(tr.position[4321], tick.position_ned_m)
    assert np.array_equal(tr.vectors["cohesion"][17, :, :2], tick.output.vectors["cohesion"])
    assert not tr.vectors["cohesion"][..., 2].any() and tr.target[0] == pytest.approx([100, 0, 0])


def test_a_streamed_trace_reads_with_numpy_alone(tmp_path: Path) -> None:
    """The recipe of swarmctl/trace.py's docstring, without swarmctl."""
    rec = TraceRecorder(("a", "b", "c"), path=tmp_path / "t.trace.npz", chunk_bytes=2000,
                        drop_when_behind=False)
    tick, _ = _synthetic(3)
    for k in range(10):
        tick.time_s = float(k)
        rec(tick)
    rec.save(tmp_path / "t.trace.npz")
    with np.load(tmp_path / "t.trace.npz") as z:
        ticks = np.frombuffer(z["ticks"], dtype=z["tick_dtype"].dtype)
        assert ticks["position"].shape == (10, 3, 3) and list(z["vehicle_ids"]) == ["a", "b", "c"]
        assert ticks["time_s"].tolist() == list(range(10))


def test_a_recorder_without_a_path_streams_to_a_temporary_file_that_save_copies(tmp_path: Path) -> None:
    rec = TraceRecorder(("a", "b"), chunk_bytes=1000, drop_when_behind=False)
    tick, _ = _synthetic(2)
    for k in range(7):
        tick.time_s = float(k)
        rec(tick)
    temp = rec._file
    assert temp is not None and temp.parent != tmp_path
    assert Trace.load(rec.save(tmp_path / "copy.trace.npz")).ticks == 7
    assert rec.trace().ticks == 7
    del rec
    assert not temp.exists(), "the temporary file goes with the recorder"


# --- a full disk -------------------------------------------------------------------------------


class _FillingDisk:
    """A file whose writes fail with ENOSPC once ``full`` is set: the disk filling up under it."""

    def __init__(self, f: Any) -> None:
        self.f = f
        self.full = threading.Event()

    def write(self, data: Any) -> int:
        if self.full.is_set():
            raise OSError(errno.ENOSPC, ENOSPC)
        return int(self.f.write(data))

    def __getattr__(self, name: str) -> Any:  # flush, tell, seek, seekable, close...
        return getattr(self.f, name)


def _filling(monkeypatch: pytest.MonkeyPatch) -> list[_FillingDisk]:
    opened: list[_FillingDisk] = []
    real = recorder_module._open_for_writing

    def fake(path: Path) -> Any:
        opened.append(_FillingDisk(real(path)))
        return opened[-1]

    monkeypatch.setattr(recorder_module, "_open_for_writing", fake)
    return opened


def _wait(predicate: Any, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def _stopped(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith("recording stopped:")]


def test_a_full_disk_stops_the_recording_with_one_warning(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    opened = _filling(monkeypatch)
    caplog.set_level(logging.WARNING)
    path = tmp_path / "full.trace.npz"
    rec = TraceRecorder(("a", "b", "c", "d"), path=path, chunk_bytes=4000, drop_when_behind=False)
    tick, _ = _synthetic(4)
    for k in range(40):  # 4 ticks a chunk: 10 chunks reach the file
        tick.time_s = float(k)
        rec(tick)
    _wait(lambda: rec.written == 40)
    opened[0].full.set()  # the disk is full now
    for k in range(40, 2000):  # the flight goes on: no exception
        tick.time_s = float(k)
        rec(tick)
    _wait(lambda: rec.failed)
    for _ in range(100):  # ignored from now on
        rec(tick)
    assert rec.written == 40 and rec.dropped == 0
    assert _stopped(caplog) == [f"recording stopped: disk full writing {path} "
                                "(40 ticks recorded; the flight goes on)"]
    assert rec.error is not None and str(path) in rec.error and ENOSPC in rec.error
    assert "cannot write the trace" in rec.error and "after 40 ticks" in rec.error
    with pytest.raises(UserError, match="cannot write the trace"):
        rec.save(path)
    assert len(_stopped(caplog)) == 1


async def test_a_trace_filling_the_disk_mid_flight_stops_only_the_trace(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    """Through FlightTelemetry as ``swarmctl fly`` wires it: one warning when the disk fills,
    the ticks go on, the summary (written whole) lists the trace's error, the tlog is whole."""
    opened = _filling(monkeypatch)
    logs = tmp_path / "logs"
    out = io.StringIO()
    network, loop = SimpleNamespace(taps=[]), SimpleNamespace(tick_hooks=[])
    caplog.set_level(logging.WARNING)
    async with FlightTelemetry(parse_mission(mission_dict(logs, None)), stream=out, view=False,
                               started=datetime(2026, 1, 1, tzinfo=UTC)) as telemetry:
        telemetry.attach(network=network, loop=loop)
        trace = telemetry.trace
        assert trace is not None and trace.path == telemetry.paths.trace
        tick, _ = _synthetic(4)
        trace.chunk_bytes = 4000  # small chunks, so that some reach the file before it fills
        trace.drop_when_behind = False
        for k in range(200):
            tick.time_s = 0.05 * k
            loop.tick_hooks[0](tick)
            if k == 99:
                _wait(lambda: trace.written == 100)
                opened[0].full.set()
        _wait(lambda: trace.failed)
        for k in range(200, 400):  # ignored now; never raises into the control loop
            tick.time_s = 0.05 * k
            loop.tick_hooks[0](tick)
        telemetry.update(swarm(20.0, tuple(vehicle(i, arrived=True) for i in range(1, 5))))
        summary = telemetry.finish(duration_s=20.0)
    path = telemetry.paths.trace
    assert _stopped(caplog) == [f"recording stopped: disk full writing {path} "
                                "(100 ticks recorded; the flight goes on)"]
    assert summary.success
    [error] = summary.log_errors
    assert error == trace.error and str(path) in error and ENOSPC in error
    assert "after 100 ticks" in error
    # and, as for every log that failed, one error line at the end naming it
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR] == [error]
    assert read_json(telemetry.paths.summary)["log_errors"] == [error]
    assert f"log error: {error}" in out.getvalue()
    assert path not in telemetry.written_files()


_TMPFS_SCRIPT = """
import json, logging, sys
from pathlib import Path
import numpy as np
from swarmctl.flocking import RULES
from swarmctl.telemetry.recorder import TraceRecorder
from types import SimpleNamespace

lines = []
class Keep(logging.Handler):
    def emit(self, record):
        lines.append(record.getMessage())
logging.getLogger().addHandler(Keep(level=logging.WARNING))
path = Path(sys.argv[1]) / "logs" / "flight.trace.npz"
rng = np.random.default_rng(0)
rec = TraceRecorder(["a", "b", "c", "d"], path=path, chunk_bytes=4000, drop_when_behind=False)
k = 0
while not rec.failed and k < 100_000:  # random numbers: the compressed file grows ~1 KB a tick
    out = SimpleNamespace(weights={r: rng.random(4) for r in RULES},
                          vectors={r: rng.normal(size=(4, 2)) for r in RULES})
    rec(SimpleNamespace(time_s=0.05 * k, position_ned_m=rng.normal(size=(4, 3)),
                        velocity_ned_m_s=rng.normal(size=(4, 3)), active=np.ones(4, bool),
                        output=out, target_ne_m=None))
    k += 1
for j in range(100):  # the flight goes on after the disk is full
    rec(SimpleNamespace(time_s=0.05 * (k + j), position_ned_m=np.zeros((4, 3)),
                        velocity_ned_m_s=np.zeros((4, 3)), active=np.ones(4, bool),
                        output=None, target_ne_m=None))
print(json.dumps({"failed": rec.failed, "error": rec.error, "written": rec.written,
                  "ticks": k, "lines": lines, "path": str(path)}))
"""


def test_a_real_full_tmpfs_stops_the_recording_and_nothing_else(tmp_path: Path) -> None:
    """A 64 KiB tmpfs mounted in a private mount namespace (root, ``unshare -m``)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare")
    probe = subprocess.run(["unshare", "-m", "mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                           capture_output=True, timeout=30, check=False)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {probe.stderr.decode(errors='replace').strip()}")
    shell = 'mount -t tmpfs -o size=64k tmpfs "$1" && exec "$2" -c "$3" "$1"'
    proc = subprocess.run(["unshare", "-m", "sh", "-c", shell, "sh", str(mnt), sys.executable, _TMPFS_SCRIPT],
                          capture_output=True, text=True, timeout=120, cwd=REPO, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.splitlines()[-1])
    assert got["failed"] and 0 < got["written"] < got["ticks"]
    assert got["path"] in got["error"] and ENOSPC in got["error"]
    assert got["lines"] == [f"recording stopped: disk full writing {got['path']} "
                            f"({got['written']} ticks recorded; the flight goes on)"]
    assert not any(mnt.iterdir()), "the tmpfs lived in its own mount namespace"


def test_a_tlog_on_a_full_disk_stops_with_the_same_one_warning(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from swarmctl.telemetry.recorder import TlogWriter

    caplog.set_level(logging.WARNING)
    path = tmp_path / "f.tlog"
    tlog = TlogWriter(path)
    for k in range(5):
        tlog.write(b"\xfd" * 30, 1.7e9 + k)
    disk = _FillingDisk(tlog._file)
    tlog._file = disk  # type: ignore[assignment]
    disk.full.set()
    for k in range(5, 500):  # the link goes on; nothing raises
        tlog.write(b"\xfd" * 30, 1.7e9 + k)
    tlog.close()
    assert tlog.failed and tlog.frames == 5
    assert _stopped(caplog) == [f"recording stopped: disk full writing {path} "
                                "(5 frames recorded; the flight goes on)"]
    assert tlog.error is not None and str(path) in tlog.error and ENOSPC in tlog.error
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], "the session says the rest"
