"""``SitlProcess`` (``swarmctl fly --sitl``'s child): it always ends, whatever way the controller does.

Each mechanism on its own: the process-group stop (SIGINT, SIGTERM, SIGKILL), stop on
cancellation, the kernel's parent-death signal, and ``sitl_sim --stop-on-stdin-eof``.
The whole, as a user runs it, is in tests/system/test_safe_exit.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil  # type: ignore[import-untyped]
import pytest

from swarmctl.flight.sitl import SitlProcess, die_with_parent, sitl_config
from tests.processes import gone
from tests.system.harness import load_on_free_ports

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]

# sleeps until killed; SIGINT and SIGTERM are ignored when asked to be
_SLEEPER = """
import signal, sys, time
if "stubborn" in sys.argv:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("ready", flush=True)
time.sleep(600)
"""


def kill_group(pgid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)


def _sitl(tmp_path: Path) -> SitlProcess:
    mission = load_on_free_ports("shared-port.yaml", log={"directory": str(tmp_path / "logs")})
    return SitlProcess(sitl_config(mission, tmp_path), tmp_path)


async def test_leaving_the_block_stops_the_sitl(tmp_path: Path) -> None:
    async with _sitl(tmp_path) as sitl:
        assert sitl.proc is not None
        pid = sitl.proc.pid
        assert os.getpgid(pid) == pid, "its own process group"
    assert sitl.proc.returncode == 0, sitl.output[-3:]  # SIGINT: a clean stop
    assert any("stopped after" in line for line in sitl.output)
    assert gone(pid, 0.5)


async def test_a_cancelled_flight_stops_the_sitl(tmp_path: Path) -> None:
    started: asyncio.Future[int] = asyncio.get_running_loop().create_future()

    async def fly() -> None:
        async with _sitl(tmp_path) as sitl:
            assert sitl.proc is not None
            started.set_result(sitl.proc.pid)
            await asyncio.sleep(600)

    task = asyncio.create_task(fly())
    pid = await asyncio.wait_for(started, 30)
    try:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert gone(pid, 0.5)
    finally:
        kill_group(pid)


async def _group(sitl: SitlProcess, *, stubborn_leader: bool = True) -> tuple[int, int]:
    """A SITL stand-in leading its own process group, with a member that ignores SIGINT and
    SIGTERM; the leader ignores them too when ``stubborn_leader``. Returns both pids."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c",
        "import subprocess, sys; subprocess.Popen([sys.executable, '-c', sys.argv[1], 'stubborn']); "
        "exec(sys.argv[1])", _SLEEPER, "stubborn" if stubborn_leader else "meek",
        stdout=asyncio.subprocess.PIPE, start_new_session=True)  # fmt: skip
    assert proc.stdout is not None
    for _ in range(2):  # both say ready once their signal dispositions are set
        assert b"ready" in await asyncio.wait_for(proc.stdout.readline(), 20)
    sitl.proc = proc
    [member] = psutil.Process(proc.pid).children()
    assert os.getpgid(member.pid) == proc.pid
    return proc.pid, member.pid


async def test_stop_escalates_to_sigkill_for_the_whole_group(tmp_path: Path) -> None:
    sitl = SitlProcess({}, tmp_path, stop_waits_s=(0.3, 0.3, 5.0))
    leader, member = await _group(sitl)
    try:
        t0 = time.monotonic()
        await sitl.stop()
        assert time.monotonic() - t0 < 3.0
        assert sitl.proc is not None and sitl.proc.returncode == -signal.SIGKILL
        assert gone(leader, 0.5) and gone(member, 2.0)
    finally:
        kill_group(leader)


async def test_stop_ends_what_is_left_of_the_group_after_the_sitl_exits(tmp_path: Path) -> None:
    sitl = SitlProcess({}, tmp_path, stop_waits_s=(5.0, 5.0, 5.0))
    leader, member = await _group(sitl, stubborn_leader=False)
    try:
        t0 = time.monotonic()
        await sitl.stop()
        assert time.monotonic() - t0 < 3.0, "the leader went at SIGINT"
        assert sitl.proc is not None and sitl.proc.returncode != -signal.SIGKILL
        assert gone(member, 2.0), "the member ignoring SIGINT is killed with the group"
    finally:
        kill_group(leader)


async def test_a_stop_cancelled_half_way_kills_the_group_at_once(tmp_path: Path) -> None:
    """A second Ctrl-C while the SITL is being stopped: no waiting, but nothing left behind."""
    sitl = SitlProcess({}, tmp_path, stop_waits_s=(30.0, 30.0, 30.0))
    leader, member = await _group(sitl)
    try:
        stopping = asyncio.create_task(sitl.stop())
        await asyncio.sleep(0.3)
        stopping.cancel()
        with pytest.raises(asyncio.CancelledError):
            await stopping
        assert gone(leader, 2.0) and gone(member, 2.0)
    finally:
        kill_group(leader)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_die_with_parent_takes_the_child_down_when_the_parent_is_killed() -> None:
    """A parent starts a child as SitlProcess does (own session, the preexec_fn), then is
    SIGKILLed: the kernel signals the child, which ends."""
    parent_code = (
        "import subprocess, sys\n"
        "from swarmctl.flight.sitl import die_with_parent\n"
        "child = subprocess.Popen([sys.executable, '-c', sys.argv[1]], start_new_session=True,\n"
        "                         stdin=subprocess.DEVNULL, preexec_fn=die_with_parent())\n"
        "print(child.pid, flush=True)\n"
        "child.wait()\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code, _SLEEPER], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    try:
        assert not gone(child, 0.5), "the child runs while its parent does"
        parent.kill()
        parent.wait(10)
        assert gone(child, 5.0)
    finally:
        kill_group(child)
        parent.stdout.close()


def test_die_with_parent_is_a_preexec_fn_on_linux_only() -> None:
    fn = die_with_parent()
    assert (fn is not None) == sys.platform.startswith("linux")


def test_sitl_sim_stops_when_its_stdin_ends() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_sim", "--vehicles", "1", "--base-port", "0",
         "--stop-on-stdin-eof"],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, start_new_session=True)  # fmt: skip
    assert proc.stdin is not None and proc.stdout is not None
    try:
        for line in proc.stdout:
            if "ready" in line:
                break
        else:
            raise AssertionError("sitl_sim did not start")
        assert proc.poll() is None
        proc.stdin.write("anything on stdin is ignored\n")
        proc.stdin.flush()
        time.sleep(0.3)
        assert proc.poll() is None
        proc.stdin.close()  # the parent is gone
        assert proc.wait(10) == 0
        assert "stopped after" in proc.stdout.read()
    finally:
        kill_group(proc.pid)
        proc.wait(5)
