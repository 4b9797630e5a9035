"""Benchmark: how smoothly the console page draws 250 vehicles, in Debian's headless Chromium.

A console server (no flight: synthetic 250-vehicle frames at 10 Hz, snapshots at 4 Hz and
motion frames between as `swarmctl fly --web` sends them, as the browser
test's) and a real page (Playwright driving /usr/bin/chromium). Per run, a new page,
``--frames`` animation frames: the frame gaps (median, p95), and the page's own timings
of a map draw and a table update (their means). Figures are medians over ``--runs``.

    .venv/bin/python -m bench.bench_console_page --vehicles 250 --runs 5
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

from playwright.sync_api import sync_playwright

from tests.console.conftest import CHROMIUM, CHROMIUM_ARGS, open_console
from tests.console.synthetic import threaded_console

_FRAMES_JS = """(frames) => new Promise((resolve) => {
    const gaps = []; let last = performance.now();
    const step = (now) => { gaps.push(now - last); last = now;
        if (gaps.length < frames) requestAnimationFrame(step); else resolve(gaps); };
    requestAnimationFrame(step);
})"""


def measure(vehicles: int, runs: int, frames: int) -> dict[str, Any]:
    results: list[dict[str, float]] = []
    with threaded_console(vehicles) as console, sync_playwright() as p:
        url = console.start()
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            for _ in range(runs):
                cp = open_console(browser, url)
                deadline = time.monotonic() + 30
                while len(cp.js("() => window.swarmConsole.vehicles")) < vehicles:
                    if time.monotonic() > deadline:
                        raise RuntimeError("the page never showed every vehicle")
                    cp.page.wait_for_timeout(100)
                cp.page.wait_for_timeout(1000)
                gaps = sorted(cp.js(_FRAMES_JS, frames))
                perf = cp.js("() => window.swarmConsole.perf")
                results.append({
                    "frame_gap_median_ms": gaps[len(gaps) // 2],
                    "frame_gap_p95_ms": gaps[int(0.95 * len(gaps))],
                    "draw_mean_ms": perf["draw"]["mean_ms"],
                    "table_mean_ms": perf["table"]["mean_ms"],
                })
                if cp.errors:
                    raise RuntimeError(f"page errors: {cp.errors}")
                cp.page.close()
                print("  run: " + ", ".join(f"{k} {v:.2f}" for k, v in results[-1].items()), flush=True)
        finally:
            browser.close()
    return {"vehicles": vehicles, "runs": results,
            **{k: statistics.median(r[k] for r in results) for k in results[0]}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=250)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    r = measure(args.vehicles, args.runs, args.frames)
    print(f"{args.vehicles} vehicles, medians over {args.runs} runs: frame gap median "
          f"{r['frame_gap_median_ms']:.1f} ms, p95 {r['frame_gap_p95_ms']:.1f} ms; map draw "
          f"{r['draw_mean_ms']:.2f} ms, table update {r['table_mean_ms']:.2f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
