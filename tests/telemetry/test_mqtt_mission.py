"""The mission's ``mqtt`` section: TLS files, the password, the command allow-list, bounds,
and the warnings ``swarmctl check`` prints for what is valid but unsafe."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from swarmctl.cli import main
from swarmctl.errors import MissionError
from swarmctl.mission import MqttSpec, MqttTlsSpec, parse_mission
from swarmctl.mission.mqtt import mqtt_warnings
from tests.conftest import OPENSSL, Pki


def doc(**mqtt: Any) -> dict[str, Any]:
    return {
        "name": "m",
        "origin": {"lat_deg": 47.4, "lon_deg": 8.5, "alt_m": 400.0},
        "vehicles": [{"id": "a", "url": "udpin://127.0.0.1:14540", "system_id": 1}],
        "waypoints": [{"north_m": 30, "east_m": 0}],
        "mqtt": mqtt,
    }


def spec(tmp_path: Path, **mqtt: Any) -> MqttSpec:
    m = parse_mission(doc(**mqtt), tmp_path / "m.yaml")
    assert m.mqtt is not None
    return m.mqtt


def refusal(tmp_path: Path, **mqtt: Any) -> MissionError:
    with pytest.raises(MissionError) as info:
        parse_mission(doc(**mqtt), tmp_path / "m.yaml")
    assert "\n" not in str(info.value)
    return info.value


def secret(tmp_path: Path, text: str = "s3cret\n", mode: int = 0o600, name: str = "pw") -> Path:
    path = tmp_path / name
    path.write_text(text)
    path.chmod(mode)
    return path


def test_defaults_plain_tcp_no_login_commands_off(tmp_path: Path) -> None:
    s = spec(tmp_path)
    assert (s.port, s.tls, s.username, s.password) == (1883, None, "", None)
    assert not s.commands and s.allow == () and s.senders("land") == ()
    assert (s.max_payload_bytes, s.max_json_depth) == (4096, 8)
    assert mqtt_warnings(s) == []


def test_a_whole_secure_section(tmp_path: Path, pki: Pki) -> None:
    (tmp_path / "certs").mkdir()
    for p in (pki.ca, pki.client_cert, pki.client_key):
        (tmp_path / "certs" / p.name).write_bytes(p.read_bytes())
    (tmp_path / "certs" / "client.key").chmod(0o600)
    secret(tmp_path, "  gcs-pw \n")
    s = spec(tmp_path, host="broker.example", username="gcs", password_file="pw",
             tls={"ca_file": "certs/ca.crt", "cert_file": "certs/client.crt",
                  "key_file": "certs/client.key"},
             commands={"allow": {"land": ["alice", "ops-console"], "hold": ["alice", "bob", "alice"]}},
             max_payload_bytes=1024, max_json_depth=4)
    assert s.port == 8883  # the TLS port by default
    assert s.tls == MqttTlsSpec(tmp_path / "certs/ca.crt", tmp_path / "certs/client.crt",
                                tmp_path / "certs/client.key", True)
    assert s.password == "gcs-pw" and s.password_source == f"file:{tmp_path / 'pw'}"
    assert "gcs-pw" not in repr(s)
    assert s.commands and s.senders("land") == ("alice", "ops-console")
    assert s.senders("hold") == ("alice", "bob") and s.senders("rtl") == ()
    assert (s.max_payload_bytes, s.max_json_depth) == (1024, 4)
    assert mqtt_warnings(s) == []


def test_tls_shorthands_and_an_explicit_port(tmp_path: Path) -> None:
    assert spec(tmp_path, tls=True).tls == MqttTlsSpec()
    assert spec(tmp_path, tls=True, port=18883).port == 18883
    assert spec(tmp_path, tls=False).tls is None
    assert spec(tmp_path, tls={"enabled": False, "ca_file": "nowhere"}).tls is None
    assert spec(tmp_path, tls={"check_hostname": False}).tls == MqttTlsSpec(check_hostname=False)


def test_commands_enabled_false_keeps_the_list_and_refuses_everything(tmp_path: Path) -> None:
    s = spec(tmp_path, commands={"enabled": False, "allow": {"land": ["alice"]}})
    assert not s.commands and s.senders("land") == ("alice",)
    assert not spec(tmp_path, commands=False).commands


@pytest.mark.parametrize(
    ("mqtt", "field", "reason"),
    [
        ({"password": "s3cret", "username": "gcs"}, "mqtt.password",
         "inline passwords are not allowed; use password_file or password_env"),
        ({"passwd": "x"}, "mqtt.passwd", "unknown key"),
        ({"commands": True}, "mqtt.commands", "true alone would obey anyone"),
        ({"commands": "yes"}, "mqtt.commands", "expected false or a mapping"),
        ({"commands": {}}, "mqtt.commands.allow", "required"),
        ({"commands": {"allow": {}}}, "mqtt.commands.allow", "name at least one action"),
        ({"commands": {"allow": {"pause": ["a"]}}}, "mqtt.commands.allow.pause", "unknown key"),
        ({"commands": {"allow": {"land": []}}}, "mqtt.commands.allow.land", "an empty list"),
        ({"commands": {"allow": {"land": "alice"}}}, "mqtt.commands.allow.land", "expected a list"),
        ({"commands": {"allow": {"land": ["a/b"]}}}, "mqtt.commands.allow.land[0]", "one MQTT topic level"),
        ({"commands": {"allow": {"land": ["ok", "#"]}}}, "mqtt.commands.allow.land[1]", "contains '#'"),
        ({"commands": {"allow": {"land": [3]}}}, "mqtt.commands.allow.land[0]", "expected a sender"),
        ({"commands": {"allow": {"land": ["x" * 257]}}}, "mqtt.commands.allow.land[0]", "longer than 256"),
        ({"commands": {"allow": {"land": ["a"]}, "deny": {}}}, "mqtt.commands.deny", "unknown key"),
        ({"tls": "on"}, "mqtt.tls", "expected true, false or a mapping"),
        ({"tls": {"key_file": "k.pem"}}, "mqtt.tls.key_file", "needs cert_file"),
        ({"tls": {"ca_file": "missing.pem"}}, "mqtt.tls.ca_file", "no such CA file"),
        ({"tls": {"ca": "x"}}, "mqtt.tls.ca", "unknown key"),
        ({"max_payload_bytes": 10}, "mqtt.max_payload_bytes", "at least 64"),
        ({"max_json_depth": 0}, "mqtt.max_json_depth", "at least 1"),
        ({"password_env": "MQTT_PW_NOT_SET_ANYWHERE", "username": "gcs"}, "mqtt.password_env",
         "environment variable MQTT_PW_NOT_SET_ANYWHERE is not set"),
        ({"password_file": "missing", "username": "gcs"}, "mqtt.password_file", "no such password file"),
        ({"password_file": "pw", "password_env": "X", "username": "gcs"}, "mqtt.password_env",
         "not both"),
    ],
)
def test_refusals(tmp_path: Path, mqtt: dict[str, Any], field: str, reason: str) -> None:
    err = refusal(tmp_path, **mqtt)
    assert err.field == field and reason in err.reason, (err.field, err.reason)


def test_the_inline_password_refusal_is_one_line_without_the_password(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("name: m\norigin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 400}\n"
                    "vehicles: [{id: a, url: 'udpin://127.0.0.1:14540', system_id: 1}]\n"
                    "waypoints: [{north_m: 30, east_m: 0}]\n"
                    "mqtt: {username: gcs, password: hunter2}\n")
    done = subprocess.run([sys.executable, "-m", "swarmctl", "check", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == (f"swarmctl check: error: {path}: mqtt.password: inline passwords are "
                           "not allowed; use password_file or password_env\n")
    assert "hunter2" not in done.stderr


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        ("", "is empty"),
        (" \n\n", "is empty"),
        ("one\ntwo\n", "more than one line"),
        ("x" * 1025, "more than the 1 KiB a password file may have"),
    ],
)
def test_password_file_refusals(tmp_path: Path, content: str, reason: str) -> None:
    secret(tmp_path, content)
    err = refusal(tmp_path, username="gcs", password_file="pw")
    assert err.field == "mqtt.password_file" and reason in err.reason


def test_a_password_file_that_is_not_text_or_not_a_file(tmp_path: Path) -> None:
    (tmp_path / "pw").write_bytes(b"\xff\xfe\x00s3cret")
    assert "UTF-16" in refusal(tmp_path, username="gcs", password_file="pw").reason
    os.mkfifo(tmp_path / "fifo")  # never blocks: refused before it is opened for reading
    assert "a FIFO" in refusal(tmp_path, username="gcs", password_file="fifo").reason


def test_password_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GCS_PW", "from-env")
    s = spec(tmp_path, username="gcs", password_env="GCS_PW")
    assert s.password == "from-env" and s.password_source == "env:GCS_PW" and s.password_file is None
    monkeypatch.setenv("GCS_PW", "  ")
    assert "is empty" in refusal(tmp_path, username="gcs", password_env="GCS_PW").reason
    monkeypatch.setenv("GCS_PW", "from-env")
    assert refusal(tmp_path, password_env="GCS_PW").field == "mqtt.username"


def test_tls_files_are_checked_when_the_mission_is(tmp_path: Path, pki: Pki) -> None:
    not_pem = tmp_path / "notes.txt"
    not_pem.write_text("hello\n")
    err = refusal(tmp_path, tls={"ca_file": str(not_pem)})
    assert err.field == "mqtt.tls.ca_file" and "no PEM certificate could be loaded" in err.reason
    err = refusal(tmp_path, tls={"cert_file": str(not_pem), "key_file": str(pki.client_key)})
    assert err.field == "mqtt.tls.cert_file" and "no PEM certificate" in err.reason
    err = refusal(tmp_path, tls={"cert_file": str(pki.client_cert), "key_file": str(not_pem)})
    assert err.field == "mqtt.tls.key_file" and "no PEM private key" in err.reason
    err = refusal(tmp_path, tls={"cert_file": str(pki.client_cert),
                                 "key_file": str(pki.file("server.key"))})
    assert err.field == "mqtt.tls.key_file" and "does not belong to the certificate" in err.reason
    err = refusal(tmp_path, tls={"cert_file": str(pki.client_cert)})
    assert err.field == "mqtt.tls.cert_file" and "no private key in it" in err.reason
    encrypted = tmp_path / "encrypted.key"
    subprocess.run([OPENSSL, "pkey", "-in", str(pki.client_key), "-out", str(encrypted),
                    "-aes256", "-passout", "pass:abc"], check=True, capture_output=True, timeout=60)
    err = refusal(tmp_path, tls={"cert_file": str(pki.client_cert), "key_file": str(encrypted)})
    assert err.field == "mqtt.tls.key_file" and "the private key is encrypted" in err.reason
    # the key and the certificate in one file
    both = tmp_path / "both.pem"
    both.write_bytes(pki.client_cert.read_bytes() + pki.client_key.read_bytes())
    both.chmod(0o600)
    s = spec(tmp_path, tls={"ca_file": str(pki.ca), "cert_file": str(both)})
    assert s.tls is not None and s.tls.key_file is None


def test_warnings_for_what_is_valid_but_unsafe(tmp_path: Path, pki: Pki) -> None:
    secret(tmp_path, mode=0o644)
    loose = spec(tmp_path, host="broker.example", username="gcs", password_file="pw",
                 commands={"allow": {"land": ["alice"]}})
    assert mqtt_warnings(loose) == [
        f"mqtt.password_file: {tmp_path / 'pw'} is readable by its group and others (mode 0644); "
        f"chmod 600 {tmp_path / 'pw'}",
        "mqtt.tls: the broker password crosses the network to broker.example in clear text; "
        "enable tls",
        "mqtt.tls: operator commands from broker.example arrive without TLS; anyone on the path "
        "can forge or change them; enable tls",
    ]
    (tmp_path / "pw").chmod(0o640)
    assert "readable by its group (mode 0640)" in mqtt_warnings(spec(
        tmp_path, username="gcs", password_file="pw"))[0]
    anonymous = spec(tmp_path, commands={"allow": {"hold": ["alice"]}})  # loopback: no TLS warning
    assert mqtt_warnings(anonymous) == [
        "mqtt.commands: the controller logs in anonymously; a broker that lets it in lets anyone "
        "in, and only the broker's ACL (docs/telemetry.md) vouches for a sender"]
    key = tmp_path / "client.key"
    key.write_bytes(pki.client_key.read_bytes())
    key.chmod(0o604)
    unchecked = spec(tmp_path, tls={"cert_file": str(pki.client_cert), "key_file": str(key),
                                    "check_hostname": False})
    assert mqtt_warnings(unchecked) == [
        f"mqtt.tls.key_file: {key} (a private key) is readable by others (mode 0604); chmod 600 {key}",
        "mqtt.tls.check_hostname: false: any server with a certificate from the CA can pose as "
        "the broker"]


def test_check_prints_the_warnings_on_stderr_and_still_succeeds(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    secret(tmp_path, mode=0o644)
    path = tmp_path / "m.yaml"
    path.write_text("name: m\norigin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 400}\n"
                    "vehicles: [{id: a, url: 'udpin://127.0.0.1:14540', system_id: 1}]\n"
                    "waypoints: [{north_m: 30, east_m: 0}]\n"
                    "mqtt: {username: gcs, password_file: pw, "
                    "commands: {allow: {land: [alice], hold: [alice, bob]}}}\n")
    assert main(["check", str(path)]) == 0
    out, err = capsys.readouterr()
    assert err == (f"swarmctl check: warning: {path}: mqtt.password_file: {tmp_path / 'pw'} is "
                   f"readable by its group and others (mode 0644); chmod 600 {tmp_path / 'pw'}\n")
    assert (f"mqtt        127.0.0.1:1883 'swarmctl/m' at 2 Hz, no TLS, user 'gcs' (password from "
            f"file:{tmp_path / 'pw'}), commands land: alice; hold: alice, bob") in out
    assert main(["check", "-q", str(path)]) == 0
    out, err = capsys.readouterr()
    assert out == "" and "warning:" in err
    (tmp_path / "pw").chmod(0o600)
    assert main(["check", str(path)]) == 0
    assert capsys.readouterr().err == ""


def _doc_blocks(name: str, lang: str) -> list[str]:
    text = (Path(__file__).resolve().parents[2] / "docs" / name).read_text()
    return re.findall(rf"```{lang}\n(.*?)```", text, re.S)


def test_the_documented_mqtt_examples_validate(tmp_path: Path, pki: Pki,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "certs").mkdir()
    for source, target in ((pki.ca, "ca.crt"), (pki.client_cert, "gcs.crt"), (pki.client_key, "gcs.key")):
        (tmp_path / "certs" / target).write_bytes(source.read_bytes())
        (tmp_path / "certs" / target).chmod(0o600)
    (tmp_path / "secrets").mkdir()
    secret(tmp_path / "secrets", name="gcs.password")
    monkeypatch.setenv("SWARMCTL_MQTT_PASSWORD", "from-env")
    examples = [b for b in _doc_blocks("telemetry.md", "yaml") + _doc_blocks("mission-format.md", "yaml")
                if b.startswith("mqtt:\n")]
    assert len(examples) == 3
    for example in examples:
        d = doc()
        d["mqtt"] = yaml.safe_load(example)["mqtt"]
        m = parse_mission(d, tmp_path / "m.yaml")
        assert m.mqtt is not None and m.mqtt.commands and m.mqtt.senders("land")
        if "tls" in example:  # the two whole sections; the first is the allow-list alone
            assert m.mqtt.tls is not None and m.mqtt.port == 8883 and m.mqtt.password
            assert mqtt_warnings(m.mqtt) == []
