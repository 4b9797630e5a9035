"""World/config files, their one-line errors naming the field, and the sitl-sim command line."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from sitl_sim.cli import main
from sitl_sim.config import DEFAULT_HOME, PortsConfig, load_config
from swarmctl.errors import MissionError

GOOD = """
home: {lat_deg: 47.0, lon_deg: 8.0, alt_m: 400.0}
vehicles:
  - {system_id: 11, flavour: px4, start_ned_m: [0, 0]}
  - {system_id: 12, flavour: ardupilot, start_ned_m: [5, 0], origin_offset_ned_m: [100, 0, 0]}
obstacles:
  - {type: circle, center: [30, 0], radius: 3}
wind_ned_m_s: [1, 0, 0]
speedup: 4
ports: {base_port: 15000, gcs_port: 14550, bind_host: 0.0.0.0}
failsafe: {px4_offboard_loss_action: land, geofence_radius_m: 200}
faults:
  - {kind: link, vehicle: 12, loss_fraction: 0.1, latency_ms: 20}
  - {kind: motor_failure, vehicle: 11, at_s: 30}
signing_key_file: key.txt
"""


def test_full_config_file_loads(tmp_path: Path) -> None:
    (tmp_path / "key.txt").write_text("my passphrase\n")
    f = tmp_path / "world.yaml"
    f.write_text(GOOD)
    cfg = load_config(f)
    assert cfg.system_ids == (11, 12)
    assert [v.flavour for v in cfg.vehicles] == ["px4", "ardupilot"]
    assert cfg.vehicles[1].origin_offset_ned_m == (100.0, 0.0, 0.0)
    assert cfg.home.lat_deg == 47.0 and cfg.speedup == 4.0
    assert len(cfg.obstacles) == 1 and cfg.wind_ned_m_s == (1.0, 0.0, 0.0)
    assert cfg.ports.base_port == 15000 and cfg.ports.gcs_port == 14550
    assert cfg.ports.bind_host == "0.0.0.0" and cfg.ports.target_host == "127.0.0.1"
    assert cfg.failsafe.px4_offboard_loss_action == "land"
    assert [f.kind for f in cfg.faults] == ["link", "motor_failure"]
    assert cfg.signing_key is not None and len(cfg.signing_key) == 32


def test_layout_form(tmp_path: Path) -> None:
    f = tmp_path / "w.yaml"
    f.write_text("vehicles: {count: 9, layout: {type: grid, spacing_m: 4}, flavour: ardupilot}\n")
    cfg = load_config(f)
    assert cfg.system_ids == tuple(range(1, 10))
    assert cfg.vehicles[4].start_ned_m == (4.0, 4.0, 0.0)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("vehicles: [{flavour: inav}]", "vehicles[0].flavour"),
        ("vehicles: [{system_id: 1}, {system_id: 1}]", "vehicles[1].system_id"),
        ("vehicles: {count: 2}\nports: {base_port: 70000}", "ports.base_port"),
        ("vehicles: {count: 2}\nfaults: [{kind: gremlins}]", "faults[0].kind"),
        ("vehicles: {count: 2}\nspeedup: -1", "speedup"),
        ("vehicles: {count: 2}\ncolour: red", "colour"),
        (
            "vehicles: {count: 2}\nobstacles: [{type: circle, center: [0, 0], radius: -2}]",
            "obstacles[0].radius",
        ),
        ("vehicles: {count: 2}\nsigning_key_file: nope.key", "signing_key_file"),
        ("home: {lat_deg: 123}\nvehicles: {count: 1}", "home.lat_deg"),
        ("speedup: 2", "vehicles"),
        ("vehicles: [{start_ned_m: [0, 0, 0, 0]}]", "vehicles[0].start_ned_m"),
        ("vehicles: [{start_ned_m: [0, x]}]", "vehicles[0].start_ned_m[1]"),
        ("vehicles: {count: 2}\nwind_ned_m_s: 3", "wind_ned_m_s"),
        ("vehicles: {count: 2}\nports: {gcs_port: -1}", "ports.gcs_port"),
        ("vehicles: {count: 2}\nfailsafe: {geofence_radus_m: 5}", "failsafe.geofence_radus_m"),
        ("vehicles: {count: 2}\nfaults: [{vehicle: 1}]", "faults[0].kind"),
        ("vehicles: [1, 2", "yaml"),
    ],
)
def test_bad_config_names_the_field(tmp_path: Path, text: str, field: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(MissionError) as info:
        load_config(f)
    assert info.value.field.startswith(field)
    assert "\n" not in str(info.value) and str(f) in str(info.value)


def test_null_sections_and_entries_take_the_defaults(tmp_path: Path) -> None:
    f = tmp_path / "w.yaml"
    f.write_text("home:\nvehicles: [~, {system_id: 7}]\nports:\nfailsafe:\nfaults:\n")
    cfg = load_config(f)
    assert cfg.system_ids == (1, 7) and cfg.vehicles[0].start_ned_m == (0.0, 0.0, 0.0)
    assert cfg.home == DEFAULT_HOME and cfg.ports == PortsConfig() and cfg.faults == ()


def test_cli_bad_option_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--vehicles", "3", "--flavour", "betaflight"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "flavour" in err and "Traceback" not in err
    assert main(["--vehicles", "0"]) == 2
    assert main(["--home", "1,2"]) == 2


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_banner_and_clean_shutdown(sig: int) -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl_sim",
            "--vehicles",
            "3",
            "--base-port",
            "0",
            "--flavour",
            "px4,ardupilot,px4",
            "--speedup",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stdout is not None
    lines = [proc.stdout.readline() for _ in range(4)]
    assert [ln.split()[3] for ln in lines[:3]] == ["1", "2", "3"]  # "vehicle i sysid N"
    assert "ardupilot" in lines[1] and "udp 127.0.0.1:" in lines[0]
    assert "3 vehicles ready" in lines[3]
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "stopped after" in out and "Traceback" not in err


def test_the_documented_example_file_loads(tmp_path: Path) -> None:
    doc = (Path(__file__).resolve().parents[2] / "docs" / "sitl.md").read_text()
    example = doc.split("```yaml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "swarm.key").write_text("correct horse battery staple\n")
    f = tmp_path / "world.yaml"
    f.write_text(example)
    cfg = load_config(f)
    assert cfg.system_ids == (1, 2)
    assert len(cfg.obstacles) == 5 and len(cfg.faults) == 7
    assert cfg.faults[2].correlation_s == 5.0  # the time-correlated GPS noise row
    assert (cfg.faults[5].kind, cfg.faults[5].sensor, cfg.faults[6].at_s) == ("sensor_failure", "mag", 60.0)
    assert cfg.failsafe.geofence_radius_m == 300 and cfg.signing_key is not None


async def test_a_dying_step_loop_ends_the_cli_instead_of_hanging(monkeypatch: pytest.MonkeyPatch) -> None:
    from sitl_sim import cli
    from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
    from sitl_sim.simulator import Simulator

    calls = {"n": 0}
    real_step = Simulator.step

    def failing_step(self: Simulator) -> None:
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("boom in the world step")
        real_step(self)

    monkeypatch.setattr(Simulator, "step", failing_step)
    cfg = SimConfig(vehicles=(VehicleConfig(1),), ports=PortsConfig(base_port=0), speedup=20)
    with pytest.raises(RuntimeError, match="boom"):
        await cli._serve(cfg, True, None, 1.0)
