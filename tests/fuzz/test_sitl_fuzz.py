"""Fuzz: the SITL's MAVLink input (``Link._received`` -> ``Simulator._router`` -> ``Autopilot.handle``).

Properties, for random bytes, garbled frames (as in test_link_fuzz) and well-formed frames
that no vehicle may act on:

- nothing escapes, nothing is logged as an error, and the simulator steps on with finite
  positions, velocities and commands;
- bytes holding no valid frame change no vehicle (armed, mode, position target, setpoint,
  parameters, home, ...), draw no reply and do not move the link's remote (garbage from
  anywhere must not take the vehicle's telemetry: ``sitl_sim/endpoint.py``);
- on a signed SITL, unsigned frames change nothing, and a forged frame (right CRC, wrong
  signature) does not lock the ground station out;
- frames addressed to another system, commands whose parameters are all NaN, infinite or
  absurd, a SET_MODE to a mode the autopilot lacks, setpoints of only absurd values: no
  vehicle state changes (ArduPilot's GUIDED stops on a refused setpoint, as ArduPilot does:
  there, only the mode and arming must hold).

Most tests drive the receive path of an unstarted, unpaced simulator (no sockets);
``test_real_udp_...`` starts one on loopback and sends from the ground station's socket and
from a stranger's.
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
import time
from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.autopilot import LandedState
from sitl_sim.endpoint import Link
from sitl_sim.flavours import Behaviour
from sitl_sim.simulator import Simulator
from swarmctl.link.framing import frame_v2
from tests.fuzz.support import KEY, frames, freeze, fuzz_settings, garbled, no_errors_logged, oracle
from tests.link.fake_vehicle import until
from tests.sitl.client import MavClient
from tests.sitl.conftest import config

GCS: tuple[str, int] = ("127.0.0.1", 14550)
STRANGER: tuple[str, int] = ("127.0.0.1", 40000)
_BY_NAME = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}
# What the autopilot has handlers for (Autopilot._handlers).
HANDLED_NAMES = [
    "HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED",
    "SET_POSITION_TARGET_GLOBAL_INT", "REQUEST_DATA_STREAM", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
    "PARAM_SET", "FILE_TRANSFER_PROTOCOL", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST",
    "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
    "MISSION_ACK", "TIMESYNC", "PING",
]  # fmt: skip
HANDLED = [_BY_NAME[n] for n in HANDLED_NAMES]
TARGETED = [cls for cls in HANDLED if "target_system" in cls.fieldnames]
ABSURD = [math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, -3.4e38]
# Commands whose every parameter matters: with absurd ones, each must be refused.
REFUSED_WHEN_ABSURD = [
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_DO_SET_HOME,
    mavlink.MAV_CMD_CONDITION_YAW, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink.MAV_CMD_DO_REPOSITION,
    mavlink.MAV_CMD_REQUEST_MESSAGE,
]  # fmt: skip


class Rig:
    """One unstarted, unpaced simulator whose vehicle 1 flies at 10 m, and the receive path
    of its per-vehicle link (or the shared one), with no socket under it."""

    def __init__(self, flavour: str = "px4", behaviour: Behaviour = Behaviour.SETPOINT,
                 signing_key: bytes | None = None, shared: bool = False) -> None:
        self.sim = sim = Simulator(config(vehicles=2, flavour=flavour, signing_key=signing_key), paced=False)
        self.link = Link("fuzz", GCS, sim._router(None if shared else 0), random.Random(0))
        self.sent: list[Any] = []
        for ap in sim.autopilots:
            ap.send = self.sent.append
            ap.missions.send = self.sent.append
        ap = sim.autopilots[0]
        sim.fleet.position_ned_m[0] = (0.0, 0.0, -10.0)
        ap.armed = True
        sim.fleet.motors_on[0] = True
        ap.landed_state = LandedState.IN_AIR
        ap.gcs_heard_s = 0.0
        ap._set_behaviour(behaviour)
        self.out = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        if signing_key is not None:
            self.out.signing.secret_key = signing_key
            self.out.signing.link_id = 0
            self.out.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.out.signing.sign_outgoing = True
        # a setpoint stream in force, as in flight
        self.receive(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 1.0, 0.5, 0, 0, 0, 0, 0, 0).pack(self.out))
        sim.step()
        self.sent.clear()

    def receive(self, data: bytes, addr: tuple[str, int] = GCS) -> None:
        self.link._received(data, addr)

    def vehicle(self, i: int = 0) -> Any:
        """Everything of vehicle ``i`` an input could change, frozen (the refusal counter aside)."""
        ap = self.sim.autopilots[i]
        f = self.sim.fleet
        # (the profile derives from the parameters' failsafe config, kept in ``fs``)
        skip = {"fleet", "origins", "config", "send", "clock", "_handlers", "rejected_setpoints", "profile",
                "params"}
        rows = {name: value[i] for name, value in vars(f).items() if isinstance(value, np.ndarray)}
        return freeze({"autopilot": {k: v for k, v in vars(ap).items() if k not in skip}, "fleet": rows,
                       "params": (ap.params.values, ap.params.failsafe)})

    def state(self) -> Any:
        return freeze((self.vehicle(0), self.vehicle(1), self.link.remote))

    def steps_on(self, n: int = 5) -> None:
        """The simulator keeps running, with nothing non-finite where numbers must be."""
        with no_errors_logged():
            for _ in range(n):
                self.sim.step()
        f = self.sim.fleet
        for name in ("position_ned_m", "velocity_ned_m_s", "target_ned_m", "last_command_ned_m_s",
                     "horizontal_limit_m_s", "vertical_limit_m_s", "yaw_rad"):
            assert np.all(np.isfinite(getattr(f, name))), (name, getattr(f, name))

    def acks(self) -> list[int]:
        return [m.result for m in self.sent if m.get_type() == "COMMAND_ACK"]


def _repack(frame: bytes, mav: Any, **fields: Any) -> bytes:
    msg = mavlink.MAVLink(None).decode(bytearray(frame))
    for name, value in fields.items():
        setattr(msg, name, value)
    out: bytes = msg.pack(mav)
    return out


# ------------------------------------------------------------------ garbage

random_bytes = st.one_of(
    st.binary(max_size=600),
    st.tuples(st.sampled_from([b"\xfd", b"\xfe"]), st.binary(max_size=300)).map(b"".join),
)


@st.composite
def _garbled_frames(draw: Any, signing_key: bytes | None) -> bytes:
    _, frame = draw(frames(HANDLED, system_ids=st.just(255), signing_key=signing_key,
                           component_ids=st.just(190)))
    out: bytes = draw(garbled(frame))
    return out


def _garbage_changes_nothing(data: bytes, stranger: bool, shared: bool, flavour: str,
                             signing_key: bytes | None) -> None:
    rig = Rig(flavour, signing_key=signing_key, shared=shared)
    before = rig.state()
    with no_errors_logged():
        rig.receive(data, STRANGER if stranger else GCS)
    if not oracle(data, signing_key):
        assert rig.state() == before
        assert not rig.sent
    rig.steps_on()


@fuzz_settings(200)
@given(data=random_bytes, stranger=st.booleans(), shared=st.booleans(),
       flavour=st.sampled_from(["px4", "ardupilot"]))
def test_random_bytes_change_no_vehicle(data: bytes, stranger: bool, shared: bool, flavour: str) -> None:
    _garbage_changes_nothing(data, stranger, shared, flavour, None)


@fuzz_settings(150)
@given(data=_garbled_frames(None), stranger=st.booleans(), shared=st.booleans(),
       flavour=st.sampled_from(["px4", "ardupilot"]))
def test_garbled_frames_change_no_vehicle(data: bytes, stranger: bool, shared: bool, flavour: str) -> None:
    _garbage_changes_nothing(data, stranger, shared, flavour, None)


@fuzz_settings(150)
@given(data=st.one_of(_garbled_frames(KEY), random_bytes), stranger=st.booleans(),
       flavour=st.sampled_from(["px4", "ardupilot"]))
def test_garbled_signed_frames_change_no_vehicle_of_a_signed_sitl(
    data: bytes, stranger: bool, flavour: str
) -> None:
    _garbage_changes_nothing(data, stranger, False, flavour, KEY)


@fuzz_settings(100)
@given(msg_frame=frames(HANDLED, system_ids=st.just(255), component_ids=st.just(190)), stranger=st.booleans())
def test_unsigned_frames_change_nothing_on_a_signed_sitl(
    msg_frame: tuple[Any, bytes], stranger: bool
) -> None:
    _, frame = msg_frame
    rig = Rig(signing_key=KEY)
    before = rig.state()
    with no_errors_logged():
        rig.receive(frame, STRANGER if stranger else GCS)
    assert rig.state() == before and not rig.sent
    rig.steps_on()


@fuzz_settings(50)
@given(timestamp=st.integers(0, 2**48 - 1), flip=st.integers(1, 255), where=st.integers(0, 5))
def test_a_forged_signature_does_not_lock_the_ground_station_out(
    timestamp: int, flip: int, where: int
) -> None:
    rig = Rig(signing_key=KEY)
    land = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    payload = land.pack(mavlink.MAVLink(None))[10:-2]
    forged = bytearray(frame_v2(mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
                                mavlink.MAVLink_command_long_message.crc_extra, payload, 7, 255, 190,
                                (KEY, 0, timestamp)))
    forged[-6 + where] ^= flip
    before = rig.state()
    with no_errors_logged():
        rig.receive(bytes(forged))
    assert rig.state() == before and not rig.sent
    # the genuine ground station, on the same stream, is still obeyed
    rig.receive(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
                .pack(rig.out))
    assert rig.acks() == [mavlink.MAV_RESULT_ACCEPTED], "genuine command refused"
    assert rig.sim.autopilots[0].behaviour is Behaviour.LAND


# ------------------------------------------------------------------ well-formed, not to be acted on

@fuzz_settings(200)
@given(msg_frame=frames(TARGETED, system_ids=st.just(255), component_ids=st.just(190)),
       target=st.integers(2, 255), shared=st.booleans(), flavour=st.sampled_from(["px4", "ardupilot"]))
def test_frames_for_another_system_change_nothing(msg_frame: tuple[Any, bytes], target: int, shared: bool,
                                                  flavour: str) -> None:
    """Vehicle 2 exists: on the shared link a frame for it may move it, never vehicle 1."""
    _, frame = msg_frame
    rig = Rig(flavour, shared=shared)
    data = _repack(frame, rig.out, target_system=target)
    before = rig.vehicle(0)
    everything = rig.state()
    with no_errors_logged():
        rig.receive(data)
    assert rig.vehicle(0) == before
    if target != 2 or not shared:
        assert rig.state() == everything
    rig.steps_on()


@fuzz_settings(200)
@given(command=st.sampled_from(REFUSED_WHEN_ABSURD), params=st.lists(st.sampled_from(ABSURD), min_size=7,
                                                                    max_size=7),
       as_int=st.booleans(),
       xy=st.tuples(st.integers(900_000_001, 2**31 - 1), st.integers(-(2**31), 2**31 - 1)),
       flavour=st.sampled_from(["px4", "ardupilot"]),
       behaviour=st.sampled_from([Behaviour.SETPOINT, Behaviour.HOLD, Behaviour.MISSION]))
def test_commands_with_absurd_parameters_are_refused_and_change_nothing(
    command: int, params: list[float], as_int: bool, xy: tuple[int, int], flavour: str, behaviour: Behaviour,
) -> None:
    rig = Rig(flavour, behaviour)
    if as_int:  # COMMAND_INT: x, y are integers (degE7); an impossible latitude
        msg = mavlink.MAVLink_command_int_message(1, 1, mavlink.MAV_FRAME_GLOBAL, command, 0, 0, *params[:4],
                                                  xy[0] * (1 if params[4] > 0 else -1), xy[1], params[6])
    else:
        msg = mavlink.MAVLink_command_long_message(1, 1, command, 0, *params)
    before = rig.state()
    with no_errors_logged():
        rig.receive(msg.pack(rig.out))
    assert rig.acks() and all(r != mavlink.MAV_RESULT_ACCEPTED for r in rig.acks()), rig.acks()
    assert rig.state() == before
    rig.steps_on()


@fuzz_settings(100)
@given(custom_mode=st.integers(0, 2**32 - 1), base_mode=st.integers(0, 255),
       flavour=st.sampled_from(["px4", "ardupilot"]))
def test_set_mode_to_a_mode_the_autopilot_lacks_changes_nothing(custom_mode: int, base_mode: int,
                                                                flavour: str) -> None:
    rig = Rig(flavour)
    if custom_mode in rig.sim.autopilots[0].profile.modes:
        return
    before = rig.state()
    with no_errors_logged():
        rig.receive(mavlink.MAVLink_set_mode_message(1, base_mode, custom_mode).pack(rig.out))
    assert rig.state() == before
    rig.steps_on()


_absurd_floats = st.lists(st.sampled_from(ABSURD), min_size=11, max_size=11)


@fuzz_settings(200)
@given(values=_absurd_floats, type_mask=st.integers(0, 0xFFFF), frame=st.integers(0, 255),
       lat_lon=st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31), 2**31 - 1)),
       glob=st.booleans(), flavour=st.sampled_from(["px4", "ardupilot"]))
def test_setpoints_of_absurd_values_move_no_target(
    values: list[float], type_mask: int, frame: int, lat_lon: tuple[int, int], glob: bool, flavour: str,
) -> None:
    rig = Rig(flavour)
    v = values
    if glob:
        msg = mavlink.MAVLink_set_position_target_global_int_message(
            0, 1, 1, frame, type_mask, lat_lon[0], lat_lon[1], *v[:9])
    else:
        msg = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, type_mask, *v)
    before = rig.state()
    ap = rig.sim.autopilots[0]
    mode, armed = ap.custom_mode, ap.armed
    with no_errors_logged():
        rig.receive(msg.pack(rig.out))
    if flavour == "px4":
        assert rig.state() == before
    else:  # ArduPilot GUIDED: a refused setpoint stops the vehicle (mode_guided.init(true))
        assert (ap.custom_mode, ap.armed) == (mode, armed)
    rig.steps_on()


@fuzz_settings(200)
@given(msg_frame=frames(HANDLED, system_ids=st.just(255), component_ids=st.just(190)),
       flavour=st.sampled_from(["px4", "ardupilot"]),
       behaviour=st.sampled_from([Behaviour.SETPOINT, Behaviour.HOLD, Behaviour.IDLE]))
def test_any_well_formed_frame_leaves_a_running_finite_simulator(
    msg_frame: tuple[Any, bytes], flavour: str, behaviour: Behaviour,
) -> None:
    """Whatever a frame for vehicle 1 asks (any field values), it is handled or refused without
    an exception, and the world stays finite."""
    _, frame = msg_frame
    rig = Rig(flavour, behaviour)
    msg = mavlink.MAVLink(None).decode(bytearray(frame))
    data = _repack(frame, rig.out, target_system=1) if hasattr(msg, "target_system") else frame
    with no_errors_logged():
        rig.receive(data)
    rig.steps_on(25)


@fuzz_settings(100)
@given(which=st.integers(0, 10**6), value=st.one_of(st.sampled_from(ABSURD), st.floats(width=32)),
       kind=st.sampled_from([2, 4, 6, 9, 0, 255]), flavour=st.sampled_from(["px4", "ardupilot"]))
def test_param_set_of_any_value_leaves_a_running_finite_simulator(which: int, value: float, kind: int,
                                                                   flavour: str) -> None:
    """PARAM_SET of a real parameter (the fuzzer would never guess a name) to any value."""
    rig = Rig(flavour)
    params = rig.sim.autopilots[0].params
    name, _, _ = params.wire(which % len(params))
    with no_errors_logged():
        rig.receive(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, kind).pack(rig.out))
        rig.steps_on(50)


# ------------------------------------------------------------------ over real UDP

def _udp_scenario(datagrams: list[tuple[bytes, bool]]) -> None:
    async def run() -> None:
        client = await MavClient().open()
        sim = Simulator(config(vehicles=1, flavour="px4"), paced=False)
        await sim.start()
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        try:
            port = sim.vehicle_ports[0]
            client.heartbeat(port)
            await sim.advance(0.1)
            link = sim.vehicle_links[0]
            assert link.remote == ("127.0.0.1", client.port)
            ap = sim.autopilots[0]
            before = freeze((ap.armed, ap.custom_mode, sim.fleet.target_ned_m[0], ap.setpoint, link.remote))
            received = link.received_datagrams
            with no_errors_logged():
                for data, from_stranger in datagrams:
                    if from_stranger:
                        stranger.sendto(data, ("127.0.0.1", port))
                    else:
                        client.send_raw(data, port)
                total = received + len(datagrams)
                assert await until(lambda: link.received_datagrams >= total, 5.0), "lost on loopback"
                await sim.advance(0.2)
            after = freeze((ap.armed, ap.custom_mode, sim.fleet.target_ned_m[0], ap.setpoint, link.remote))
            assert after == before
            # alive and obeying the ground station
            assert await client.command_ack(sim, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 242, port=port) == 0
        finally:
            stranger.close()
            client.close()
            await sim.stop()

    asyncio.run(asyncio.wait_for(run(), 30.0))


_udp_garbage = st.one_of(random_bytes, _garbled_frames(None)).filter(
    lambda d: len(d) > 0 and not oracle(d, None))


@fuzz_settings(10)
@given(datagrams=st.lists(st.tuples(_udp_garbage, st.booleans()), min_size=1, max_size=20))
def test_real_udp_garbage_changes_no_vehicle_and_the_sitl_lives_on(
    datagrams: list[tuple[bytes, bool]]
) -> None:
    _udp_scenario(datagrams)
