"""Garbage on a vehicle's port never crashes the SITL and never moves a vehicle."""

from __future__ import annotations

import asyncio
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.simulator import Simulator
from tests.sitl.client import fly_up
from tests.sitl.conftest import Factory, config

ABSURD = [math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, 1e6]


def _frames(out: mavlink.MAVLink, rng: np.random.Generator) -> list[bytes]:
    """Valid frames (correct CRC) carrying absurd values, addressed to vehicle 1."""
    frames = []
    for _ in range(40):
        a = [float(rng.choice(ABSURD)) for _ in range(7)]
        mask = int(rng.integers(0, 0xFFFF))
        frame = int(rng.choice([1, 7, 8, 9, 0, 3, 12, 200]))
        frames.append(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, frame, mask, a[0], a[1], a[2], a[3], a[4], a[5], a[6], 0, 0, a[0], a[1]
            ).pack(out)
        )
        frames.append(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0x0DC7, 0, 0, 0, a[0], a[1], a[2], 0, 0, 0, 0, 0
            ).pack(out)
        )
        frames.append(
            mavlink.MAVLink_set_position_target_global_int_message(
                0,
                1,
                1,
                int(rng.choice([0, 3, 5, 6, 11, 99])),
                mask,
                int(rng.integers(-(2**31), 2**31 - 1)),
                int(rng.integers(-(2**31), 2**31 - 1)),
                a[2],
                a[3],
                a[4],
                a[5],
                0,
                0,
                0,
                a[6],
                0,
            ).pack(out)
        )
        # (LAND and RTL take no parameters: with any values they are legitimate commands.)
        cmd = int(rng.choice([400, 22, 176, 511, 512, 178, 0, 65535]))
        frames.append(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *a).pack(out))
        frames.append(
            mavlink.MAVLink_command_int_message(
                1,
                1,
                0,
                cmd,
                0,
                0,
                a[0],
                a[1],
                a[2],
                a[3],
                int(rng.integers(-(2**31), 2**31 - 1)),
                int(rng.integers(-(2**31), 2**31 - 1)),
                a[6],
            ).pack(out)
        )
        frames.append(
            mavlink.MAVLink_set_mode_message(
                1, int(rng.integers(0, 255)), int(rng.integers(0, 2**32 - 1))
            ).pack(out)
        )
    return frames


def _garbage(valid: list[bytes], rng: np.random.Generator) -> list[bytes]:
    out = []
    for _ in range(300):
        out.append(rng.bytes(int(rng.integers(1, 600))))  # random bytes
    for f in valid:
        out.append(f[: int(rng.integers(1, len(f)))])  # truncated
        bad = bytearray(f)
        bad[-1] ^= 0xFF  # bad CRC
        out.append(bytes(bad))
        flipped = bytearray(f)
        flipped[int(rng.integers(1, len(f)))] ^= 1 << int(rng.integers(0, 8))
        out.append(bytes(flipped))
    out.append(b"\xfd" + b"\xff" * 300)  # a header that claims a long payload
    out.append(b"\xfe\x09" + b"\x00" * 6)  # truncated MAVLink 1
    return out


async def test_garbage_never_moves_a_vehicle_nor_stops_the_sitl(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=2, flavour="ardupilot"))
    p1, p2 = sim.vehicle_ports
    await fly_up(sim, client, 1, port=p1)
    await sim.advance(2.0)
    hover = np.array(sim.truth(1).position_ned_m)
    n_before = len(client.messages)
    parked = np.array(sim.truth(2).position_ned_m)
    rng = np.random.default_rng(1234)
    valid = _frames(client.out, rng)
    garbage = _garbage(valid, rng)
    # Only frames whose CRC is wrong or that are absurd: also the valid absurd ones.
    for k, blob in enumerate(garbage + valid):
        client.send_raw(blob, p1 if k % 3 else p2)
        await asyncio.sleep(0)  # let the SITL's socket read it (one datagram per loop pass)
        if k % 20 == 0:
            await sim.advance(0.02)
    await sim.advance(1.0)
    t1, t2 = sim.truth(1), sim.truth(2)
    assert np.linalg.norm(np.array(t1.position_ned_m) - hover) < 0.05
    assert np.array(t2.position_ned_m).tolist() == parked.tolist()
    assert not t2.armed and not t1.crashed
    assert np.all(np.isfinite(sim.positions_ned_m)) and np.all(np.isfinite(sim.velocities_ned_m_s))
    # commands with absurd parameters were answered, never accepted as ACCEPTED for motion
    acks = [m for m in client.messages[n_before:] if m.get_type() == "COMMAND_ACK" and m.command in (22, 178)]
    assert acks and all(m.result != 0 for m in acks), [(m.command, m.result) for m in acks]
    # still alive and obeying
    assert await client.command_ack(sim, 1, 21, port=p1) == 0
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 20.0)


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=7, max_size=7),
    type_mask=st.integers(0, 0xFFFF),
    frame=st.sampled_from([1, 7, 8, 9]),
)
def test_any_setpoint_gives_a_finite_bounded_command(values, type_mask, frame) -> None:
    sim = Simulator(config(flavour="px4"), paced=False)
    ap = sim.autopilots[0]
    ap.armed = True
    sim.fleet.motors_on[0] = True
    ap._set_behaviour(ap.profile.modes[6 << 16])
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, type_mask, *values[:6], 0, 0, 0, values[6], 0
    )
    # round-trip through the wire format, as the SITL sees it
    wire = mavlink.MAVLink(None).decode(bytearray(msg.pack(mavlink.MAVLink(None, 255, 0))))
    ap.handle(wire, 0.0)
    cmd = sim.fleet.command()
    assert np.all(np.isfinite(cmd))
    assert np.hypot(cmd[0, 0], cmd[0, 1]) <= sim.config.max_speed_m_s + 1e-9
    assert np.all(np.isfinite(sim.fleet.target_ned_m)) and math.isfinite(float(sim.fleet.yaw_rad[0]))
