"""Benchmark: how many vehicles one SITL process sustains at real time with 50 Hz telemetry.

For each fleet size N, the SITL runs paced at real time (speed-up 1) with
LOCAL_POSITION_NED and GLOBAL_POSITION_INT at ``--rate`` Hz per vehicle, every
vehicle armed and hovering. A separate receiver process binds the N destination
ports (127.0.0.1:BASE+i, the PX4 convention) and counts the frames it gets. Printed
per N (median of ``--runs`` runs): real-time factor (sim s per wall s), received
LOCAL_POSITION_NED rate per vehicle (median and minimum over vehicles), and the
SITL process's CPU share of one core. Not a test: figures for docs/performance.md.

    .venv/bin/python bench/bench_sitl.py --vehicles 50,100,250 --seconds 10 --runs 3
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig, layout_positions
from sitl_sim.simulator import Simulator

RECEIVER = r"""
import json, selectors, socket, sys, time
base, n, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
sel = selectors.DefaultSelector()
socks = []
for i in range(n):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind(("127.0.0.1", base + i))
    s.setblocking(False)
    sel.register(s, selectors.EVENT_READ, i)
    socks.append(s)
print("ready", flush=True)
counts = [0] * n   # LOCAL_POSITION_NED frames per vehicle
glob = [0] * n     # GLOBAL_POSITION_INT frames per vehicle
start = None
while True:
    now = time.monotonic()
    if start is not None and now - start >= seconds:
        break
    for key, _ in sel.select(0.1):
        s = key.fileobj
        while True:
            try:
                data = s.recv(2048)
            except BlockingIOError:
                break
            if start is None:
                start = time.monotonic()
            k = 0
            while k + 12 <= len(data) and data[k] == 0xFD:
                length = data[k + 1]
                msgid = data[k + 7] | (data[k + 8] << 8) | (data[k + 9] << 16)
                if msgid == 32:
                    counts[key.data] += 1
                elif msgid == 33:
                    glob[key.data] += 1
                k += 12 + length + (13 if data[k + 2] & 1 else 0)
print(json.dumps({"lpn": counts, "gpi": glob, "seconds": seconds}), flush=True)
"""


SIM_RATE_HZ = [50.0]  # set from --sim-rate


def _config(n: int, base_port: int, rate_hz: float, signing: bool = False) -> SimConfig:
    starts = layout_positions("grid", n, 5.0)
    vehicles = tuple(VehicleConfig(i + 1, "px4", starts[i]) for i in range(n))
    return SimConfig(
        vehicles=vehicles,
        ports=PortsConfig(base_port=base_port),
        position_rate_hz=rate_hz,
        range_sensor_rate_hz=10.0,
        sim_rate_hz=SIM_RATE_HZ[0],
        signing_key=hashlib.sha256(b"bench").digest() if signing else None,
    )


async def _measure(
    n: int, seconds: float, rate_hz: float, base_port: int, signing: bool
) -> tuple[float, ...]:
    sim = Simulator(_config(n, base_port, rate_hz, signing))
    # Everyone armed and hovering at 5 m, so the autopilot paths run too.
    for ap in sim.autopilots:
        ap.armed = True
        sim.fleet.motors_on[ap.index] = True
        ap.takeoff_target_down = -5.0
        sim.fleet.position_ned_m[ap.index, 2] = -5.0
        ap.landed_state = 2
        ap._set_behaviour(ap.profile.behaviour_after_takeoff)
    async with sim:
        await asyncio.sleep(1.0)  # warm-up
        wall0, cpu0 = time.monotonic(), time.process_time()
        sim0, busy0 = sim.time_s, sim.stats.busy_s
        await asyncio.sleep(seconds)
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        return sim.time_s - sim0, wall, cpu, sim.stats.busy_s - busy0


def _run_once(
    n: int, seconds: float, rate_hz: float, base_port: int, signing: bool = False
) -> dict[str, float]:
    receiver = subprocess.Popen(
        [sys.executable, "-c", RECEIVER, str(base_port), str(n), str(seconds)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert receiver.stdout is not None
    assert receiver.stdout.readline().strip() == "ready"
    sim_s, wall, cpu, busy = asyncio.run(_measure(n, seconds, rate_hz, base_port, signing))
    out, _ = receiver.communicate(timeout=seconds + 30)
    counts = json.loads(out.strip().splitlines()[-1])
    lpn = [c / counts["seconds"] for c in counts["lpn"]]
    gpi = [c / counts["seconds"] for c in counts["gpi"]]
    return {
        "realtime_factor": sim_s / wall,
        "lpn_hz_median": statistics.median(lpn),
        "lpn_hz_min": min(lpn),
        "gpi_hz_median": statistics.median(gpi),
        "cpu_share": cpu / wall,
        "step_busy_share": busy / wall,
    }


def _codec_bench(count: int = 20000) -> None:
    """Microseconds per LOCAL_POSITION_NED frame: pymavlink's generic pack vs our packer."""
    from pymavlink.dialects.v20 import common as mavlink

    from sitl_sim.codec import Encoder

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    enc = Encoder(1)
    t = time.perf_counter()
    for k in range(count):
        mavlink.MAVLink_local_position_ned_message(k, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(mav)
    generic = (time.perf_counter() - t) / count * 1e6
    t = time.perf_counter()
    for k in range(count):
        enc.local_position_ned(k, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
    fast = (time.perf_counter() - t) / count * 1e6
    signer = Encoder(1, signing_key=bytes(32))
    t = time.perf_counter()
    for k in range(count):
        signer.local_position_ned(k, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3)
    signed = (time.perf_counter() - t) / count * 1e6
    print(
        f"LOCAL_POSITION_NED frame: pymavlink pack {generic:.2f} us, sitl_sim packer "
        f"{fast:.2f} us, signed {signed:.2f} us"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", default="50,100,250", help="comma list of fleet sizes")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--rate", type=float, default=50.0, help="position telemetry Hz per vehicle")
    p.add_argument("--base-port", type=int, default=31000)
    p.add_argument("--signing", action="store_true", help="MAVLink 2 signing on")
    p.add_argument("--sim-rate", type=float, default=50.0, help="world steps per second")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args()
    SIM_RATE_HZ[0] = args.sim_rate
    _codec_bench()
    results: dict[int, dict[str, float]] = {}
    print(
        f"{'N':>5} {'RT factor':>10} {'LPN Hz med':>11} {'LPN Hz min':>11} "
        f"{'GPI Hz med':>11} {'CPU share':>10} {'step share':>11}"
    )
    for n in (int(x) for x in args.vehicles.split(",")):
        runs = [_run_once(n, args.seconds, args.rate, args.base_port, args.signing) for _ in range(args.runs)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        results[n] = med
        print(
            f"{n:>5} {med['realtime_factor']:>10.3f} {med['lpn_hz_median']:>11.1f} "
            f"{med['lpn_hz_min']:>11.1f} {med['gpi_hz_median']:>11.1f} "
            f"{med['cpu_share']:>10.2f} {med['step_busy_share']:>11.2f}",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
