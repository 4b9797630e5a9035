"""`swarmctl check`: summary and exit 0 for a valid mission, one error line and exit 2 otherwise."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from swarmctl.cli import main

REPO = Path(__file__).resolve().parents[1]

VALID = """
name: small
origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 400}
vehicles:
  - {id: a, url: "udpin://127.0.0.1:14540", system_id: 1}
  - {id: b, url: "udpin://127.0.0.1:14540", system_id: 2, autopilot: ardupilot, altitude_m: 14}
waypoints: [{north_m: 30, east_m: 0}]
geofence: {polygon: [[-50, -50], [50, -50], [50, 50], [-50, 50]], ceiling_m: 40}
mqtt: {port: 1884}
"""


def test_valid_mission_prints_summary_and_exits_0(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "small.yaml"
    path.write_text(VALID)
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "mission 'small' is valid" in out
    assert "2 (1 ardupilot, 1 px4) on 1 link(s), 1 shared" in out
    assert "2 layers 10-14 m" in out
    assert "ceiling 40 m" in out
    assert "127.0.0.1:1884" in out


def test_quiet_prints_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "small.yaml"
    path.write_text(VALID)
    assert main(["check", "-q", str(path)]) == 0
    assert capsys.readouterr().out == ""


def test_invalid_mission_is_one_line_and_exit_2(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(VALID.replace("system_id: 2", "system_id: 1"))
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0] == (f"swarmctl check: error: {path}: vehicles[1].system_id: system id 1 of "
                        "'b' is already used by 'a'; system ids must be unique in the swarm")


def test_real_cli_process_missing_file_no_traceback(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "check", str(tmp_path / "missing.yaml")],
        capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().endswith("missing.yaml: no such mission file")


def test_real_cli_process_on_the_demo_mission() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "check", str(REPO / "missions" / "demo.yaml")],
        capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "6 (6 px4)" in proc.stdout


def test_verbose_lists_vehicles_and_waypoints(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "small.yaml"
    path.write_text(VALID)
    assert main(["check", "-v", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [ln.split() for ln in lines if ln.startswith("  a ") or ln.startswith("  b ")]
    assert rows == [["a", "1", "px4", "10", "no", "udpin://127.0.0.1:14540"],
                    ["b", "2", "ardupilot", "14", "no", "udpin://127.0.0.1:14540"]]
    assert any(ln.split() == ["wp0", "30.0", "0.0", "5"] for ln in lines)


# ------------------------------------------------------------------ link signing (issue 11)

UNSIGNED_LAN = """
name: lan
origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 400}
vehicles:
  - {id: a, url: "udpin://0.0.0.0:14540", system_id: 1}
  - {id: b, url: "udpin://127.0.0.1:14541", system_id: 2}
waypoints: [{north_m: 30, east_m: 0}]
"""


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("command", ["check", "fly"])
def test_an_unsigned_link_off_loopback_is_refused_by_check_and_fly(
        command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "lan.yaml"
    path.write_text(UNSIGNED_LAN)
    code, out, err = _run([command, str(path)], capsys)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"swarmctl {command}: error: {path}: vehicles[0].url: 'a' would fly "
                               "unsigned on udpin://0.0.0.0:14540, which is not a loopback link")
    assert "swarmctl keygen PATH" in lines[0] and "`signing: off`" in lines[0]


@pytest.mark.parametrize("url", ["udpin://:14540", "udpout://10.0.0.2:14550", "tcp://192.168.1.5:5760",
                                 "tcpin://0.0.0.0:5760", "serial:///dev/ttyUSB0:57600",
                                 "udpin://gcs.example.org:14540"])
def test_what_is_not_loopback(url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "lan.yaml"
    path.write_text(UNSIGNED_LAN.replace("udpin://0.0.0.0:14540", url))
    code, _, err = _run(["check", str(path)], capsys)
    assert code == 2 and "is not a loopback link" in err


@pytest.mark.parametrize("url", ["udpin://127.0.0.1:14540", "udpin://127.0.1.2:14540", "udpin://[::1]:14540",
                                 "udpin://localhost:14540", "tcp://127.0.0.1:5760"])
def test_loopback_links_may_fly_unsigned(url: str, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "lo.yaml"
    path.write_text(UNSIGNED_LAN.replace("udpin://0.0.0.0:14540", url))
    code, out, err = _run(["check", str(path)], capsys)
    assert code == 0 and err == ""
    assert "signing     auto: 2 of 2 vehicles unsigned (loopback only)" in out


@pytest.mark.parametrize("value", ["off", "'off'", "false"])
def test_signing_off_flies_unsigned_with_a_warning(value: str, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "lan.yaml"
    path.write_text(UNSIGNED_LAN + f"signing: {value}\n")  # bare off is YAML's false: the same
    code, out, err = _run(["check", str(path)], capsys)
    assert code == 0
    assert err.strip().splitlines() == [
        f"swarmctl check: warning: {path}: signing: off: udpin://0.0.0.0:14540 (a) is not loopback "
        "and unsigned: anyone who reaches it can command the vehicles and forge their telemetry"]
    assert "signing     off: 2 of 2 vehicles unsigned, 1 of them not on loopback" in out
    code, out, err = _run(["check", "-q", str(path)], capsys)
    assert code == 0 and out == "" and "warning" in err  # warnings even when quiet


def test_signing_required_refuses_unsigned_loopback_and_off_refuses_keys(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(VALID + "signing: required\n")
    code, _, err = _run(["check", str(path)], capsys)
    assert code == 2 and "vehicles[0].signing_key_file: 'a' has no signing key and signing is required" in err
    key = tmp_path / "k.key"
    assert main(["keygen", str(key)]) == 0
    signed = VALID.replace("system_id: 1}", "system_id: 1, signing_key_file: k.key}").replace(
        "altitude_m: 14}", "altitude_m: 14, signing_key_file: k.key}")
    path.write_text(signed + "signing: off\n")
    code, _, err = _run(["check", str(path)], capsys)
    assert code == 2 and "signing: is off, but 'a' has a signing key (vehicles[0].signing_key_file)" in err
    path.write_text(signed + "signing: required\n")
    code, out, err = _run(["check", str(path)], capsys)
    assert code == 0 and err == "" and "signing     required: every link signed" in out


def test_keygen_writes_an_owner_only_key_and_never_overwrites_without_force(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import os
    import re
    import stat

    key = tmp_path / "swarm.key"
    old_umask = os.umask(0)  # even with a permissive umask
    try:
        code, out, _ = _run(["keygen", str(key)], capsys)
    finally:
        os.umask(old_umask)
    assert code == 0 and str(key.resolve()) in out
    text = key.read_text()
    assert re.fullmatch(r"[0-9a-f]{64}\n", text) and text.strip() not in out  # never printed
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    code, _, err = _run(["keygen", str(key)], capsys)
    assert code == 2 and "exists; not overwritten (use --force to replace it)" in err
    assert key.read_text() == text
    key.chmod(0o644)
    assert _run(["keygen", "--force", str(key)], capsys)[0] == 0
    assert key.read_text() != text and stat.S_IMODE(key.stat().st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["swarm.key"]  # no temporary file left
    link = tmp_path / "link.key"
    link.symlink_to(tmp_path / "elsewhere")
    code, _, err = _run(["keygen", str(link)], capsys)
    assert code == 2 and not (tmp_path / "elsewhere").exists()  # a symlink is not followed


def test_check_warns_about_a_key_file_others_can_read(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    key = tmp_path / "k.key"
    assert main(["keygen", str(key)]) == 0
    path = tmp_path / "lan.yaml"
    path.write_text(UNSIGNED_LAN.replace("system_id: 1}", "system_id: 1, signing_key_file: k.key}")
                    .replace("system_id: 2}", "system_id: 2, signing_key_file: k.key}"))
    code, out, err = _run(["check", str(path)], capsys)
    assert code == 0 and err == "" and "signing     auto: every link signed" in out
    key.chmod(0o640)
    code, _, err = _run(["check", str(path)], capsys)
    assert code == 0
    assert err.strip().splitlines() == [
        f"swarmctl check: warning: {path}: signing key file {key} is readable or writable by group "
        f"or others (mode 0640); restrict it: chmod 600 {key}"]
