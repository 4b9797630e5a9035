"""The web console's page in a real browser, on a real flight: ``swarmctl fly --web`` and the SITL.

One flight per module (``live_flight``, tests/console/conftest.py), taken in this order:
the page shows it, its positions follow the SITL's ground truth, commands without the
token are refused while the swarm flies on, Land all with the token lands it; then
``swarmctl replay`` on that flight's trace plays to its last frame. With
``SWARMCTL_CONSOLE_SCREENSHOT=1`` the first test also writes docs/figures/console.png.
Last, the page stays smooth with 250 vehicles (the real server, synthetic snapshots).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Browser, Page, Route

from swarmctl.mission import read_yaml
from tests.console.conftest import (
    VIEWPORT,
    ConsolePage,
    LineReader,
    LiveFlight,
    http_json,
    open_console,
    screenshot_wanted,
    stop_process,
    wait_for,
)
from tests.console.synthetic import threaded_console

pytestmark = [pytest.mark.system, pytest.mark.timed, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[2]
SCREENSHOT = ROOT / "docs" / "figures" / "console.png"
FLOCKING_RGB = (0x2E, 0x9D, 0x46)  # phases.js: flocking


@contextlib.contextmanager
def _console(browser: Browser, url: str) -> Iterator[ConsolePage]:
    cp = open_console(browser, url)
    try:
        yield cp
    finally:
        cp.page.close()


@pytest.fixture
def operator_page(browser: Browser, live_flight: LiveFlight) -> Iterator[ConsolePage]:
    """The console opened with the URL swarmctl printed (the token in it)."""
    with _console(browser, f"{live_flight.url}?token={live_flight.token}") as cp:
        yield cp


def _wait_rows(cp: ConsolePage, ids: list[str]) -> None:
    def shown() -> bool:
        got = cp.js("() => Object.keys(window.swarmConsole.vehicles)")
        return sorted(got) == sorted(ids)

    wait_for(shown, 15, "every vehicle on the page")


def _sample(cp: ConsolePage) -> dict[str, Any]:
    """Positions, screen points and phases as the page last drew them (inside an animation frame)."""
    sample: dict[str, Any] = cp.js("""() => new Promise((resolve) => requestAnimationFrame(() => {
        const c = window.swarmConsole, out = {};
        for (const [id, v] of Object.entries(c.vehicles)) out[id] = {...v, screen: c.screen(id)};
        resolve({vehicles: out, scale: c.scale, wall: performance.now(), frame: c.lastFrame});
    }))""")
    return sample


def _truth_ne(record: dict[str, Any]) -> dict[int, tuple[float, float]]:
    return {int(v["system_id"]): (float(v["position_ned_m"][0]), float(v["position_ned_m"][1]))
            for v in record["truth"]}  # fmt: skip


def _against_truth(flight: LiveFlight, seen_at: float, ne: dict[str, tuple[float, float]],
                   window_s: float = 1.5) -> dict[str, tuple[float, float]]:
    """The page's positions seen at ``seen_at`` (our monotonic clock) against the truth records
    that arrived in the ``window_s`` before: per vehicle, (the distance to the record nearest in
    time, the least distance to any record of the window: to the vehicle's recent track), m."""
    wait_for(lambda: flight.truth.between(seen_at + 0.15, math.inf), 5, "a truth record after the sample")
    records = flight.truth.between(seen_at - window_s, seen_at + 0.15)
    assert records, "no truth record about the page's sample"
    _wall, nearest = min(records, key=lambda wr: abs(wr[0] - seen_at))
    out: dict[str, tuple[float, float]] = {}
    for vid, (n, e) in ne.items():
        sid = flight.system_ids[vid]
        tn, te = _truth_ne(nearest)[sid]
        track = min(math.hypot(n - rn, e - re_) for rn, re_ in (_truth_ne(r)[sid] for _w, r in records))
        out[vid] = (math.hypot(n - tn, e - te), track)
    return out


def test_page_shows_every_vehicle_and_the_mission(
    live_flight: LiveFlight, operator_page: ConsolePage
) -> None:
    cp, page = operator_page, operator_page.page
    ids = live_flight.vehicle_ids
    _wait_rows(cp, ids)
    # the token is taken from the address bar at once, and kept for the commands
    assert "token" not in page.url
    assert cp.js("() => window.swarmConsole.readOnly") is False
    rows = page.locator("#vehicles tbody tr[data-vehicle]")
    assert rows.count() == len(ids) == 6
    assert [rows.nth(i).get_attribute("data-vehicle") for i in range(rows.count())] == ids
    assert sorted(cp.js("() => window.swarmConsole.ids")) == sorted(ids)
    hello = cp.js("() => fetch('/api/hello').then((r) => r.json())")
    assert hello["mode"] == "live" and hello["mission"] == "demo"
    assert page.text_content("#mission") == "demo"
    assert page.get_attribute("#status", "data-state") == "live"

    def table_flocking() -> bool:
        cells = page.locator('#vehicles td[data-field="phase"]').all_text_contents()
        return cells == ["flocking"] * len(ids)

    wait_for(table_flocking, 10, "the table's state column: flocking")
    row = page.locator('tr[data-vehicle="px4-1"]')
    assert row.locator('td[data-field="mode"]').text_content() == "OFFBOARD"
    assert row.locator('td[data-field="armed"]').text_content() == "yes"
    altitude = float(row.locator('td[data-field="altitude_m"]').text_content() or "nan")
    assert 7.0 < altitude < 13.0  # the mission's 10 m
    for field in ("speed_m_s", "link_quality", "telemetry_age_s", "rtt_s", "guard_interventions"):
        assert row.locator(f'td[data-field="{field}"]').text_content() not in ("", "–"), field
    figures = page.locator("#figures")
    assert figures.locator('[data-figure="vehicles"]').text_content() == "6 / 6"
    assert re.fullmatch(r"[\d.]+ m", figures.locator('[data-figure="compactness"]').text_content() or "")
    assert re.match(r"[123] / [23] ", figures.locator('[data-figure="waypoint"]').text_content() or "")
    assert page.locator("#events li").count() > 0  # the phase changes so far
    assert "flocking" in (page.text_content("#events") or "")
    # Each vehicle is drawn where screen() says: the flocking colour at its canvas point.
    colours = cp.js("""() => new Promise((resolve) => requestAnimationFrame(() => {
        const canvas = document.getElementById('map'), ctx = canvas.getContext('2d');
        const k = canvas.width / canvas.getBoundingClientRect().width, out = {};
        for (const id of window.swarmConsole.ids) {
            const [x, y] = window.swarmConsole.screen(id);
            out[id] = Array.from(ctx.getImageData(Math.round(x * k), Math.round(y * k), 1, 1).data);
        }
        resolve(out);
    }))""")
    drawn = [vid for vid, rgba in colours.items()
             if all(abs(a - b) <= 40 for a, b in zip(rgba[:3], FLOCKING_RGB, strict=True))]  # fmt: skip
    assert len(drawn) >= len(ids) - 1, colours  # one may sit under another's label
    # the page asks its own server only (no tile URL: no tiles; no CDN, no fonts)
    assert cp.requests and all(u.startswith(live_flight.url) for u in cp.requests), cp.requests
    if screenshot_wanted():
        page.wait_for_timeout(4000)  # a few seconds of trail
        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOT))
    assert cp.errors == []


def test_page_positions_follow_the_sitl_truth(live_flight: LiveFlight, operator_page: ConsolePage) -> None:
    cp = operator_page
    _wait_rows(cp, live_flight.vehicle_ids)
    # the page's clock (performance.now) against ours: both monotonic, offset measured here
    before = time.monotonic()
    page_now = float(cp.js("() => performance.now()"))
    offset = (before + time.monotonic()) / 2 - page_now / 1000.0

    kinds: list[str] = []

    def sample() -> tuple[float, dict[str, Any], float]:
        s = _sample(cp)
        kinds.append(str(s["frame"]))
        return offset + float(s["wall"]) / 1000.0, s["vehicles"], float(s["scale"])

    counts0 = cp.js("() => [window.swarmConsole.snapshots, window.swarmConsole.motions]")
    first_at, first, scale = sample()
    # 1. The page's north/east is the truth of the same moment within a metre (the page lags by
    #    its 10 Hz frames and the truth log's 10 Hz records), and lies on the truth's track:
    #    drawn from a snapshot (4 Hz) or from a motion frame between them; both are sampled.
    for k in range(12):
        if k >= 4 and kinds.count("motion") >= 2 and kinds.count("snapshot") >= 1:
            break
        at, vehicles, _ = sample()
        ne = {vid: (v["north_m"], v["east_m"]) for vid, v in vehicles.items()}
        for vid, (now_m, track_m) in _against_truth(live_flight, at, ne).items():
            assert now_m < 1.0, (vid, now_m, track_m)
            assert track_m < 0.5, (vid, now_m, track_m)
        time.sleep(0.53)
    assert kinds.count("motion") >= 2 and kinds.count("snapshot") >= 1, kinds
    # 2. Over a few seconds the vehicles move on the page as in the truth, and on the canvas in
    #    the same direction (north up, east right) by the map's scale.
    time.sleep(max(0.0, first_at + 3.0 - time.monotonic()))
    last_at, last, scale_after = sample()
    assert scale_after == scale  # nobody zoomed: the screen motion is the vehicles' own
    truth0 = _nearest_truth(live_flight, first_at)
    truth1 = _nearest_truth(live_flight, last_at)
    moved = 0
    for vid in live_flight.vehicle_ids:
        sid = live_flight.system_ids[vid]
        dn_t, de_t = truth1[sid][0] - truth0[sid][0], truth1[sid][1] - truth0[sid][1]
        dn_p, de_p = last[vid]["north_m"] - first[vid]["north_m"], last[vid]["east_m"] - first[vid]["east_m"]
        (x0, y0), (x1, y1) = first[vid]["screen"], last[vid]["screen"]
        de_s, dn_s = (x1 - x0) / scale, -(y1 - y0) / scale  # screen y grows downwards
        assert math.hypot(dn_p - dn_t, de_p - de_t) < 1.5, (vid, (dn_p, de_p), (dn_t, de_t))
        assert math.hypot(dn_s - dn_p, de_s - de_p) < 0.05, (vid, (dn_s, de_s), (dn_p, de_p))
        travelled = math.hypot(dn_t, de_t)
        if travelled > 2.0:
            moved += 1
            cos = (dn_s * dn_t + de_s * de_t) / (math.hypot(dn_s, de_s) * travelled)
            assert cos > 0.9, (vid, (dn_s, de_s), (dn_t, de_t))
    assert moved >= 3, "the swarm hardly moved in 3 s of flocking"
    # 3. Frames at 10 Hz: snapshots at 4 Hz and motion frames between them (over 3 s and more)
    snapshots, motions = (b - a for a, b in zip(counts0, cp.js(
        "() => [window.swarmConsole.snapshots, window.swarmConsole.motions]"), strict=True))
    assert snapshots >= 8 and motions >= 5, (snapshots, motions)
    assert cp.errors == []


def _nearest_truth(flight: LiveFlight, at: float) -> dict[int, tuple[float, float]]:
    """The truth (north, east per system id) about 0.25 s before ``at``, the page's usual lag."""
    wait_for(lambda: flight.truth.between(at, math.inf), 5, "a truth record after the sample")
    _wall, rec = min(flight.truth.between(at - 2.0, at + 1.0), key=lambda wr: abs(wr[0] - (at - 0.25)))
    return _truth_ne(rec)


def test_commands_without_the_token_are_refused_and_the_swarm_flies_on(
    browser: Browser, live_flight: LiveFlight
) -> None:
    # Without a token the page is read-only: the buttons are disabled and say why.
    with _console(browser, live_flight.url) as cp:
        _wait_rows(cp, live_flight.vehicle_ids)
        page = cp.page
        assert cp.js("() => window.swarmConsole.readOnly") is True
        for button in ("#land-all", "#hold-all", "#resume-all", "#rtl-all",
                       'tr[data-vehicle="px4-2"] button[data-action="land"]'):
            assert page.is_disabled(button), button
            assert "read-only" in (page.get_attribute(button, "title") or ""), button
        # the same request the button sends, without the header: 401
        reply = cp.js("""() => fetch('/api/command', {method: 'POST',
                          headers: {'Content-Type': 'application/json'},
                          body: JSON.stringify({action: 'land', vehicle: null, id: 'no-token'})})
                          .then(async (r) => ({status: r.status, body: await r.json()}))""")
        assert reply["status"] == 401 and reply["body"]["code"] == "unauthorised"
        assert cp.errors == []
    # With a wrong token the buttons work, the server refuses, and the page shows the reply.
    with _console(browser, f"{live_flight.url}?token=not-the-token") as cp:
        _wait_rows(cp, live_flight.vehicle_ids)
        page = cp.page
        assert page.is_enabled("#land-all")
        page.click("#land-all")
        error = wait_for(lambda: cp.js("() => window.swarmConsole.lastError"), 10, "the refusal")
        assert error["status"] == 401 and error["code"] == "unauthorised", error
        assert cp.js("() => window.swarmConsole.lastAck") is None
        wait_for(lambda: "refused (401 unauthorised)" in (page.text_content("#events") or ""), 5,
                 "the refusal in the event log")
        assert "(token refused)" in (page.text_content("#cmd-note") or "")
    # The swarm flies on: the SITL's vehicles are armed and in the air, none landing.
    time.sleep(2.0)
    truth = live_flight.truth.latest()
    for sid in live_flight.system_ids.values():
        t = truth[sid]
        assert t["armed"] and -t["position_ned_m"][2] > 5.0, t
        assert "LAND" not in str(t["mode"]).upper(), t
    assert set(live_flight.phases().values()) == {"flocking"}
    assert live_flight.fly.poll() is None


def test_hold_and_resume_one_vehicle_from_its_row(
    live_flight: LiveFlight, operator_page: ConsolePage
) -> None:
    cp, page = operator_page, operator_page.page
    _wait_rows(cp, live_flight.vehicle_ids)
    sid = live_flight.system_ids["px4-2"]
    row = page.locator('tr[data-vehicle="px4-2"]')

    def phase(vid: str) -> str:
        return str(cp.js("() => window.swarmConsole.vehicles")[vid]["phase"])

    def truth_mode() -> str:
        return str(live_flight.truth.latest()[sid]["mode"]).upper()

    row.locator('button[data-action="hold"]').click()
    ack = wait_for(lambda: cp.js("() => window.swarmConsole.lastAck"), 10, "the hold's ack")
    assert (ack["action"], ack["vehicle"], ack["sender"]) == ("hold", "px4-2", "web"), ack
    wait_for(lambda: phase("px4-2") == "holding", 10, "px4-2 holding on the page")
    wait_for(lambda: "LOITER" in truth_mode() or "HOLD" in truth_mode(), 10, "px4-2 holding in the SITL")
    assert all(phase(v) == "flocking" for v in live_flight.vehicle_ids if v != "px4-2")
    wait_for(lambda: row.locator('td[data-field="phase"]').text_content() == "holding", 5, "the row says so")
    row.locator('button[data-action="resume"]').click()
    wait_for(lambda: (cp.js("() => window.swarmConsole.lastAck") or {}).get("action") == "resume", 10,
             "the resume's ack")
    wait_for(lambda: phase("px4-2") == "flocking", 30, "px4-2 back in the flock on the page")
    wait_for(lambda: "OFFBOARD" in truth_mode(), 10, "px4-2 in OFFBOARD again in the SITL")
    assert cp.js("() => window.swarmConsole.lastError") is None
    assert cp.errors == []


def test_land_all_with_the_token_lands_the_swarm(live_flight: LiveFlight, operator_page: ConsolePage) -> None:
    cp, page = operator_page, operator_page.page
    _wait_rows(cp, live_flight.vehicle_ids)
    assert live_flight.fly.poll() is None, "the flight ended before the command"
    assert page.is_enabled("#land-all")
    page.click("#land-all")
    ack = wait_for(lambda: cp.js("() => window.swarmConsole.lastAck"), 10, "the command's ack")
    assert ack["action"] == "land" and ack.get("vehicle") is None and ack["sender"] == "web", ack
    assert cp.js("() => window.swarmConsole.lastError") is None
    # the page follows the landing
    wait_for(lambda: {v["phase"] for v in cp.js("() => window.swarmConsole.vehicles").values()}
             <= {"landing", "landed"}, 15, "every vehicle landing on the page")
    assert "accepted" in (page.text_content("#events") or "")

    # the SITL's truth: every vehicle on the ground and disarmed
    def all_landed() -> bool:
        truth = live_flight.truth.latest()
        return all(not truth[sid]["armed"] and -truth[sid]["position_ned_m"][2] < 0.3
                   for sid in live_flight.system_ids.values())  # fmt: skip

    wait_for(all_landed, 60, "every vehicle landed and disarmed (SITL truth)")
    live_flight.wait_exit(60)
    summary = json.loads(live_flight.summary_path.read_text())
    assert [v["final_phase"] for v in summary["vehicles"]] == ["landed"] * 6, summary["vehicles"]
    assert summary["crashed_count"] == 0 and not any(v["crashed"] for v in summary["vehicles"])
    # the server is gone with the flight: the page says so
    wait_for(lambda: page.get_attribute("#status", "data-state") == "lost", 15, "connection lost shown")
    assert "connection lost" in (page.text_content("#status") or "")
    assert cp.errors == []


@pytest.fixture
def replay_console(live_flight: LiveFlight) -> Iterator[tuple[str, Path]]:
    """``swarmctl replay`` on the (ended) flight's trace and its mission (the map): (its URL, the trace)."""
    live_flight.end()
    traces = live_flight.logs(".trace.npz")
    assert len(traces) == 1, traces
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "replay", str(traces[0]), "--web", "127.0.0.1:0",
         "--mission", str(live_flight.mission_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    out, err = LineReader(proc.stdout), LineReader(proc.stderr)
    try:
        url = out.wait_for(re.compile(r"console at (http://\S+)"), 60).group(1)
        yield url, traces[0]
    finally:
        stop_process(proc, signal.SIGINT, 10)
    assert proc.returncode == 0, "".join(err.lines[-10:])


def test_replay_of_the_flight_plays_to_its_last_frame(
    browser: Browser, live_flight: LiveFlight, replay_console: tuple[str, Path]
) -> None:
    url, _trace = replay_console
    status, data = http_json(url + "api/replay", timeout_s=20)
    assert status == 200
    status, hello = http_json(url + "api/hello")
    assert status == 200 and hello["mode"] == "replay" and hello["commands"] is None
    mission_waypoints = [w["name"] for w in read_yaml(live_flight.mission_path)["waypoints"]]
    assert [w["name"] for w in hello["waypoints"]] == mission_waypoints  # from --mission
    frames = len(data["time_s"])
    assert frames > 100
    with _console(browser, url) as cp:
        page = cp.page
        wait_for(lambda: page.text_content("#frame") == f"1 / {frames}", 20, "the replay loaded")
        assert cp.js("() => window.swarmConsole.mode") == "replay"
        assert cp.js("() => window.swarmConsole.frames") == frames
        assert page.get_attribute("#status", "data-state") == "replay"
        # a replay takes no commands: the buttons say so
        assert page.is_disabled("#land-all")
        assert "replay" in (page.get_attribute("#land-all", "title") or "")
        assert page.locator("#vehicles tbody tr[data-vehicle]").count() == 6
        # the slider seeks (the events shown follow the time)
        page.locator("#slider").fill(str(frames // 2))
        wait_for(lambda: page.text_content("#frame") == f"{frames // 2 + 1} / {frames}", 5, "a seek")
        half_t = data["time_s"][frames // 2]
        shown = page.locator("#events li").count()
        assert shown == min(500, sum(1 for e in data["events"] if e["time_s"] <= half_t))
        page.select_option("#speed", "10")
        page.click("#play")
        assert page.text_content("#play") == "Pause"
        duration = data["time_s"][-1] - data["time_s"][frames // 2]
        wait_for(lambda: page.text_content("#frame") == f"{frames} / {frames}", duration / 10 + 20,
                 "the last frame")
        assert cp.js("() => window.swarmConsole.frame") == frames
        assert page.text_content("#play") == "Play"  # stopped at the end
        # an idle page asks for no animation frames (the browser's compositor can sleep)
        asked = cp.js("""() => new Promise((resolve) => {
            let n = 0; const ask = window.requestAnimationFrame;
            window.requestAnimationFrame = (cb) => { n++; return ask.call(window, cb); };
            setTimeout(() => { window.requestAnimationFrame = ask; resolve(n); }, 1000);
        })""")
        assert asked == 0, f"{asked} animation frames asked for in 1 s by a stopped replay"
        # the page shows the last frame's positions, and every event of the flight (at the last
        # frame also those logged after the last position, such as the final disarms)
        last = data["position_ne_m"][-1]
        got = cp.js("() => window.swarmConsole.vehicles")
        ids = cp.js("() => window.swarmConsole.ids")
        for i, vid in enumerate(ids):
            assert got[vid]["north_m"] == pytest.approx(last[i][0], abs=0.01)
            assert got[vid]["east_m"] == pytest.approx(last[i][1], abs=0.01)
        assert page.locator("#events li").count() == min(500, len(data["events"]))
        assert cp.errors == []


# --- 250 vehicles: the real ConsoleServer fed synthetic snapshots at 10 Hz -------------------

N_LARGE = 250


@pytest.fixture
def large_console() -> Iterator[str]:
    """A live console of 250 vehicles: its URL with the token."""
    with threaded_console(N_LARGE) as console:
        yield console.start()


def test_page_stays_smooth_with_250_vehicles(browser: Browser, large_console: str) -> None:
    with _console(browser, large_console) as cp:
        page = cp.page
        wait_for(lambda: len(cp.js("() => window.swarmConsole.vehicles")) == N_LARGE, 20, "250 vehicles")
        assert page.locator("#vehicles tbody tr[data-vehicle]").count() == N_LARGE
        # rows out of view are filled when they come into it
        last_row = page.locator('tr[data-vehicle="px4-250"]')
        last_row.scroll_into_view_if_needed()
        wait_for(lambda: last_row.locator('td[data-field="phase"]').text_content() == "flocking", 5,
                 "the last row filled once in view")
        # the map draws only on news (snapshots, pan, zoom): frame gaps say whether the page keeps up
        frames_js = "() => window.swarmConsole.snapshots + window.swarmConsole.motions"
        frames_before = cp.js(frames_js)
        gaps = cp.js("""() => new Promise((resolve) => {
            const gaps = []; let last = performance.now();
            const step = (now) => { gaps.push(now - last); last = now;
                if (gaps.length < 180) requestAnimationFrame(step); else resolve(gaps); };
            requestAnimationFrame(step);
        })""")
        received = cp.js(frames_js) - frames_before
        # the page keeps taking 250-vehicle frames while it animates, and draws them
        # (how fast it draws is a benchmark's figure: bench/bench_console_page.py)
        assert len(gaps) == 180 and received >= 5, (len(gaps), received)
        perf = cp.js("() => window.swarmConsole.perf")
        assert perf["draw"]["n"] >= 5 and perf["table"]["n"] >= 2, perf
        # pan and zoom work at this size too: the screen point of a vehicle follows the view
        before = cp.js("() => window.swarmConsole.screen('px4-1')")
        box = page.locator("#map").bounding_box()
        assert box is not None
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        page.mouse.move(box["x"] + box["width"] / 2 + 100, box["y"] + box["height"] / 2 + 50, steps=5)
        page.mouse.up()
        after = cp.js("() => window.swarmConsole.screen('px4-1')")
        # (the vehicle moves too, ~0.6 m/s: a few pixels at most)
        assert after[0] - before[0] == pytest.approx(100, abs=15)
        assert after[1] - before[1] == pytest.approx(50, abs=15)
        scale = cp.js("() => window.swarmConsole.scale")
        page.mouse.wheel(0, -300)
        wait_for(lambda: cp.js("() => window.swarmConsole.scale") > scale * 1.2, 5, "zoom in")
        assert cp.errors == []


def _png(rgb: tuple[int, int, int], size: int = 256) -> bytes:
    """A solid-colour PNG (a map tile)."""
    raw = b"".join(b"\x00" + bytes(rgb) * size for _ in range(size))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", size, size, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


def _screen_pixel(page: Page, x: float, y: float) -> tuple[int, int, int]:
    """The colour on screen at (x, y): a 1x1 screenshot, whose PNG rows need no unfiltering."""
    png = page.screenshot(clip={"x": x, "y": y, "width": 1, "height": 1}, type="png")
    pos, idat = 8, b""
    while pos < len(png):
        (length,) = struct.unpack(">I", png[pos:pos + 4])
        kind = png[pos + 4:pos + 8]
        if kind == b"IDAT":
            idat += png[pos + 8:pos + 8 + length]
        pos += 12 + length
    raw = zlib.decompress(idat)  # filter byte, then R G B (A): one pixel predicts from zeros
    return raw[1], raw[2], raw[3]


def test_map_tiles_only_with_a_tile_url_and_at_the_mission_origin(browser: Browser) -> None:
    tile_rgb = (201, 121, 41)
    with threaded_console(6, tile_url="http://tiles.invalid/{z}/{x}/{y}.png") as console:
        url = console.start()
        page = browser.new_page(viewport=VIEWPORT)
        try:
            asked: list[str] = []

            def tile(route: Route) -> None:
                asked.append(route.request.url)
                route.fulfill(status=200, content_type="image/png", body=_png(tile_rgb))

            page.route("http://tiles.invalid/**", tile)
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(url)
            wait_for(lambda: asked or errors, 15, "a tile request", page=page)
            assert errors == []
            # the tile under the origin at the zoom that matches the map's scale (Web Mercator)
            scale = page.evaluate("() => window.swarmConsole.scale")
            lat, lon = 47.397742, 8.545594  # missions/demo.yaml's origin
            z = round(math.log2(156543.03 * math.cos(math.radians(lat)) * scale))
            x = int((lon + 180) / 360 * 2**z)
            y = int((1 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2 * 2**z)
            wanted = f"http://tiles.invalid/{z}/{x}/{y}.png"
            wait_for(lambda: wanted in asked, 5, f"{wanted} in {asked}", page=page)
            assert len(asked) <= 100

            # ... and drawn under the map: the tile's colour away from the other layers (read from
            # the screen: the tiles are another origin's images, which the canvas may not give back)
            box = page.locator("#map").bounding_box()
            assert box is not None

            def tiled() -> bool:
                points = [(0.97, 0.5), (0.97, 0.9), (0.03, 0.3)]
                pixels = [_screen_pixel(page, box["x"] + fx * box["width"], box["y"] + fy * box["height"])
                          for fx, fy in points]  # fmt: skip
                near = [all(abs(a - b) <= 20 for a, b in zip(px, tile_rgb, strict=True)) for px in pixels]
                return sum(near) >= 2

            wait_for(tiled, 10, "the tiles drawn", page=page)
        finally:
            page.close()


def test_page_reconnects_when_the_server_comes_back(browser: Browser) -> None:
    with threaded_console(6) as console, _console(browser, console.start()) as cp:
        page = cp.page
        wait_for(lambda: page.get_attribute("#status", "data-state") == "live", 10, "live", page=page)
        wait_for(lambda: cp.js("() => window.swarmConsole.snapshots") > 3, 10, "snapshots", page=page)
        console.stop()
        wait_for(lambda: page.get_attribute("#status", "data-state") == "lost", 10, "lost shown", page=page)
        assert "connection lost" in (page.text_content("#status") or "")
        assert cp.js("() => window.swarmConsole.connected") is False
        assert "connection to the console server lost" in (page.text_content("#events") or "")
        page.wait_for_timeout(1500)  # a retry or two fails meanwhile (the back-off grows)
        console.start()  # the same port and token
        wait_for(lambda: page.get_attribute("#status", "data-state") == "live", 20, "live again", page=page)
        seen = cp.js("() => window.swarmConsole.snapshots")
        wait_for(lambda: cp.js("() => window.swarmConsole.snapshots") > seen + 3, 10, "new snapshots",
                 page=page)
        # the token is kept (in memory, and in this tab's session storage for a reload)
        assert cp.js("() => window.swarmConsole.readOnly") is False
        page.reload()
        wait_for(lambda: page.get_attribute("#status", "data-state") == "live", 10, "live after reload",
                 page=page)
        assert "token" not in page.url and cp.js("() => window.swarmConsole.readOnly") is False
        page.click('tr[data-vehicle="px4-2"] button[data-action="hold"]')
        ack = wait_for(lambda: cp.js("() => window.swarmConsole.lastAck"), 10, "the ack", page=page)
        assert ack["action"] == "hold" and ack["vehicle"] == "px4-2", ack
        assert console.server is not None
        got = console.server.commands.get_nowait()
        assert (got.action, got.vehicle_id, got.sender) == ("hold", "px4-2", "web")
        assert cp.errors == []
