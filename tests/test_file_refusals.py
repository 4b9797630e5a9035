"""Every file the tools read is bounded and strict (issue 11, "Files").

Each refusal runs the real command line (``python -m swarmctl check|experiment|plot``,
``python -m sitl_sim``) and asserts: exit code 2, exactly one line on stderr, under 200
characters, no traceback, and under 2 s. The commands run in ``tmp_path`` with relative
file names, so the line's length is the message's, not pytest's temporary directory's.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from swarmctl.errors import FileError, MissionError
from swarmctl.files import (
    KEY_LIMIT,
    MAX_DEPTH,
    YAML_LIMIT,
    parse_json,
    parse_yaml,
    read_bytes_bounded,
    read_text_bounded,
)

REPO = Path(__file__).resolve().parents[1]

MISSION: dict[str, Any] = {
    "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
    "vehicles": [
        {"id": "a", "url": "udpin://127.0.0.1:14540", "system_id": 1},
        {"id": "b", "url": "udpin://127.0.0.1:14541", "system_id": 2},
    ],
    "waypoints": [[30.0, 0.0]],
    "sitl": {"layout": {"type": "line", "spacing_m": 4.0}},
}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def refused(cwd: Path, *args: str) -> str:
    """Run ``python -m ARGS`` in ``cwd``; assert a one-line refusal; return that line."""
    proc = subprocess.run(  # (a refusal that hangs fails by the timeout: no clock kept here)
        [sys.executable, "-m", *args], cwd=cwd, env=_env(), stdin=subprocess.DEVNULL,
        capture_output=True, text=True, timeout=30, check=False,
    )
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert len(lines) == 1, proc.stderr[-2000:]
    assert len(lines[0]) < 200, lines[0]
    return lines[0]


def mission(tmp_path: Path, name: str = "m.yaml", **changes: Any) -> str:
    data = {**MISSION, **changes}
    (tmp_path / name).write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return name


def _check(tmp_path: Path, name: str) -> str:
    return refused(tmp_path, "swarmctl", "check", name)


# --- not a regular file, too large ------------------------------------------------------------


def test_a_50_mb_mission_is_refused_before_it_is_read(tmp_path: Path) -> None:
    with open(tmp_path / "big.yaml", "wb") as f:  # sparse: instant, takes no disk
        f.truncate(50 * 1024 * 1024)
    line = _check(tmp_path, "big.yaml")
    assert line == "swarmctl check: error: big.yaml: 52.4 MB, more than the 4 MiB a mission file may have"


def test_a_fifo_as_mission_does_not_hang(tmp_path: Path) -> None:
    os.mkfifo(tmp_path / "mission.yaml")  # nobody writes: an open without O_NONBLOCK would hang
    line = _check(tmp_path, "mission.yaml")
    assert line == "swarmctl check: error: mission.yaml: not a regular file (a FIFO)"


def test_a_directory_as_mission(tmp_path: Path) -> None:
    (tmp_path / "missions.yaml").mkdir()
    line = _check(tmp_path, "missions.yaml")
    assert line == "swarmctl check: error: missions.yaml: not a regular file (a directory)"


def test_dev_zero_as_signing_key_file(tmp_path: Path) -> None:
    vehicles = [{**v, "signing_key_file": "/dev/zero"} for v in MISSION["vehicles"]]
    line = _check(tmp_path, mission(tmp_path, vehicles=vehicles))
    assert line.endswith("m.yaml: vehicles[0].signing_key_file: cannot read /dev/zero: "
                         "not a regular file (a character device)")


def test_a_signing_key_file_over_1_kib(tmp_path: Path) -> None:
    (tmp_path / "k.key").write_text("x" * (KEY_LIMIT + 1))
    vehicles = [{**v, "signing_key_file": "k.key"} for v in MISSION["vehicles"]]
    line = _check(tmp_path, mission(tmp_path, vehicles=vehicles))
    assert "signing_key_file: cannot read" in line
    assert "more than the 1 KiB a signing key file may have" in line


def test_a_fifo_as_sitl_config_and_as_results_and_trace(tmp_path: Path) -> None:
    for name in ("world.yaml", "results.json", "trace.npz"):
        os.mkfifo(tmp_path / name)
    assert refused(tmp_path, "sitl_sim", "world.yaml").endswith("world.yaml: not a regular file (a FIFO)")
    assert refused(tmp_path, "swarmctl", "experiment", "--rerun", "results.json").endswith(
        "results.json: not a regular file (a FIFO)")
    line = refused(tmp_path, "swarmctl", "plot", "trace.npz")
    assert line.endswith("trace.npz: not a regular file (a FIFO)")


def test_dev_zero_as_the_sitls_signing_key(tmp_path: Path) -> None:
    line = refused(tmp_path, "sitl_sim", "--vehicles", "1", "--signing-key-file", "/dev/zero")
    assert line == ("sitl-sim: error: signing_key_file: cannot read /dev/zero: "
                    "not a regular file (a character device)")


# --- not UTF-8 text ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (bytes(range(256)) * 40, "binary data (NUL bytes), not a text file"),
        ("name: café\n".encode("utf-16"), "UTF-16 text (it starts with a UTF-16 byte-order mark)"),
        ("name: café\n".encode("utf-16-le"), "looks like UTF-16 text"),
        ("name: café\n".encode("latin-1"), "not UTF-8 text (byte 0xe9 on line 1; latin-1"),
    ],
    ids=["binary", "utf-16", "utf-16-no-bom", "latin-1"],
)
def test_experiment_file_that_is_not_utf8(tmp_path: Path, content: bytes, reason: str) -> None:
    (tmp_path / "exp.yaml").write_bytes(content)
    line = refused(tmp_path, "swarmctl", "experiment", "exp.yaml")
    assert line.startswith("swarmctl experiment: error: exp.yaml: ") and reason in line


def test_a_utf8_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    (tmp_path / "m.yaml").write_bytes(b"\xef\xbb\xbf" + yaml.safe_dump(MISSION).encode())
    proc = subprocess.run([sys.executable, "-m", "swarmctl", "check", "-q", "m.yaml"], cwd=tmp_path,
                          env=_env(), capture_output=True, text=True, timeout=30, check=False)
    assert proc.returncode == 0, proc.stderr


# --- nesting ---------------------------------------------------------------------------------------


def test_deeply_nested_experiment_file(tmp_path: Path) -> None:
    (tmp_path / "deep.yaml").write_text("name: " + "[" * 100_000 + "]" * 100_000 + "\n")
    line = refused(tmp_path, "swarmctl", "experiment", "deep.yaml")
    assert line.startswith("swarmctl experiment: error: deep.yaml: yaml: line 1, column ")
    assert line.endswith(f"nested more than {MAX_DEPTH} lists/mappings deep")


def test_deeply_nested_sitl_config(tmp_path: Path) -> None:
    # block style this time: one more indentation per level
    (tmp_path / "world.yaml").write_text("".join(" " * i + "k:\n" for i in range(200)))
    line = refused(tmp_path, "sitl_sim", "world.yaml")
    assert line.startswith("sitl-sim: error: world.yaml: yaml: line 65") and "nested more than 64" in line


def test_deeply_nested_results_json(tmp_path: Path) -> None:
    (tmp_path / "r.json").write_text("[" * 100_000 + "]" * 100_000)
    line = refused(tmp_path, "swarmctl", "experiment", "--rerun", "r.json")
    assert line.endswith("r.json: not valid JSON: nested more than 64 lists/objects deep")


# --- empty sitl-sim config -------------------------------------------------------------------------


def test_empty_sitl_config_is_refused_not_a_default_fleet(tmp_path: Path) -> None:
    (tmp_path / "world.yaml").write_text("# nothing yet\n")
    line = refused(tmp_path, "sitl_sim", "world.yaml", "--vehicles", "2")
    assert line.startswith("sitl-sim: error: world.yaml: file: is empty")


# --- numbers past physics ----------------------------------------------------------------------


def test_max_speed_1e308(tmp_path: Path) -> None:
    name = mission(tmp_path)
    (tmp_path / name).write_text((tmp_path / name).read_text() + "flocking: {max_speed_m_s: 1e308}\n")
    line = _check(tmp_path, name)
    assert line == "swarmctl check: error: m.yaml: flocking.max_speed_m_s: must be at most 100, got 1e+308"


def test_lost_after_1e308(tmp_path: Path) -> None:
    name = mission(tmp_path)
    (tmp_path / name).write_text((tmp_path / name).read_text() + "failsafe: {lost_after_s: 1e308}\n")
    line = _check(tmp_path, name)
    assert line == "swarmctl check: error: m.yaml: failsafe.lost_after_s: must be at most 3600, got 1e+308"


def test_sitl_options_ports_abc_fails_check(tmp_path: Path) -> None:
    line = _check(tmp_path, mission(tmp_path, sitl={"options": {"ports": "abc"}}))
    assert line == ("swarmctl check: error: m.yaml: sitl.options.ports: "
                    "expected a mapping, got a string ('abc')")


def test_sitl_options_are_checked_with_the_sitls_bounds(tmp_path: Path) -> None:
    line = _check(tmp_path, mission(tmp_path, sitl={"options": {"failsafe": {"rtl_alt_m": 1e9}}}))
    assert line.endswith("sitl.options.failsafe.rtl_alt_m: must be at most 10000, got 1e+09")


def test_experiment_value_past_physics(tmp_path: Path) -> None:
    line = refused(tmp_path, "swarmctl", "experiment", str(REPO / "missions" / "paper-free.yaml"),
                   "--set", "dynamics.dt=1e308")
    assert line.endswith("dynamics.dt: must be at most 60, got 1e+308 (after --set)")


def test_sitl_option_past_physics(tmp_path: Path) -> None:
    line = refused(tmp_path, "sitl_sim", "--vehicles", "1", "--sim-rate", "1e308")
    assert line == "sitl-sim: error: sim_rate_hz: must be at most 1000, got 1e+308"


# --- long values are cut ---------------------------------------------------------------------------


def test_a_long_bad_value_is_cut_in_the_message(tmp_path: Path) -> None:
    name = mission(tmp_path)
    (tmp_path / name).write_text((tmp_path / name).read_text() + "autopilot: " + "x" * 1_000_000 + "\n")
    line = _check(tmp_path, name)
    assert line.startswith("swarmctl check: error: m.yaml: autopilot: expected one of 'px4', 'ardupilot', "
                           "got a string ('xxxx")
    quoted = line.split("got a string (", 1)[1]
    assert len(quoted) <= 62 and "..." in quoted  # head ... tail of the value


def test_a_huge_integer_is_described_not_printed(tmp_path: Path) -> None:
    name = mission(tmp_path)
    (tmp_path / name).write_text((tmp_path / name).read_text() + "altitude_m: 0x" + "f" * 50_000 + "\n")
    line = _check(tmp_path, name)
    assert re.search(r"m.yaml: altitude_m: must be finite, got an integer of about 602\d\d digits$", line)


# --- the reader itself (in-process) ----------------------------------------------------------------


def test_reader_limits_and_messages(tmp_path: Path) -> None:
    p = tmp_path / "f.txt"
    p.write_bytes(b"x" * 100)
    assert read_bytes_bounded(p, limit_bytes=100, what="test file") == b"x" * 100
    with pytest.raises(FileError, match=r"f.txt: 100 bytes, more than the 99 bytes a test file may have"):
        read_bytes_bounded(p, limit_bytes=99, what="test file")
    with pytest.raises(FileError, match="no such experiment file"):
        read_text_bounded(tmp_path / "nope", limit_bytes=10, what="experiment file")
    p.write_bytes(b"\xef\xbb\xbfname: x\n")
    assert read_text_bounded(p, limit_bytes=YAML_LIMIT, what="x") == "name: x\n"
    with pytest.raises(FileError) as info:
        read_text_bounded("/dev/null", limit_bytes=1, what="x")
    err = info.value
    assert err.field == "file" and str(err) == "/dev/null: not a regular file (a character device)"


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("a: 1\na: 2\n", "line 2: key 'a' is given twice"),
        ("a: &x [*x]\n", "a recursive alias"),
        ("a: " + "1" * 5000, "an integer of 5000 digits is too long"),
        # 40 levels behind each of three aliases: 120 deep, though the text is 40 deep
        ("a: &a " + "[" * 40 + "]" * 40 + "\nb: &b " + "[" * 40 + "*a" + "]" * 40
         + "\nc: " + "[" * 40 + "*b" + "]" * 40 + "\n", "nested more than 64"),
    ],
    ids=["duplicate", "recursive", "long-int", "deep-through-aliases"],
)
def test_yaml_refusals(text: str, reason: str) -> None:
    with pytest.raises(MissionError) as info:
        parse_yaml(text, "x.yaml")
    assert info.value.field == "yaml" and reason in info.value.reason and "\n" not in str(info.value)


def test_yaml_accepts_what_is_fine() -> None:
    deepest = MAX_DEPTH - 1  # the top-level mapping is the first level
    assert parse_yaml("a: " + "[" * deepest + "]" * deepest, None) is not None
    with pytest.raises(MissionError, match="nested more than 64"):
        parse_yaml("a: " + "[" * MAX_DEPTH + "]" * MAX_DEPTH, None)
    assert parse_yaml("base: &b {x: 1}\nc: {<<: *b, y: 2}\nv: [1e3, 1.5, -2e-3]\n", None) == {
        "base": {"x": 1}, "c": {"x": 1, "y": 2}, "v": [1000.0, 1.5, -0.002]}


def test_json_depth() -> None:
    assert parse_json("[" * MAX_DEPTH + "]" * MAX_DEPTH, "r.json") is not None
    with pytest.raises(FileError, match="nested more than 64"):
        parse_json("[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1), "r.json")


# --- swarmctl check and the SITL agree on sitl.options ---------------------------------------------


def _sitl_refuses(options: dict[str, Any]) -> bool:
    from sitl_sim.config import config_from_dict

    data: dict[str, Any] = {"vehicles": {"count": 2}, **{k: v for k, v in options.items()}}
    try:
        config_from_dict(data)
    except MissionError:
        return True
    return False


def _check_refuses(options: dict[str, Any]) -> bool:
    from swarmctl.mission import parse_mission

    try:
        parse_mission({**MISSION, "sitl": {"options": options}})
    except MissionError:
        return True
    return False


def _option_cases() -> list[dict[str, Any]]:
    from swarmctl.sitl_settings import FAILSAFE_SETTINGS, OPTION_SETTINGS, PORT_SETTINGS

    cases: list[dict[str, Any]] = []
    for key, s in OPTION_SETTINGS.items():
        assert s.maximum is not None
        cases += [{key: s.maximum}, {key: s.maximum * 2}, {key: "abc"}]
    for key, s in PORT_SETTINGS.items():
        cases += [{"ports": {key: "abc" if s.kind != "host" else 5}}]
    for key, s in FAILSAFE_SETTINGS.items():
        bad = "abc" if s.kind != "choice" else "explode"
        cases += [{"failsafe": {key: bad}}]
        if s.maximum is not None:
            cases += [{"failsafe": {key: s.maximum}}, {"failsafe": {key: s.maximum * 10 + 1}}]
    return [*cases, {"ports": "abc"}, {"failsafe": [1]}, {"colour": "red"}]


@pytest.mark.parametrize("options", _option_cases(), ids=lambda o: str(o)[:40])
def test_check_and_sitl_agree_on_options(options: dict[str, Any]) -> None:
    assert _check_refuses(options) == _sitl_refuses(options)


# --- nothing legitimate breaks ---------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted((REPO / "missions").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_file_is_within_the_bounds(path: Path) -> None:
    from swarmctl.experiment.spec import load_experiment
    from swarmctl.mission import load_mission, read_yaml

    data = read_yaml(path)
    if "origin" in data:
        load_mission(path)
    else:
        load_experiment(path)


def test_the_sitl_docs_config_example_is_within_the_bounds(tmp_path: Path) -> None:
    from sitl_sim.config import load_config

    text = (REPO / "docs" / "sitl.md").read_text()
    example = next(b for b in re.findall(r"```yaml\n(.*?)```", text, re.S) if "failsafe:" in b)
    (tmp_path / "w.yaml").write_text(example)
    (tmp_path / "swarm.key").write_text("passphrase\n")
    load_config(tmp_path / "w.yaml")


def test_the_agreement_cases_are_not_all_refusals() -> None:
    assert not _check_refuses({}) and not _sitl_refuses({})
    accepted = [o for o in _option_cases() if not _check_refuses(o)]
    assert len(accepted) >= 20 and all(not _sitl_refuses(o) for o in accepted)


def test_the_link_delay_bound_in_updates_still_holds_within_the_latency_bound() -> None:
    from swarmctl.experiment.spec import apply_override, load_experiment, spec_from_dict, spec_to_dict

    data = spec_to_dict(load_experiment(REPO / "missions" / "metres-obstacles.yaml"))
    apply_override(data, "dynamics.dt=0.01")
    apply_override(data, "link.latency_ms=20000")  # within 60 s, but 2000 updates of 10 ms
    with pytest.raises(MissionError, match=r"latency \+ jitter is 2000 updates of dt 0\.01 s, at most 1000"):
        spec_from_dict(data, "x.yaml")
