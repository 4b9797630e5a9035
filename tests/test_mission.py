"""Mission validation: a valid mission parses into SI dataclasses; every mistake is one line."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmctl.errors import MissionError, UserError
from swarmctl.frames import GeoPoint, geodetic_from_ned
from swarmctl.mission import load_mission, parse_link_url, parse_mission
from swarmctl.obstacles import Circle

REPO = Path(__file__).resolve().parents[1]

ORIGIN = {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0}


def base() -> dict[str, Any]:
    return {
        "name": "t",
        "origin": dict(ORIGIN),
        "altitude_m": 10.0,
        "vehicles": [
            {"id": "a", "url": "udpin://127.0.0.1:14540", "system_id": 1},
            {"id": "b", "url": "udpin://127.0.0.1:14541", "system_id": 2},
        ],
        "waypoints": [{"north_m": 50.0, "east_m": 0.0}],
    }


def with_(**changes: Any) -> dict[str, Any]:
    d = copy.deepcopy(base())
    d.update(changes)
    return d


def error_of(data: Any, source: str | None = "m.yaml") -> MissionError:
    with pytest.raises(MissionError) as info:
        parse_mission(data, source)
    err = info.value
    assert "\n" not in str(err), "an error must be one line"
    assert isinstance(err, UserError)
    return err


# --- a valid mission ----------------------------------------------------------------------


def test_minimal_mission_gets_documented_defaults() -> None:
    m = parse_mission(base(), "m.yaml")
    assert m.origin == GeoPoint(**ORIGIN)
    assert [v.id for v in m.vehicles] == ["a", "b"]
    assert m.vehicles[0].altitude_m == 10.0
    assert m.vehicles[0].autopilot == "px4"
    assert m.control_rate_hz == 20.0
    assert m.end == "land"
    p = m.flocking.params
    assert (p.perception_radius, p.separation_range, p.avoidance_range) == (12.0, 8.0, 8.0)
    assert p.d_min == pytest.approx(3.2)
    assert p.max_speed == 3.0
    assert m.flocking.scheme == "adaptive"
    assert m.mqtt is None and m.geofence is None and m.sitl is None
    assert m.waypoints[0].arrival_radius_m == 5.0


def test_d_min_follows_the_ranges_unless_given() -> None:
    m = parse_mission(with_(flocking={"separation_range_m": 10, "avoidance_range_m": 20}))
    assert m.flocking.params.d_min == pytest.approx(4.0)
    m = parse_mission(with_(flocking={"d_min_m": 2.5}))
    assert m.flocking.params.d_min == 2.5


def test_lat_lon_waypoint_converts_to_local_ned() -> None:
    origin = GeoPoint(**ORIGIN)
    lat, lon, _ = geodetic_from_ned(np.array([100.0, -40.0, 0.0]), origin)
    m = parse_mission(with_(waypoints=[{"lat_deg": float(lat), "lon_deg": float(lon)}]))
    wp = m.waypoints[0]
    assert wp.north_m == pytest.approx(100.0, abs=0.01)
    assert wp.east_m == pytest.approx(-40.0, abs=0.01)


def test_short_waypoint_form_and_names() -> None:
    m = parse_mission(with_(waypoints=[[10, 5], {"north_m": 20, "east_m": 0, "name": "goal",
                                                  "arrival_radius_m": 3}]))
    assert (m.waypoints[0].north_m, m.waypoints[0].east_m) == (10.0, 5.0)
    assert m.waypoints[1].name == "goal" and m.waypoints[1].arrival_radius_m == 3.0


def test_count_expands_vehicles_with_ports_and_system_ids() -> None:
    # all interfaces, not loopback: unsigned only with signing: off (swarmctl/mission/signing.py)
    m = parse_mission(with_(vehicles=[{"count": 3, "id": "px4-{n}", "url": "udpin://:{port}",
                                       "port": 14600, "system_id": 5}], signing="off"))
    assert [v.id for v in m.vehicles] == ["px4-1", "px4-2", "px4-3"]
    assert [v.system_id for v in m.vehicles] == [5, 6, 7]
    assert [v.url for v in m.vehicles] == [f"udpin://0.0.0.0:{p}" for p in (14600, 14601, 14602)]


def test_shared_link_groups_vehicles_by_url() -> None:
    m = parse_mission(with_(vehicles=[
        {"id": "a", "url": "udpin://127.0.0.1:14550", "system_id": 1},
        {"id": "b", "url": "UDPIN://127.0.0.1:14550", "system_id": 2},
        {"id": "c", "url": "udpin://127.0.0.1:14551", "system_id": 3},
    ]))
    links = m.links()
    assert list(links) == ["udpin://127.0.0.1:14550", "udpin://127.0.0.1:14551"]
    assert [v.id for v in links["udpin://127.0.0.1:14550"]] == ["a", "b"]


def test_altitude_layers_per_vehicle() -> None:
    d = base()
    d["vehicles"][1]["altitude_m"] = 14.0
    m = parse_mission(d)
    assert [v.altitude_m for v in m.vehicles] == [10.0, 14.0]


def test_obstacles_parse_into_shapes() -> None:
    m = parse_mission(with_(obstacles=[{"type": "circle", "center": [20, 0], "radius": 2}]))
    assert isinstance(m.obstacles[0], Circle)


@pytest.mark.parametrize(
    ("text", "scheme", "device"),
    [
        ("udpin://0.0.0.0:14540", "udpin", "udpin:0.0.0.0:14540"),
        ("udpout://10.0.0.2:14550", "udpout", "udpout:10.0.0.2:14550"),
        ("tcp://127.0.0.1:5760", "tcp", "tcp:127.0.0.1:5760"),
        ("tcpin://0.0.0.0:5760", "tcpin", "tcpin:0.0.0.0:5760"),
        ("udp://:14540", "udpin", "udpin:0.0.0.0:14540"),
        ("serial:///dev/ttyUSB0:921600", "serial", "/dev/ttyUSB0"),
    ],
)
def test_link_urls(text: str, scheme: str, device: str) -> None:
    link = parse_link_url(text)
    assert link.scheme == scheme
    assert link.pymavlink_device == device


def test_serial_default_baud() -> None:
    link = parse_link_url("serial:///dev/ttyACM0")
    assert (link.device, link.baud) == ("/dev/ttyACM0", 57600)


# --- signing keys --------------------------------------------------------------------------


def test_signing_key_from_file_relative_to_mission(tmp_path: Path) -> None:
    (tmp_path / "key.hex").write_text("ab" * 32 + "\n")
    d = base()
    for v in d["vehicles"]:
        v["signing_key_file"] = "key.hex"
    m = parse_mission(d, tmp_path / "m.yaml")
    assert m.vehicles[0].signing_key == bytes([0xAB]) * 32
    assert m.vehicles[1].signing_key == bytes([0xAB]) * 32
    assert "ab" * 4 not in repr(m.vehicles[0]), "the key must never be printed"


def test_signing_key_passphrase_is_hashed_like_mavproxy(tmp_path: Path) -> None:
    import hashlib

    (tmp_path / "key.txt").write_text("correct horse battery staple\n")
    d = base()
    for v in d["vehicles"]:
        v["signing_key_file"] = str(tmp_path / "key.txt")
    expected = hashlib.sha256(b"correct horse battery staple").digest()
    assert parse_mission(d).vehicles[1].signing_key == expected


def test_one_signing_key_for_the_whole_swarm(tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "key.hex").write_text("ab" * 32)
    d = base()
    d["vehicles"][0]["signing_key_file"] = "key.hex"
    err = error_of(d, str(tmp_path / "m.yaml"))
    assert err.field == "vehicles[1].signing_key_file"
    assert "'b' has no signing key but 'a' has the key from file:" in err.reason
    monkeypatch.setenv("OTHER_KEY", "cd" * 32)
    d["vehicles"][1]["signing_key_env"] = "OTHER_KEY"
    err = error_of(d, str(tmp_path / "m.yaml"))
    assert err.field == "vehicles[1].signing_key_env" and "same signing key" in err.reason


def test_signing_key_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SWARM_KEY", "01" * 32)
    d = base()
    for v in d["vehicles"]:
        v["signing_key_env"] = "SWARM_KEY"
    assert parse_mission(d).vehicles[0].signing_key == bytes([1]) * 32


def test_inline_signing_key_is_refused() -> None:
    d = base()
    d["vehicles"][0]["signing_key"] = "ab" * 32
    err = error_of(d)
    assert err.field == "vehicles[0].signing_key"
    assert "inline" in err.reason


def test_signing_key_env_not_set(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NO_SUCH_KEY_VAR", raising=False)
    d = base()
    d["vehicles"][0]["signing_key_env"] = "NO_SUCH_KEY_VAR"
    assert "not set" in error_of(d).reason


@pytest.mark.parametrize(("content", "reason"), [(b"  \n", "empty"),
                                               (b"\xff\xfe\x00", "must be text")])
def test_signing_key_file_unusable(tmp_path: Path, content: bytes, reason: str) -> None:
    (tmp_path / "k").write_bytes(content)
    d = base()
    d["vehicles"][0]["signing_key_file"] = str(tmp_path / "k")
    err = error_of(d)
    assert err.field == "vehicles[0].signing_key_file" and reason in err.reason


def test_signing_key_file_missing(tmp_path: Path) -> None:
    d = base()
    d["vehicles"][0]["signing_key_file"] = "absent.key"
    err = error_of(d, str(tmp_path / "m.yaml"))
    assert err.field == "vehicles[0].signing_key_file" and "cannot read" in err.reason


# --- every class of mistake ----------------------------------------------------------------


def _mutate(path: str, value: Any) -> dict[str, Any]:
    """Set a dotted path (with [i] indices) in a copy of base(); value DELETE removes it."""
    d = base()
    node: Any = d
    parts = path.replace("[", ".").replace("]", "").split(".")
    for part in parts[:-1]:
        node = node[int(part)] if part.isdigit() else node.setdefault(part, {})
    last = parts[-1]
    if value is DELETE:
        del node[int(last) if last.isdigit() else last]
    elif last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return d


DELETE = object()


@pytest.mark.parametrize(
    ("path", "value", "field", "reason"),
    [
        # unknown keys, with the close match suggested
        ("altitude", 10, "altitude", "did you mean 'altitude_m'"),
        ("vehicles[0].sysid", 3, "vehicles[0].sysid", "unknown key"),
        ("flocking.max_speed", 3, "flocking.max_speed", "did you mean 'max_speed_m_s'"),
        ("failsafe.stale_s", 1, "failsafe.stale_s", "did you mean 'stale_after_s'"),
        # wrong types
        ("altitude_m", "ten", "altitude_m", "expected a number"),
        ("altitude_m", True, "altitude_m", "expected a number"),
        ("vehicles[0].system_id", 1.5, "vehicles[0].system_id", "expected an integer"),
        ("vehicles", {"a": 1}, "vehicles", "expected a list"),
        ("origin", [47, 8], "origin", "expected a mapping"),
        ("waypoints[0].north_m", None, "waypoints[0].north_m", "required"),
        ("log.tlog", "yes", "log.tlog", "expected true or false"),
        # missing required
        ("origin", DELETE, "origin", "required"),
        ("origin.alt_m", DELETE, "origin.alt_m", "required"),
        ("vehicles", DELETE, "vehicles", "required"),
        ("vehicles[0].url", DELETE, "vehicles[0].url", "required"),
        ("waypoints", [], "waypoints", "at least one"),
        # out of range
        ("origin.lat_deg", 95.0, "origin.lat_deg", "at most 90"),
        ("altitude_m", -5.0, "altitude_m", "greater than 0"),
        ("control_rate_hz", 1.0, "control_rate_hz", "greater than 2"),
        ("control_rate_hz", 500, "control_rate_hz", "at most 100"),
        ("vehicles[0].system_id", 0, "vehicles[0].system_id", "at least 1"),
        ("vehicles[0].system_id", 300, "vehicles[0].system_id", "at most 254"),
        ("waypoints[0].arrival_radius_m", 0, "waypoints[0].arrival_radius_m", "greater than 0"),
        ("flocking.d_min_m", 9.0, "flocking.d_min_m", "smaller than"),
        ("flocking.max_speed_m_s", 0, "flocking.max_speed_m_s", "greater than 0"),
        ("failsafe.lost_after_s", 0.5, "failsafe.lost_after_s", "at least stale_after_s"),
        # choices
        ("end", "crash", "end", "expected one of 'land', 'hold', 'rtl'"),
        ("vehicles[0].autopilot", "inav", "vehicles[0].autopilot", "'px4', 'ardupilot'"),
        ("flocking.scheme", "boids", "flocking.scheme", "'adaptive', 'conventional'"),
        # urls
        ("vehicles[0].url", "http://x:1", "vehicles[0].url", "expected udpin, udp, udpout, tcp or tcpin://HOST:PORT"),
        ("vehicles[0].url", "udpin://127.0.0.1", "vehicles[0].url", "HOST:PORT"),
        ("vehicles[0].url", "udpin://127.0.0.1:70000", "vehicles[0].url", "1..65535"),
        ("vehicles[0].url", "udpout://:14550", "vehicles[0].url", "destination host"),
        # obstacles (parsed by swarmctl.obstacles, source added)
        ("obstacles", [{"type": "blob"}], "obstacles[0].type", "expected one of"),
        ("obstacles", [{"type": "circle", "center": [0, 0], "radius": -1}],
         "obstacles[0].radius", ""),
    ],
)
def test_each_mistake_names_field_and_reason(path: str, value: Any, field: str,
                                             reason: str) -> None:
    err = error_of(_mutate(path, value))
    assert err.field == field, str(err)
    assert reason in err.reason, str(err)
    assert str(err).startswith("m.yaml: "), "the line must name the file"


def test_duplicate_vehicle_id() -> None:
    d = base()
    d["vehicles"][1]["id"] = "a"
    err = error_of(d)
    assert err.field == "vehicles[1].id" and "duplicate vehicle id 'a'" in err.reason


def test_duplicate_system_id_on_a_shared_link() -> None:
    d = base()
    d["vehicles"][1]["url"] = d["vehicles"][0]["url"]
    d["vehicles"][1]["system_id"] = 1
    err = error_of(d)
    assert err.field == "vehicles[1].system_id" and "already used" in err.reason


def test_duplicate_system_id_across_links() -> None:
    d = base()
    d["vehicles"][1]["system_id"] = 1
    assert error_of(d).field == "vehicles[1].system_id"


def test_two_urls_binding_one_port() -> None:
    d = base()
    d["vehicles"][1]["url"] = "udpin://0.0.0.0:14540"
    err = error_of(d)
    assert err.field == "vehicles[1].url" and "same port" in err.reason


def test_serial_device_with_two_baud_rates() -> None:
    d = base()
    d["vehicles"][0]["url"] = "serial:///dev/ttyUSB0:57600"
    d["vehicles"][1]["url"] = "serial:///dev/ttyUSB0:115200"
    assert "same device" in error_of(d).reason


def test_vehicle_with_the_ground_station_system_id() -> None:
    d = with_(ground_station={"system_id": 2})
    err = error_of(d)
    assert err.field == "vehicles[1].system_id" and "ground station" in err.reason


def test_count_without_placeholder_in_id() -> None:
    err = error_of(with_(vehicles=[{"count": 2, "id": "v", "url": "udpin://:1{port}",
                                    "port": 4000, "system_id": 1}]))
    assert err.field == "vehicles[0].id" and "{i} or {n}" in err.reason


def test_unknown_url_placeholder() -> None:
    err = error_of(with_(vehicles=[{"count": 2, "id": "v{i}", "url": "udpin://:{p}",
                                    "system_id": 1}]))
    assert err.field == "vehicles[0].url" and "unknown placeholder {p}" in err.reason


def test_port_placeholder_needs_port() -> None:
    err = error_of(with_(vehicles=[{"count": 2, "id": "v{i}", "url": "udpin://:{port}",
                                    "system_id": 1}]))
    assert err.field == "vehicles[0].port"


def test_waypoint_outside_the_geofence() -> None:
    d = with_(geofence={"polygon": [[-10, -10], [30, -10], [30, 10], [-10, 10]]})
    err = error_of(d)
    assert err.field == "waypoints[0]" and "outside the geofence" in err.reason


def test_altitude_above_the_ceiling() -> None:
    d = with_(geofence={"ceiling_m": 8.0})
    err = error_of(d)
    assert err.field == "altitude_m" and "above geofence.ceiling_m" in err.reason


def test_layer_altitude_above_the_ceiling_names_the_vehicle() -> None:
    d = with_(geofence={"ceiling_m": 12.0})
    d["vehicles"][1]["altitude_m"] = 15.0
    err = error_of(d)
    assert err.field == "vehicles[1].altitude_m" and "b:" in err.reason


def test_geofence_polygon_that_crosses_itself() -> None:
    d = with_(geofence={"polygon": [[0, 0], [100, 100], [100, 0], [0, 100]]})
    assert "cross" in error_of(d).reason


def test_geofence_floor_above_ceiling() -> None:
    assert error_of(with_(geofence={"ceiling_m": 20, "floor_m": 25})).field == "geofence.floor_m"


def test_waypoint_inside_an_obstacle() -> None:
    d = with_(obstacles=[{"type": "circle", "center": [50, 0], "radius": 3}])
    err = error_of(d)
    assert err.field == "waypoints[0]" and "inside obstacles[0]" in err.reason


def test_mqtt_prefix_with_wildcard_and_rate_above_control_rate() -> None:
    assert error_of(with_(mqtt={"topic_prefix": "a/#"})).field == "mqtt.topic_prefix"
    assert error_of(with_(mqtt={"rate_hz": 50})).field == "mqtt.rate_hz"


def test_mqtt_defaults_use_the_mission_name() -> None:
    m = parse_mission(with_(name="my demo", mqtt={}))
    assert m.mqtt is not None and m.mqtt.topic_prefix == "swarmctl/my-demo"
    assert m.mqtt.vehicle_topics
    m = parse_mission(with_(mqtt={"vehicle_topics": False}))
    assert m.mqtt is not None and not m.mqtt.vehicle_topics


def test_phase_limits() -> None:
    m = parse_mission(with_(phases={"mode": {"timeout_s": 2, "retries": 5}}))
    assert (m.phases.mode.timeout_s, m.phases.mode.retries) == (2.0, 5)
    assert m.phases.arm.retries == 3
    err = error_of(with_(phases={"offboard": {"timeout_s": 2}}))
    assert err.field == "phases.offboard" and "unknown key" in err.reason


# --- sitl section ----------------------------------------------------------------------------


def test_sitl_layout_explicit_start_origin_offset_and_fault() -> None:
    m = parse_mission(with_(sitl={
        "speedup": 5,
        "layout": {"type": "line", "spacing_m": 3},
        "vehicles": {"b": {"start_ne_m": [0, 20], "origin_offset_ned_m": [30, -12, 1.5]}},
        "faults": [{"vehicle": "b", "type": "link", "at_s": 10, "loss_fraction": 1.0}],
        "options": {"sim_rate_hz": 100},
    }))
    assert m.sitl is not None
    assert m.sitl.speedup == 5.0
    assert m.sitl.start("b").start_ne_m == (0.0, 20.0)
    assert m.sitl.start("a").start_ne_m == (0.0, 0.0)
    assert m.sitl.start("b").origin_offset_ned_m == (30.0, -12.0, 1.5)
    assert m.sitl.start("a").origin_offset_ned_m == (0.0, 0.0, 0.0)
    fault = m.sitl.faults[0]
    assert (fault.vehicle_id, fault.kind, fault.at_s) == ("b", "link", 10.0)
    assert fault.options == (("loss_fraction", 1.0),)
    assert m.sitl.options == (("sim_rate_hz", 100),)


def test_sitl_grid_is_centred_and_spaced() -> None:
    d = with_(vehicles=[{"count": 4, "id": "v{i}", "url": "udpin://127.0.0.1:{port}", "port": 15000,
                         "system_id": 1}],
              sitl={"layout": {"spacing_m": 5, "center_ne_m": [10, 10]}})
    m = parse_mission(d)
    assert m.sitl is not None
    starts = sorted(sv.start_ne_m for sv in m.sitl.vehicles)
    assert starts == [(7.5, 7.5), (7.5, 12.5), (12.5, 7.5), (12.5, 12.5)]


@pytest.mark.parametrize(
    ("sitl", "field", "reason"),
    [
        ({"faults": [{"vehicle": "a", "type": "explode", "at_s": 1}]}, "sitl.faults[0].type",
         "expected one of 'link'"),
        ({"faults": [{"vehicle": "a", "type": "link", "loss": 1}]}, "sitl.faults[0].loss",
         "did you mean 'loss_fraction'"),
        ({"faults": [{"vehicle": "a", "type": "link", "loss_fraction": 2}]},
         "sitl.faults[0].loss_fraction", "must be at most 1"),
        ({"options": {"sim_rate": 10}}, "sitl.options.sim_rate", "did you mean 'sim_rate_hz'"),
        ({"vehicles": {"zz": {}}}, "sitl.vehicles.zz", "no vehicle with id 'zz'"),
        ({"layout": {"type": "spiral"}}, "sitl.layout.type", "expected one of"),
        ({"wind_ned_m_s": [1, 2]}, "sitl.wind_ned_m_s", "got 2 values"),
    ],
)
def test_sitl_section_mistakes(sitl: dict[str, Any], field: str, reason: str) -> None:
    err = error_of(with_(sitl=sitl))
    assert err.field == field, str(err)
    assert reason in err.reason, str(err)


def test_sitl_obstacles_default_to_the_missions() -> None:
    obs = [{"type": "circle", "center": [20, 20], "radius": 2}]
    m = parse_mission(with_(obstacles=obs, sitl={}))
    assert m.sitl is not None and m.sitl.obstacles == m.obstacles


def test_sitl_fault_for_unknown_vehicle_suggests_one() -> None:
    err = error_of(with_(vehicles=[{"id": "px4-1", "url": "udpin://:1", "system_id": 1}],
                         sitl={"faults": [{"vehicle": "px4_1", "type": "link_silent",
                                           "at_s": 3}]}))
    assert err.field == "sitl.faults[0].vehicle" and "did you mean 'px4-1'" in err.reason


def test_sitl_starts_too_close_or_in_an_obstacle() -> None:
    err = error_of(with_(sitl={"vehicles": {"a": {"start_ne_m": [0, 0]},
                                            "b": {"start_ne_m": [0, 0.2]}}}))
    assert err.field == "sitl.vehicles.b.start_ne_m" and "closer than" in err.reason
    err = error_of(with_(obstacles=[{"type": "circle", "center": [0, 0], "radius": 10}],
                         sitl={}))
    assert "inside obstacles[0]" in err.reason


# --- files -------------------------------------------------------------------------------------


def test_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(MissionError) as info:
        load_mission(tmp_path / "nope.yaml")
    assert info.value.field == "file" and "no such mission file" in str(info.value)


def test_yaml_syntax_error_has_a_line_number(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\norigin: {lat_deg: 1\nvehicles: []\n")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert info.value.field == "yaml" and "line " in info.value.reason
    assert str(path) in str(info.value)


def test_yaml_duplicate_key_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "dup.yaml"
    path.write_text("name: x\naltitude_m: 10\naltitude_m: 20\n")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert "line 3" in info.value.reason and "twice" in info.value.reason


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.yaml"
    path.write_text("# nothing\n")
    with pytest.raises(MissionError, match="is empty"):
        load_mission(path)


def test_top_level_not_a_mapping(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(MissionError, match="expected a mapping"):
        load_mission(path)


# missions/ also holds experiment files (paper-free.yaml, ...: docs/experiments.md)
FLIGHT_MISSIONS = ("demo", "paper-metres", "ardupilot", "shared-port", "different-origins",
                   "link-loss")


@pytest.mark.parametrize("path", [REPO / "missions" / f"{name}.yaml" for name in FLIGHT_MISSIONS],
                         ids=lambda p: p.name)
def test_every_shipped_mission_validates(path: Path) -> None:
    m = load_mission(path)
    assert m.vehicles and m.waypoints


def test_the_complete_example_in_the_docs_validates() -> None:
    import re

    import yaml

    text = (REPO / "docs" / "mission-format.md").read_text()
    example = re.findall(r"```yaml\n(.*?)```", text, re.S)[0]
    m = parse_mission(yaml.safe_load(example), "docs/mission-format.md")
    assert len(m.vehicles) == 6 and m.mqtt is not None
    assert m.waypoints[1].north_m == pytest.approx(75.0, abs=0.1)


def test_mqtt_password_from_env_never_inline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MQTT_PW", " s3cret\n")
    m = parse_mission(with_(mqtt={"username": "gcs", "password_env": "MQTT_PW"}))
    assert m.mqtt is not None and m.mqtt.password == "s3cret"
    assert m.mqtt.password_source == "env:MQTT_PW" and "s3cret" not in repr(m.mqtt)
    err = error_of(with_(mqtt={"username": "gcs", "password": "s3cret"}))
    assert err.field == "mqtt.password" and "inline" in err.reason
    err = error_of(with_(mqtt={"password_env": "MQTT_PW"}))
    assert err.field == "mqtt.username" and "required" in err.reason


def test_an_experiment_file_is_recognised(tmp_path: Path) -> None:
    path = tmp_path / "exp.yaml"
    path.write_text("name: e\nunits: unit\nworld: {size: [1200, 700]}\nswarm: {drones: 10}\n")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert info.value.field == "file" and "swarmctl experiment" in info.value.reason


def test_yaml_booleans_where_text_belongs_get_a_quoting_hint(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(
        "origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 400}\n"
        "vehicles: [{id: on, url: 'udpin://:14540', system_id: 1}]\n"
        "waypoints: [[10, 0]]\n")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert info.value.field == "vehicles[0].id"
    assert "got a boolean (true); put it in quotes" in info.value.reason


def test_altitude_layers_in_a_template() -> None:
    m = parse_mission(with_(vehicles=[{"count": 3, "id": "v{n}", "url": "udpin://127.0.0.1:{port}",
                                       "port": 15000, "system_id": 1, "altitude_m": 8,
                                       "altitude_step_m": 2.5}]))
    assert [v.altitude_m for v in m.vehicles] == [8.0, 10.5, 13.0]
    err = error_of(with_(vehicles=[{"count": 3, "id": "v{n}", "url": "udpin://127.0.0.1:{port}",
                                    "port": 15000, "system_id": 1, "altitude_step_m": -6}]))
    assert err.field == "vehicles[0].altitude_step_m" and "above 0" in err.reason
    err = error_of(with_(geofence={"ceiling_m": 12},
                         vehicles=[{"count": 3, "id": "v{n}", "url": "udpin://127.0.0.1:{port}",
                                    "port": 15000, "system_id": 1, "altitude_step_m": 2}]))
    assert err.field == "vehicles[0].altitude_m" and "v3: altitude 14 m" in err.reason


@pytest.mark.parametrize(("path", "key", "expected"), [
    ("", "waypoint", "waypoint: unknown key (did you mean 'waypoints'?)"),
    ("vehicles[0]", "sytem_id", "vehicles[0].sytem_id: unknown key (did you mean 'system_id'?)"),
    ("waypoints[0]", "north", "waypoints[0].north: unknown key (did you mean 'north_m'?)"),
])
def test_a_misspelt_required_key_is_reported_as_misspelt(path: str, key: str,
                                                         expected: str) -> None:
    d = base()
    correct = {"": "waypoints", "vehicles[0]": "system_id", "waypoints[0]": "north_m"}[path]
    node: Any = d if not path else (d["vehicles"][0] if path.startswith("v")
                                    else d["waypoints"][0])
    node[key] = node.pop(correct)
    assert str(error_of(d)) == f"m.yaml: {expected}"
