"""One URL parser: ``swarmctl check`` (mission validation) and fly time (the link layer) agree.

Every URL below goes through the mission validator (``parse_mission``, the code behind
``swarmctl check``) and through the link layer's ``parse_url`` (what ``Network.open``
and ``Flight`` call at fly time). A valid URL must give the same endpoint both ways,
and the mission's normalised ``url`` must parse back to that endpoint at fly time; an
invalid one must fail both ways with the same reason, the mission naming the field.
"""

from __future__ import annotations

import string
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.errors import MissionError
from swarmctl.mission import Mission, parse_link_url, parse_mission
from swarmctl.urls import UrlError, parse_url


def mission_with(url: str) -> dict[str, Any]:
    return {
        "name": "t",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "altitude_m": 10.0,
        "vehicles": [{"id": "a", "url": url, "system_id": 1}],
        "waypoints": [{"north_m": 50.0, "east_m": 0.0}],
        # URLs, not link trust: off-loopback links may fly unsigned here (tests/test_check.py has signing)
        "signing": "off",
    }


def check(url: str) -> Mission:
    return parse_mission(mission_with(url), "m.yaml")


VALID = [
    ("udpin://127.0.0.1:14540", "udpin://127.0.0.1:14540"),
    ("udp://:14540", "udpin://0.0.0.0:14540"),
    ("UDPIN://LocalHost:14550", "udpin://localhost:14550"),
    (" udpin://0.0.0.0:14540 ", "udpin://0.0.0.0:14540"),
    ("udpin://[::1]:14540", "udpin://[::1]:14540"),
    ("udpout://10.0.0.2:14550", "udpout://10.0.0.2:14550"),
    ("tcp://127.0.0.1:5760", "tcp://127.0.0.1:5760"),
    ("tcpout://127.0.0.1:5760", "tcp://127.0.0.1:5760"),
    ("tcpin://:5760", "tcpin://0.0.0.0:5760"),
    ("udpin://:65535", "udpin://0.0.0.0:65535"),
    ("serial:///dev/ttyUSB0", "serial:///dev/ttyUSB0:57600"),
    ("serial:///dev/ttyUSB0:921600", "serial:///dev/ttyUSB0:921600"),
    ("serial:///dev/ttyUSB0?baud=57600", "serial:///dev/ttyUSB0:57600"),
    ("serial:///dev/ttyACM0?baud=115200", "serial:///dev/ttyACM0:115200"),
    ("serial://COM3:115200", "serial://COM3:115200"),
]

INVALID = [
    ("localhost:14540", "expected SCHEME://"),
    ("http://x:1", "unknown scheme 'http'"),
    ("udpin://127.0.0.1", "port is missing"),
    ("udpin://:notaport", "port 'notaport' is not a number"),
    ("udpin://:-1", "is not a number"),
    ("udpin://:14540/", "is not a number"),
    ("udpin://:70000", "out of range"),
    ("udpin://a/b:14540", "HOST:PORT"),
    ("udpin://::1:14540", "IPv6 host in brackets"),
    ("udpout://:14550", "udpout needs a destination host"),
    ("tcp://:5760", "tcp needs a destination host"),
    ("udpout://10.0.0.2:0", "out of range 1..65535"),
    ("tcp://127.0.0.1:0", "out of range 1..65535"),
    ("serial://", "device path"),
    ("serial://:57600", "device path"),
    ("serial:///dev/ttyUSB0:fast", "baud rate 'fast' is not a number"),
    ("serial:///dev/ttyUSB0?baud=fast", "baud rate 'fast' is not a number"),
    ("serial:///dev/ttyUSB0?baud=0", "baud rate must be > 0"),
    ("serial:///dev/ttyUSB0?parity=n", "unknown query"),
]


@pytest.mark.parametrize(("url", "key"), VALID)
def test_a_url_that_passes_check_flies_to_the_same_endpoint(url: str, key: str) -> None:
    vehicle = check(url).vehicles[0]
    endpoint = parse_url(url)
    assert vehicle.url == endpoint.key == key
    # fly time parses the mission's normalised url (Flight._open_links, Mission.links())
    assert parse_url(vehicle.url) == endpoint
    link = vehicle.link
    assert link.scheme == endpoint.scheme
    if endpoint.scheme == "serial":
        assert (link.device, link.baud) == (endpoint.host, endpoint.port)
    else:
        assert (link.host, link.port) == (endpoint.host, endpoint.port)


@pytest.mark.parametrize(("url", "reason"), INVALID)
def test_a_url_rejected_at_fly_time_fails_check_with_the_same_reason(url: str, reason: str) -> None:
    with pytest.raises(UrlError, match=reason) as info:
        parse_url(url)
    with pytest.raises(MissionError) as err:
        check(url)
    assert err.value.field == "vehicles[0].url"
    assert err.value.reason == str(info.value)
    assert str(err.value) == f"m.yaml: vehicles[0].url: {info.value}"
    assert "\n" not in str(err.value)


def test_serial_baud_query_passes_check_and_opens_at_fly_time() -> None:
    """The old disagreement: ``check`` kept ``?baud=57600`` in the device, fly time choked on it."""
    vehicle = check("serial:///dev/ttyUSB0?baud=57600").vehicles[0]
    assert (vehicle.link.device, vehicle.link.baud) == ("/dev/ttyUSB0", 57600)
    assert parse_url(vehicle.url) == parse_url("serial:///dev/ttyUSB0:57600")


@pytest.mark.parametrize("url", ["udpin://127.0.0.1:0", "tcpin://:0"])
def test_port_zero_listens_anywhere_for_the_link_layer_but_not_in_a_mission(url: str) -> None:
    assert parse_url(url).port == 0
    with pytest.raises(UrlError, match="port 0") as info:
        parse_url(url, allow_port_zero=False)
    with pytest.raises(MissionError) as err:
        check(url)
    assert err.value.field == "vehicles[0].url" and err.value.reason == str(info.value)


def test_a_url_must_be_a_string() -> None:
    with pytest.raises(UrlError, match="expected a URL string, got int"):
        parse_url(14540)
    with pytest.raises(MissionError) as err:
        parse_link_url(14540, "vehicles[0].url")
    assert err.value.field == "vehicles[0].url" and "expected a URL string" in err.value.reason


URL_TEXT = st.text(alphabet=string.ascii_letters[:8] + string.digits + ":/[]?=.- ", max_size=24)


@settings(max_examples=300, deadline=None)
@given(scheme=st.sampled_from(["udpin", "udp", "udpout", "tcp", "tcpin", "serial", "ftp", ""]),
       rest=URL_TEXT)
def test_check_and_fly_time_agree_on_any_text(scheme: str, rest: str) -> None:
    url = f"{scheme}://{rest}"
    try:
        endpoint = parse_url(url, allow_port_zero=False)
    except UrlError as info:
        with pytest.raises(MissionError) as err:
            parse_link_url(url, "url")
        assert err.value.reason == str(info)
        return
    link = parse_link_url(url, "url")
    assert link.url == endpoint.key
    assert parse_url(link.url) == endpoint
