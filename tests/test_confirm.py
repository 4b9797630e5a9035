"""swarmctl.flight.confirm: commands decided by telemetry as well as by the COMMAND_ACK.

First against scripted fake autopilots on loopback UDP (one test per rule), then
against the bundled SITL on a 50 %-loss link, PX4 and ArduPilot, several seeds:
mode (ArduPilot GUIDED), arm and takeoff must end with every vehicle flying at
altitude, none landed or disarmed because a lost ACK made a resend look refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.config import FaultConfig, PortsConfig, SimConfig, VehicleConfig
from sitl_sim.simulator import Simulator
from swarmctl.flight.confirm import (
    CommandFailedError,
    Confirmation,
    arm_confirmation,
    confirmed_command,
    mode_confirmation,
    takeoff_confirmation,
)
from swarmctl.link.autopilots import profile_for
from swarmctl.link.clock import ScaledClock
from swarmctl.link.network import Network
from swarmctl.link.vehicle import VehicleState
from tests.link.fake_autopilot import FakeAutopilot
from tests.link.fake_vehicle import until

NAN = math.nan
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
ARDUPILOT = profile_for("ardupilot")
# Short ACK waits keep the fake tests quick; the rules do not depend on the numbers.
FAST: dict[str, Any] = {"ack_timeout_s": 0.2, "ack_retries": 2, "telemetry_grace_s": 0.5}


class SpoolingCopter(FakeAutopilot):
    """ArduCopter-like NAV_TAKEOFF: the climb shows ``spool_s`` after the command (motors spool
    up first), and any further NAV_TAKEOFF is answered FAILED, as ``Mode::do_user_takeoff``
    answers "can't takeoff again". ``drop_takeoff_acks`` lists copies (1-based) whose ACK is lost.
    """

    def __init__(self, *args: Any, spool_s: float = 0.3, drop_takeoff_acks: tuple[int, ...] = (), **kw: Any):
        super().__init__(*args, flavour="ardupilot", **kw)
        self.spool_s = spool_s
        self.drop_takeoff_acks = drop_takeoff_acks
        self.takeoff_copies = 0
        self.takeoff_results: list[int] = []
        self.started = False

    def _policy(self, msg: Any) -> int | None:
        if msg.command != TAKEOFF:
            return super()._policy(msg)
        self.takeoff_copies += 1
        if self.started:
            result = int(mavlink.MAV_RESULT_FAILED)
        elif not self.armed:
            result = int(mavlink.MAV_RESULT_DENIED)
        else:
            self.started = True
            asyncio.get_running_loop().call_later(self.spool_s, setattr, self, "takeoff_up_m", msg.param7)
            result = int(mavlink.MAV_RESULT_ACCEPTED)
        self.takeoff_results.append(result)
        return None if self.takeoff_copies in self.drop_takeoff_acks else result


async def _fly(fake_cls: type[FakeAutopilot] = FakeAutopilot, **kw: Any) -> tuple[Network, Any, VehicleState]:
    net = Network(heartbeat_hz=5.0)
    await net.__aenter__()
    t = await net.open("udpin://127.0.0.1:0")
    assert t.local_address is not None
    fake = await fake_cls(1, t.local_address, **kw).start()
    s = net.expect(1)
    assert await until(lambda: s.global_position is not None and s.last_heartbeat is not None)
    return net, fake, s


async def _close(net: Network, fake: FakeAutopilot) -> None:
    fake.close()
    await net.close()


def _of(fake: FakeAutopilot, command: int) -> list[Any]:
    return [c for c in fake.commands if c.command == command]


def _takeoff(s: VehicleState, up_m: float) -> tuple[tuple[float, ...], Confirmation]:
    gp = s.global_position
    assert gp is not None
    home_amsl = gp.alt_amsl_m - gp.relative_alt_m
    params = (0.0, 0.0, 0.0, NAN, NAN, NAN, ARDUPILOT.takeoff_param7(up_m, home_amsl))
    return params, takeoff_confirmation(s, home_amsl + up_m, max(0.5, 0.1 * up_m))


# ------------------------------------------------------------------ the rules, one by one


async def test_failed_answer_to_a_resend_while_climbing_counts_as_success():
    """The first takeoff's ACK is lost; the resend reaches a vehicle already taking off and is
    answered FAILED. Telemetry shows the climb: success, and the vehicle keeps flying."""
    net, fake, s = await _fly(SpoolingCopter, spool_s=0.3, drop_takeoff_acks=(1,))
    try:
        fake.base_mode |= 128
        fake.custom_mode = 4
        assert await until(lambda: s.armed)
        params, conf = _takeoff(s, 5.0)
        attempt, detail = await confirmed_command(
            net, 1, TAKEOFF, params, conf, timeout_s=5.0, retries=2, **FAST
        )
        assert attempt == 1
        assert fake.takeoff_results == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED]
        assert "FAILED, but telemetry shows it under way" in detail
        assert fake.armed and fake.custom_mode == 4 and fake.up_m >= 4.5
    finally:
        await _close(net, fake)


async def test_failed_without_telemetry_support_is_a_failure():
    """The same FAILED with nothing in telemetry (the vehicle never took off) is believed."""
    net, fake, s = await _fly(SpoolingCopter)
    try:
        fake.base_mode |= 128
        fake.started = True  # refuses every takeoff, and never climbs
        assert await until(lambda: s.armed)
        params, conf = _takeoff(s, 5.0)
        with pytest.raises(CommandFailedError) as err:
            await confirmed_command(net, 1, TAKEOFF, params, conf, timeout_s=1.0, retries=1, **FAST)
        assert err.value.attempts == 2
        assert err.value.detail == "attempt 1: MAV_RESULT_FAILED; attempt 2: MAV_RESULT_FAILED"
        assert fake.takeoff_copies == 2
    finally:
        await _close(net, fake)


async def test_lost_ack_with_the_effect_in_telemetry_is_success_without_a_resend():
    net, fake, s = await _fly()
    try:

        def execute_silently(msg: Any) -> None:
            FakeAutopilot._policy(fake, msg)  # the vehicle arms; its ACK is lost

        fake.ack_policy = execute_silently
        # The armed bit comes in the 5 Hz heartbeat: wait for the ACK well past one heartbeat
        # period, so the claim tested is "seen in telemetry before the resend, no resend".
        attempt, detail = await confirmed_command(
            net, 1, ARM, (1.0,), arm_confirmation(s), timeout_s=2.0, retries=3,
            **{**FAST, "ack_timeout_s": 0.8},
        )  # fmt: skip
        assert attempt == 1 and s.armed
        assert detail == "attempt 1: no COMMAND_ACK (1 sent), but telemetry shows it done"
        assert len(_of(fake, ARM)) == 1
    finally:
        await _close(net, fake)


async def test_lost_takeoff_ack_with_a_climb_in_telemetry_waits_without_a_resend():
    net, fake, s = await _fly(flavour="ardupilot")
    try:
        fake.base_mode |= 128
        fake.custom_mode = 4
        assert await until(lambda: s.armed)

        def execute_silently(msg: Any) -> None:
            FakeAutopilot._policy(fake, msg)

        fake.ack_policy = execute_silently
        params, conf = _takeoff(s, 5.0)
        attempt, detail = await confirmed_command(
            net, 1, TAKEOFF, params, conf, timeout_s=5.0, retries=2, **FAST
        )
        assert attempt == 1 and fake.up_m >= 4.5
        assert "under way" in detail
        assert len(_of(fake, TAKEOFF)) == 1
    finally:
        await _close(net, fake)


async def test_no_ack_and_nothing_in_telemetry_retries_then_fails():
    net, fake, s = await _fly()
    try:
        fake.ack_policy = lambda msg: None  # commands vanish
        with pytest.raises(CommandFailedError) as err:
            await confirmed_command(
                net, 1, ARM, (1.0,), arm_confirmation(s), timeout_s=1.0, retries=1,
                ack_timeout_s=0.1, ack_retries=1, telemetry_grace_s=0.1,
            )  # fmt: skip
        assert err.value.attempts == 2
        assert err.value.detail == "attempt 1: no COMMAND_ACK (2 sent); attempt 2: no COMMAND_ACK (2 sent)"
        # Resends count confirmation up across attempts.
        assert [c.confirmation for c in _of(fake, ARM)] == [0, 1, 2, 3]
        assert not s.armed
    finally:
        await _close(net, fake)


async def test_in_progress_then_accepted_waits_without_a_resend():
    net, fake, s = await _fly(flavour="ardupilot")
    try:
        loop = asyncio.get_running_loop()

        def slow_mode(msg: Any) -> int | None:
            if msg.command != SET_MODE:
                return FakeAutopilot._policy(fake, msg)

            def finish() -> None:
                fake.custom_mode = int(msg.param2)
                fake.send(mavlink.MAVLink_command_ack_message(SET_MODE, 0, 100, 0, 255, 190))

            in_progress = mavlink.MAVLink_command_ack_message(SET_MODE, 5, 50, 0, 255, 190)
            loop.call_later(0.25, fake.send, in_progress)
            loop.call_later(0.5, finish)  # past two ACK timeouts, inside the in-progress wait
            return int(mavlink.MAV_RESULT_IN_PROGRESS)

        fake.ack_policy = slow_mode
        attempt, detail = await confirmed_command(
            net, 1, SET_MODE, ARDUPILOT.set_mode_params("flock", False),
            mode_confirmation(s, ARDUPILOT, "flock"), timeout_s=2.0, retries=3, **FAST,
        )  # fmt: skip
        assert (attempt, detail) == (1, "")
        assert len(_of(fake, SET_MODE)) == 1
    finally:
        await _close(net, fake)


async def test_in_progress_whose_final_ack_is_lost_is_decided_by_telemetry():
    net, fake, s = await _fly(flavour="ardupilot")
    try:
        loop = asyncio.get_running_loop()

        def slow_mode(msg: Any) -> int | None:
            loop.call_later(0.4, setattr, fake, "custom_mode", int(msg.param2))  # final ACK lost
            return int(mavlink.MAV_RESULT_IN_PROGRESS)

        fake.ack_policy = slow_mode
        attempt, detail = await confirmed_command(
            net, 1, SET_MODE, ARDUPILOT.set_mode_params("flock", False),
            mode_confirmation(s, ARDUPILOT, "flock"), timeout_s=2.0, retries=3, **FAST,
        )  # fmt: skip
        assert attempt == 1 and s.custom_mode == 4
        assert len(_of(fake, SET_MODE)) == 1
        assert detail == ""
    finally:
        await _close(net, fake)


async def test_temporarily_rejected_backs_off_and_retries():
    net, fake, s = await _fly(flavour="ardupilot", deny_mode_changes=2)
    try:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        attempt, detail = await confirmed_command(
            net, 1, SET_MODE, ARDUPILOT.set_mode_params("flock", False),
            mode_confirmation(s, ARDUPILOT, "flock"), timeout_s=2.0, retries=3,
            ack_timeout_s=0.2, telemetry_grace_s=0.1,
        )  # fmt: skip
        assert attempt == 3
        rejected = "MAV_RESULT_TEMPORARILY_REJECTED"
        assert detail == f"attempt 1: {rejected}; attempt 2: {rejected}"
        assert len(fake.mode_requests) == 3
        assert loop.time() - t0 >= 0.2 + 0.4 - 0.05  # backed off 0.2 s x attempt
    finally:
        await _close(net, fake)


async def test_unsupported_gives_up_at_once():
    net, fake, s = await _fly()
    try:
        fake.ack_policy = lambda msg: int(mavlink.MAV_RESULT_UNSUPPORTED)
        with pytest.raises(CommandFailedError) as err:
            await confirmed_command(
                net, 1, ARM, (1.0,), arm_confirmation(s), timeout_s=1.0, retries=3,
                ack_timeout_s=0.2, telemetry_grace_s=0.1,
            )  # fmt: skip
        assert err.value.attempts == 1 and err.value.detail == "attempt 1: MAV_RESULT_UNSUPPORTED"
        assert len(_of(fake, ARM)) == 1
    finally:
        await _close(net, fake)


async def test_done_or_under_way_before_an_attempt_sends_nothing():
    net, fake, s = await _fly(flavour="ardupilot")
    try:
        fake.base_mode |= 128
        fake.custom_mode = 4
        assert await until(lambda: s.armed)
        done = await confirmed_command(net, 1, ARM, (1.0,), arm_confirmation(s), timeout_s=1.0, retries=0)
        assert done == (1, "")
        params, conf = _takeoff(s, 5.0)
        fake.takeoff_up_m = 5.0  # a takeoff from an earlier attempt is climbing
        assert await until(conf.is_underway)
        attempt, detail = await confirmed_command(
            net, 1, TAKEOFF, params, conf, timeout_s=5.0, retries=2, **FAST
        )
        assert (attempt, detail) == (1, "")
        assert fake.commands == []
    finally:
        await _close(net, fake)


async def test_accepted_but_never_done_is_retried_then_fails_with_each_outcome():
    net, fake, s = await _fly(flavour="ardupilot")
    try:
        fake.ack_policy = lambda msg: int(mavlink.MAV_RESULT_ACCEPTED)  # says yes, does nothing
        with pytest.raises(CommandFailedError) as err:
            await confirmed_command(
                net, 1, SET_MODE, ARDUPILOT.set_mode_params("flock", False),
                mode_confirmation(s, ARDUPILOT, "flock"), timeout_s=0.3, retries=1, **FAST,
            )  # fmt: skip
        not_done = "MAV_RESULT_ACCEPTED, not done in 0.3 s"
        assert err.value.detail == f"attempt 1: {not_done}; attempt 2: {not_done}"
    finally:
        await _close(net, fake)


async def test_a_takeoff_whose_vehicle_disarms_fails_at_once():
    net, fake, s = await _fly(flavour="ardupilot")
    try:
        fake.base_mode |= 128
        fake.custom_mode = 4
        assert await until(lambda: s.armed)
        params, conf = _takeoff(s, 50.0)  # a long climb
        loop = asyncio.get_running_loop()
        loop.call_later(0.5, lambda: setattr(fake, "base_mode", fake.base_mode & ~128))
        t0 = loop.time()
        with pytest.raises(CommandFailedError) as err:
            await confirmed_command(net, 1, TAKEOFF, params, conf, timeout_s=30.0, retries=2, **FAST)
        assert loop.time() - t0 < 2.0  # not 3 x 30 s
        assert err.value.attempts == 1 and err.value.detail == "attempt 1: vehicle disarmed"
        assert len(_of(fake, TAKEOFF)) == 1
    finally:
        await _close(net, fake)


# ------------------------------------------------------------------ the SITL on a lossy link

SPEEDUP = 5.0
LOSS = 0.5
VEHICLES = 3
ALT_M = 6.0
# At 1 Hz, half the ground-station heartbeats lost would trip the SITL's ground-station-loss
# failsafe (ArduPilot FS_GCS_TIMEOUT 2 s: land, or disarm on the ground) in a good share of
# runs. That failsafe is not what these tests are about: heartbeats at 10 Hz keep it quiet.
HEARTBEAT_HZ = 10.0


async def _sitl_fly_up(net: Network, sid: int, flavour: str, order: str) -> dict[str, tuple[int, str]]:
    """Connect, then mode, arm and take off in ``order``:

    ``guided-first`` (ArduPilot): GUIDED, arm, NAV_TAKEOFF, as the flight phases do.
    ``arm-first`` (PX4): arm, NAV_TAKEOFF, as the flight phases do.
    ``takeoff-mode-first`` (PX4): NAV_TAKEOFF while disarmed (PX4 enters AUTO.TAKEOFF, as its
    own ``commander takeoff`` does), then arm: the climb starts with the arming, so no
    COM_DISARM_PRFLT window is left between them; the last step then only waits.
    """
    profile = profile_for(flavour)
    s = net.expect(sid, profile.mav_autopilot)
    ready = await net.wait_for(
        lambda: s.last_heartbeat is not None and s.home is not None and s.global_position is not None, 30.0
    )
    assert ready, f"vehicle {sid}: no heartbeat, home and position in 30 s"
    assert s.home is not None
    home_amsl = s.home[2]
    takeoff = (0.0, 0.0, 0.0, NAN, NAN, NAN, profile.takeoff_param7(ALT_M, home_amsl))
    conf = takeoff_confirmation(s, home_amsl + ALT_M, max(0.5, 0.1 * ALT_M))
    out: dict[str, tuple[int, str]] = {}
    try:
        if order == "guided-first":
            out["mode"] = await confirmed_command(
                net, sid, SET_MODE, profile.set_mode_params("flock", s.armed),
                mode_confirmation(s, profile, "flock"), timeout_s=5.0, retries=3,
            )  # fmt: skip
        elif order == "takeoff-mode-first":
            out["mode"] = await confirmed_command(
                net, sid, TAKEOFF, takeoff, mode_confirmation(s, profile, "takeoff"), timeout_s=5.0, retries=3
            )
        for round_ in ("", " again"):
            out["arm" + round_] = await confirmed_command(
                net, sid, ARM, (1.0,), arm_confirmation(s), timeout_s=5.0, retries=3
            )
            try:
                out["takeoff" + round_] = await confirmed_command(
                    net, sid, TAKEOFF, takeoff, conf, timeout_s=30.0, retries=2
                )
                break
            except CommandFailedError as err:
                # On a lossy link the armed bit (1 Hz heartbeat only) can be seen 10 s late,
                # and COM_DISARM_PRFLT / DISARM_DELAY disarm a vehicle left armed on the
                # ground: a state machine arms again. Anything else is a failure.
                if round_ or not err.detail.endswith("vehicle disarmed"):
                    raise
                out["takeoff"] = (err.attempts, err.detail)
    except CommandFailedError as err:
        raise AssertionError(f"vehicle {sid}: {out}, then {err}; vehicle said {s.status_texts}") from None
    return out


async def _watch(sim: Simulator, mistakes: list[str], ground_disarms: list[str]) -> None:
    """Record any vehicle that, once off the ground, disarms, lands, returns or crashes; and
    (allowed: the autopilot's own preflight timer) disarms before it ever left the ground."""
    armed: set[int] = set()
    airborne: set[int] = set()
    while True:
        for sid in sim.config.system_ids:
            t = sim.truth(sid)
            if t.armed and -t.position_ned_m[2] > 0.5:
                airborne.add(sid)
            if t.armed:
                armed.add(sid)
            elif sid in armed:
                armed.discard(sid)
                event = f"vehicle {sid} disarmed at {sim.time_s:.1f} s"
                (mistakes if sid in airborne else ground_disarms).append(event)
            if sid in airborne and (t.crashed or t.mode in ("LAND", "RTL", "AUTO.LAND", "AUTO.RTL")):
                mistakes.append(f"vehicle {sid} {t.mode} crashed={t.crashed} at {sim.time_s:.1f} s")
        await asyncio.sleep(0.01)


@pytest.mark.timeout(90)
@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize(
    ("flavour", "order"), [("px4", "arm-first"), ("px4", "takeoff-mode-first"), ("ardupilot", "guided-first")]
)
async def test_sitl_half_loss_link_every_vehicle_takes_off_and_stays_up(flavour: str, order: str, seed: int):
    cfg = SimConfig(
        vehicles=tuple(VehicleConfig(i + 1, flavour, (0.0, 10.0 * i, 0.0)) for i in range(VEHICLES)),  # type: ignore[arg-type]
        speedup=SPEEDUP,
        seed=seed,
        ports=PortsConfig(base_port=0),
        faults=(FaultConfig("link", loss_fraction=LOSS),),
    )
    mistakes: list[str] = []
    ground_disarms: list[str] = []
    async with Simulator(cfg) as sim, Network(clock=ScaledClock(SPEEDUP), heartbeat_hz=HEARTBEAT_HZ) as net:
        for port in sim.vehicle_ports:
            await net.open(f"udpout://127.0.0.1:{port}")
        watcher = asyncio.create_task(_watch(sim, mistakes, ground_disarms))
        try:
            flights = (_sitl_fly_up(net, sid, flavour, order) for sid in cfg.system_ids)
            results = await asyncio.gather(*flights)
            await net.clock.sleep(3.0)  # and they stay up
            print(f"{flavour} {order} seed {seed} ground disarms: {ground_disarms}")
            for sid, phases in zip(cfg.system_ids, results, strict=True):
                print(f"{flavour} {order} seed {seed} vehicle {sid}: {phases}")
                t = sim.truth(sid)
                assert t.armed and not t.crashed, (sid, t, net.vehicles[sid].status_texts)
                assert -t.position_ned_m[2] >= ALT_M - max(0.5, 0.1 * ALT_M), (sid, t)
                assert t.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, (sid, t)
                assert ARDUPILOT.name != flavour or t.mode == "GUIDED", (sid, t)
            assert mistakes == [], {sid: net.vehicles[sid].status_texts for sid in cfg.system_ids}
            assert sim.step_task is not None and not sim.step_task.done()
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
