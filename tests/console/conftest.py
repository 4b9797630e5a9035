"""Fixtures for the web console's browser tests: Debian's chromium (Playwright) and a real flight.

The flight is ``swarmctl fly MISSION --web 127.0.0.1:0`` (a subprocess, as a user runs it)
against the bundled SITL, which the fixture starts itself, from the same config
``swarmctl fly --sitl`` writes (``swarmctl.flight.sitl.sitl_config``), so that it can add
``--log``: the SITL's ground truth as JSON lines (sitl_sim/truthlog.py), which a thread
tails and stamps with the wall clock it arrived at. Ports are free ones (UDP below the
ephemeral range for the vehicles, port 0 for the console); everything is on loopback.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any
from urllib.parse import parse_qs, urlsplit

import pytest
import yaml
from playwright.sync_api import Browser, Page, ViewportSize, sync_playwright

from swarmctl.flight.sitl import sitl_config
from swarmctl.mission import load_mission, read_yaml
from tests.system.harness import MISSIONS, free_port_block

CHROMIUM = Path("/usr/bin/chromium")
# No network here: nothing in the background may try to reach one.
CHROMIUM_ARGS = [
    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
VIEWPORT: ViewportSize = {"width": 1500, "height": 900}
_CONSOLE_URL = re.compile(r"console at (https?://\S+)")


def wait_for(predicate: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.1,
             page: Page | None = None) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned); AssertionError after the time.

    With ``page``, the waits are the page's: Playwright's sync API runs a page's event
    handlers (``page.route``, ``page.on``) only inside its own calls, never in ``time.sleep``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        if page is not None:
            page.wait_for_timeout(poll_s * 1000)
        else:
            time.sleep(poll_s)


class LineReader(threading.Thread):
    """Reads a subprocess stream into a list (and a queue) so that no pipe ever fills."""

    def __init__(self, stream: IO[str]) -> None:
        super().__init__(daemon=True)
        self.stream = stream
        self.lines: list[str] = []
        self.queue: queue.Queue[str] = queue.Queue()
        self.start()

    def run(self) -> None:
        for line in self.stream:
            self.lines.append(line)
            self.queue.put(line)

    def wait_for(self, pattern: re.Pattern[str], timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no line matching {pattern.pattern!r}: {''.join(self.lines[-10:])}")
            try:
                line = self.queue.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if m := pattern.search(line):
                return m


@dataclass(eq=False)
class TruthTail(threading.Thread):
    """Tails the SITL's truth log; ``records`` are (wall monotonic time seen, record) pairs."""

    path: Path
    records: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    halt: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        super().__init__(daemon=True)

    def run(self) -> None:
        while not self.path.exists() and not self.halt.is_set():
            time.sleep(0.02)
        if self.halt.is_set():
            return
        with self.path.open(encoding="utf-8") as f:
            partial = ""
            while not self.halt.is_set():
                chunk = f.readline()
                if not chunk:
                    time.sleep(0.01)
                    continue
                partial += chunk
                if not partial.endswith("\n"):
                    continue
                record = json.loads(partial)
                partial = ""
                if "truth" in record:
                    self.records.append((time.monotonic(), record))

    def between(self, start: float, end: float) -> list[tuple[float, dict[str, Any]]]:
        return [(w, r) for w, r in list(self.records) if start <= w <= end]

    def latest(self) -> dict[int, dict[str, Any]]:
        """The newest truth per system id."""
        assert self.records, "no truth record yet"
        return {int(v["system_id"]): v for v in self.records[-1][1]["truth"]}


def stop_process(proc: subprocess.Popen[str], first: signal.Signals, wait_s: float) -> None:
    if proc.poll() is None:
        proc.send_signal(first)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def http_json(url: str, *, body: dict[str, Any] | None = None, token: str | None = None,
              timeout_s: float = 5.0) -> tuple[int, Any]:
    """GET (or POST ``body``) ``url``; (status, parsed JSON body)."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method="GET" if body is None else "POST")
    req.add_header("Content-Type", "application/json")
    if token is not None:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            return int(resp.status), json.loads(resp.read())
    except urllib.error.HTTPError as err:
        return int(err.code), json.loads(err.read() or b"null")


@dataclass
class LiveFlight:
    """A ``swarmctl fly --web`` flight against a SITL this fixture runs (with its truth log)."""

    directory: Path
    mission_path: Path
    vehicle_ids: list[str]
    system_ids: dict[str, int]
    url: str                   # http://127.0.0.1:PORT/ (no token)
    token: str
    summary_path: Path
    fly: subprocess.Popen[str]
    fly_out: LineReader
    fly_err: LineReader
    sitl: subprocess.Popen[str]
    sitl_out: LineReader
    truth: TruthTail

    def state(self) -> dict[str, Any]:
        status, body = http_json(self.url + "api/state")
        assert status == 200, body
        assert isinstance(body, dict)
        return body

    def phases(self) -> dict[str, str]:
        snap = self.state().get("snapshot") or {}
        return {v["vehicle_id"]: v["phase"] for v in snap.get("vehicles", [])}

    def wait_exit(self, timeout_s: float) -> int:
        try:
            return self.fly.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError("swarmctl fly did not end: " + "".join(self.fly_err.lines[-10:])) from None

    def end(self) -> int:
        """The flight ended (landing it with a command if it still flies); its exit status."""
        if self.fly.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                http_json(self.url + "api/command", body={"action": "land", "id": "fixture-end"},
                          token=self.token)
        return self.wait_exit(90)

    def logs(self, suffix: str) -> list[Path]:
        return sorted((self.directory / "logs").glob(f"*{suffix}"))


def screenshot_wanted() -> bool:
    """``SWARMCTL_CONSOLE_SCREENSHOT=1``: write docs/figures/console.png of the demo flight."""
    return os.environ.get("SWARMCTL_CONSOLE_SCREENSHOT") == "1"


def _mission_doc(directory: Path) -> dict[str, Any]:
    """missions/demo.yaml on free ports, logging here. A third waypoint back near the start
    keeps the swarm flocking long enough for every test to act on a flight in progress (not
    for the screenshot, which shows the demo as it is, at its start)."""
    doc = read_yaml(MISSIONS / "demo.yaml")
    n = sum(int(e.get("count", 1)) for e in doc["vehicles"])
    doc["vehicles"][0]["port"] = free_port_block(n)
    doc["log"] = {"directory": str(directory / "logs")}
    if not screenshot_wanted():
        doc["waypoints"] = [*doc["waypoints"], {"name": "back", "north_m": 5.0, "east_m": 5.0,
                                                "arrival_radius_m": 5.0}]
    return dict(doc)


@pytest.fixture(scope="module")
def live_flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveFlight]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium): the console tests drive it")
    directory = tmp_path_factory.mktemp("console-flight")
    mission_path = directory / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(_mission_doc(directory), sort_keys=False), encoding="utf-8")
    mission = load_mission(mission_path)
    sitl_path = directory / "sitl.yaml"
    sitl_path.write_text(yaml.safe_dump(sitl_config(mission, directory), sort_keys=False), encoding="utf-8")
    truth_path = directory / "truth.jsonl"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    sitl = subprocess.Popen(
        [sys.executable, "-m", "sitl_sim", str(sitl_path), "--stop-on-stdin-eof",
         "--log", str(truth_path), "--log-rate", "10"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    assert sitl.stdout is not None
    sitl_out = LineReader(sitl.stdout)
    truth = TruthTail(truth_path)
    truth.start()
    fly: subprocess.Popen[str] | None = None
    try:
        sitl_out.wait_for(re.compile(r"ready"), 30)
        summary = directory / "summary.json"
        fly = subprocess.Popen(
            [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--web", "127.0.0.1:0",
             "--no-view", "--summary", str(summary)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        assert fly.stdout is not None and fly.stderr is not None
        fly_out, fly_err = LineReader(fly.stdout), LineReader(fly.stderr)
        printed = fly_err.wait_for(_CONSOLE_URL, 30).group(1)
        parts = urlsplit(printed)
        token = parse_qs(parts.query)["token"][0]
        flight = LiveFlight(
            directory=directory, mission_path=mission_path,
            vehicle_ids=[v.id for v in mission.vehicles],
            system_ids={v.id: v.system_id for v in mission.vehicles},
            url=f"{parts.scheme}://{parts.netloc}/", token=token, summary_path=summary,
            fly=fly, fly_out=fly_out, fly_err=fly_err, sitl=sitl, sitl_out=sitl_out, truth=truth,
        )  # fmt: skip
        # airborne and flocking: what every live test starts from
        wait_for(lambda: set(flight.phases().values()) == {"flocking"} and len(flight.phases()) == 6,
                 90, "every vehicle flocking")
        yield flight
    finally:
        if fly is not None:
            stop_process(fly, signal.SIGINT, 60)  # Ctrl-C: lands whoever still flies
        if sitl.stdin is not None:
            with contextlib.suppress(OSError):
                sitl.stdin.close()  # --stop-on-stdin-eof
        stop_process(sitl, signal.SIGINT, 10)
        truth.halt.set()
        truth.join(5)


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium): the console tests drive it")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@dataclass
class ConsolePage:
    """A console page and what went wrong in it (uncaught script errors; a test asserts none)."""

    page: Page
    errors: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)  # every URL the page asked for

    def js(self, expression: str, arg: Any = None) -> Any:
        return self.page.evaluate(expression, arg)


def open_console(browser: Browser, url: str) -> ConsolePage:
    page = browser.new_page(viewport=VIEWPORT)
    cp = ConsolePage(page)
    page.on("pageerror", lambda exc: cp.errors.append(f"pageerror: {exc}"))
    page.on("request", lambda request: cp.requests.append(request.url))
    page.goto(url)
    return cp
