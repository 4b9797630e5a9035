"""System tier, link trust (docs/mavlink.md "Link trust"): a forger during real SITL flights,
and a bad link with GNSS noise that must never trip the plausibility checks.

The forger (tests/system/spoof_flight.py) sends GLOBAL_POSITION_INT as vehicle 1 while the
flock flies, claiming it 25 m farther out than it is, half of it stamped 1 s ahead of the
vehicle's clock. Before this layer, from the vehicle's own (spoofed) address on an unsigned
link, that crashed vehicles 1 and 2 into each other. Collisions are the SITL's truth.

The raw-socket forgeries spoof the vehicle's source address (IP_HDRINCL): they run in a
network namespace of their own (``unshare -n``, root only; skipped otherwise), so no forged
packet can reach anything else on this machine.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from sitl_sim.simulator import Simulator
from swarmctl.flight import Flight
from tests.system.harness import fly_against_sitl, free_port_block, load_on_free_ports
from tests.system.spoof_flight import fly_with_forger

pytestmark = [pytest.mark.system]

REPO = Path(__file__).resolve().parents[2]


def _in_own_network_namespace(*args: str, timeout_s: float = 240.0) -> dict[str, Any]:
    """Run spoof_flight in a fresh network namespace (only its loopback) and read its verdict."""
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs root, unshare and ip for a network namespace of its own")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, timeout=30, check=False)
    if probe.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {probe.stderr.decode(errors='replace').strip()}")
    inner = f"ip link set lo up && exec {sys.executable} -m tests.system.spoof_flight " + " ".join(args)
    proc = subprocess.run(["unshare", "-n", "sh", "-c", inner], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s, check=False)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    result: dict[str, Any] = json.loads(lines[-1])
    return result


def _assert_flight_unharmed(r: dict[str, Any]) -> None:
    assert r["collisions"] == 0, r["crash_causes"]
    assert r["completed"] and r["exit_status"] == 0 and r["arrived"] == r["vehicles"], r["stop_reason"]
    assert r["forged_sent"] > 100  # the forger was at work for the whole flock phase


@pytest.mark.timeout(300)
def test_a_forged_source_address_and_system_id_are_rejected_on_a_signed_link() -> None:
    r = _in_own_network_namespace("--forger", "raw", "--signed")
    _assert_flight_unharmed(r)
    assert r["bad_packets"] == r["forged_sent"]  # unsigned or another key's: dropped by the decoder
    assert all(v == {} for v in r["rejected"].values())  # nothing forged got as far as the checks


@pytest.mark.timeout(300)
def test_a_forged_source_address_and_system_id_are_detected_on_an_unsigned_link() -> None:
    """The forger's packets come from vehicle 1's own address: only plausibility can tell. The
    ones stamped ahead fail the clock check, the others the displacement check (25 m in a
    few ms); a forged sample older than the vehicle's newest is dropped as reordering."""
    r = _in_own_network_namespace("--forger", "raw")
    _assert_flight_unharmed(r)
    rejected = r["rejected"]
    assert set(rejected["px4-1"]) == {"clock_ahead", "jump"}
    assert sum(rejected["px4-1"].values()) + r["positions_dropped"]["px4-1"] >= r["forged_sent"] - 2
    assert all(rejected[v] == {} for v in rejected if v != "px4-1")  # no genuine sample refused
    (source, count), = r["rejected_sources"]["px4-1"].items()
    assert source.startswith("127.0.0.1:") and count == sum(rejected["px4-1"].values())


@pytest.mark.long
@pytest.mark.timeout(150)
async def test_a_second_socket_sending_as_the_vehicle_is_not_used() -> None:
    """The loopback forgery (no namespace needed): another port, the vehicle's system id."""
    r = await fly_with_forger("socket", signed=False)
    _assert_flight_unharmed(r)
    assert r["rejected"]["px4-1"] == {"source": r["forged_sent"]}
    assert all(r["rejected"][v] == {} for v in r["rejected"] if v != "px4-1")
    (source, count), = r["rejected_sources"]["px4-1"].items()
    assert source.startswith("127.0.0.1:") and count == r["forged_sent"]


@pytest.mark.long
@pytest.mark.timeout(400)
async def test_gnss_noise_and_a_slow_lossy_jittery_link_never_trip_the_checks() -> None:
    """2 m of GNSS noise (5 s correlation), 1 s latency, 800 ms jitter, 50 % loss each way
    (the SITL's faults, as bench/fault_matrix.py sets them): not one packet or sample of any
    vehicle rejected, from the first heartbeat through take-off, 60 s of flocking and landing."""
    faults = [
        {"kind": "link", "latency_ms": 1000.0, "jitter_ms": 800.0, "loss_fraction": 0.5},
        {"kind": "gps_noise", "std_m": 2.0, "correlation_s": 5.0},
    ]
    mission = load_on_free_ports(
        "demo.yaml",
        vehicles=[{"count": 4, "id": "px4-{n}", "url": "udpin://127.0.0.1:{port}", "port": free_port_block(4),
                   "system_id": 1}],
        failsafe={"stale_after_s": 2.8, "lost_after_s": 5.8, "min_separation_m": 1.0},
        phases={"flock": {"timeout_s": 900.0}, "takeoff": {"timeout_s": 40.0, "retries": 3},
                "mode": {"timeout_s": 8.0, "retries": 5}, "arm": {"timeout_s": 8.0, "retries": 5},
                "preflight": {"timeout_s": 30.0}, "connect": {"timeout_s": 30.0}},
        log={"tlog": False, "trace": False, "summary": False},
        sitl={"speedup": 4.0, "layout": {"type": "grid", "spacing_m": 4.0}},
    )  # fmt: skip
    flocked = [0.0]

    async def enough(flight: Flight, sim: Simulator) -> None:
        assert await sim.wait_until(lambda: flight.loop.flocking, 600.0)
        start = sim.time_s
        await sim.wait_until(lambda: sim.time_s - start >= 60.0, 120.0)
        flocked[0] = sim.time_s - start
        flight.request_stop("land", reason="the test has seen 60 s of flocking")

    report, sim, flight = await fly_against_sitl(mission, timeout_s=360.0, during=enough,
                                                 sitl_overrides={"faults": faults, "seed": 3})
    assert flocked[0] >= 60.0, report.stop_reason
    assert sim.events == []
    for fv in flight.vehicles:
        s = fv.state
        assert s.rejected == {}, (fv.spec.id, s.rejected, report.problems)
        assert s.stats.received > 300 and s.global_position is not None
    assert sum(fv.state.positions_dropped for fv in flight.vehicles) > 0  # the jitter reordered samples
    assert flight.network.bad_packets == 0
    assert not [p for p in report.problems if "rejected" in p]
