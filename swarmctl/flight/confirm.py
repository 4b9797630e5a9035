"""Commands whose outcome telemetry decides as well as the COMMAND_ACK.

A COMMAND_ACK can be lost, and a resend can reach a vehicle that already acts on
the first copy: ArduCopter answers a second NAV_TAKEOFF from a climbing vehicle
with FAILED ("can't takeoff again", ``Mode::do_user_takeoff``). Believing that
answer would land a vehicle that took off. So :func:`confirmed_command` asks
telemetry before it believes silence or a refusal, and before every resend:

* ``Confirmation.done`` -- the command's effect is there (armed, mode, altitude):
  success, whatever the ACKs said.
* ``Confirmation.underway`` (optional) -- the effect is happening (climbing):
  nothing is resent, a refusal or silence counts as success, and the wait for
  ``done`` goes on.
* ``Confirmation.abort`` (optional) -- the effect can no longer come (a takeoff's
  vehicle disarmed): stop waiting and fail now, naming the reason.

One *attempt* sends up to ``ack_retries + 1`` copies of the COMMAND_LONG, each
waiting ``ack_timeout_s`` for its ACK (0.5 s x 4 copies by default, as MAVSDK),
and checks telemetry between copies: a copy whose ACK was lost but whose effect
shows is not sent again. Then:

========================================  =============================================
outcome of the attempt                     what follows
========================================  =============================================
ACCEPTED, or IN_PROGRESS (the network     wait up to ``timeout_s`` for ``done``
waits for the final ACK without
resending, see ``Network.command_long``)
FAILED / DENIED / TEMPORARILY_REJECTED,    wait up to ``telemetry_grace_s`` for ``done``
or no ACK at all                           or ``underway``; if seen, wait up to
                                           ``timeout_s`` for ``done`` (success)
... and telemetry shows nothing            back off (0.2 s x attempt, at least the grace
                                           already spent) and try again
UNSUPPORTED and telemetry shows nothing    give up at once: resending will not help
========================================  =============================================

Before every attempt: ``done`` -> success without sending; ``underway`` (left
from an earlier attempt) -> wait for ``done`` without sending. After ``retries``
further attempts, :class:`CommandFailedError` carries a detail naming each attempt's
outcome. All times are controller time (the network's clock unless ``clock``
is given), so a SITL run faster than real time scales every wait.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

from swarmctl.errors import SwarmctlError
from swarmctl.link.autopilots import AutopilotProfile, GenericMode
from swarmctl.link.clock import Clock
from swarmctl.link.codec import mavlink
from swarmctl.link.network import CommandResult, Network
from swarmctl.link.vehicle import VehicleState

__all__ = [
    "CommandFailedError",
    "Confirmation",
    "arm_confirmation",
    "confirmed_command",
    "disarm_confirmation",
    "mode_confirmation",
    "takeoff_confirmation",
]

_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
_LANDED_TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
_POLL_S = 0.05
_BACKOFF_S = 0.2  # x attempt: many vehicles switching at once get TEMPORARILY_REJECTED


@dataclass(frozen=True)
class Confirmation:
    """What telemetry says about a command's effect.

    ``done``: the effect is there (armed; custom_mode is the mode; altitude reached).
    ``underway``: the effect is happening but not complete (for a takeoff: armed and
    climbing, or landed_state TAKEOFF). Make it true only while the effect makes
    progress: a stalled effect (hovering below the target) must read False, so the
    command is retried and, if refused, fails rather than waiting forever.
    ``abort``: a reason (non-empty text) when the effect can no longer come, e.g. the
    vehicle of a takeoff disarmed; None or "" otherwise.
    """

    done: Callable[[], bool]
    underway: Callable[[], bool] | None = None
    abort: Callable[[], str | None] | None = None

    def is_underway(self) -> bool:
        return self.underway is not None and self.underway()

    def seen(self) -> bool:
        """Done or under way."""
        return self.done() or self.is_underway()

    def abort_reason(self) -> str:
        return (self.abort() or "") if self.abort is not None else ""


def arm_confirmation(state: VehicleState) -> Confirmation:
    """COMPONENT_ARM_DISARM param1 = 1: the heartbeat's armed bit."""
    return Confirmation(lambda: state.armed)


def disarm_confirmation(state: VehicleState) -> Confirmation:
    """COMPONENT_ARM_DISARM param1 = 0: the armed bit cleared."""
    return Confirmation(lambda: not state.armed)


def mode_confirmation(state: VehicleState, profile: AutopilotProfile, mode: GenericMode) -> Confirmation:
    """DO_SET_MODE (or PX4's NAV_TAKEOFF, which selects AUTO.TAKEOFF): custom_mode is ``mode``."""
    return Confirmation(lambda: profile.is_mode(state.custom_mode, mode))


def takeoff_confirmation(
    state: VehicleState, target_amsl_m: float, tolerance_m: float, *, climb_m_s: float = 0.2
) -> Confirmation:
    """NAV_TAKEOFF of an armed vehicle.

    Done at ``target_amsl_m - tolerance_m`` (GLOBAL_POSITION_INT altitude); under way
    while armed and either landed_state is TAKEOFF or the vehicle climbs faster than
    ``climb_m_s`` (a vehicle hovering short of the target is not under way); aborted
    when the vehicle is disarmed (a takeoff cannot complete then: COM_DISARM_PRFLT /
    DISARM_DELAY disarm a vehicle left armed on the ground, and it must be armed again).
    """

    def done() -> bool:
        gp = state.global_position
        return gp is not None and gp.alt_amsl_m >= target_amsl_m - tolerance_m

    def underway() -> bool:
        if not state.armed:
            return False
        if state.landed_state == _LANDED_TAKEOFF:
            return True
        gp = state.global_position
        return gp is not None and -gp.velocity_ned_m_s[2] > climb_m_s

    def abort() -> str | None:
        return None if state.armed else "vehicle disarmed"

    return Confirmation(done, underway, abort)


class CommandFailedError(SwarmctlError):
    """The command's effect never showed; ``detail`` names each attempt's outcome."""

    def __init__(self, attempts: int, detail: str) -> None:
        super().__init__(detail)
        self.attempts = attempts
        self.detail = detail


class _AbortedError(Exception):
    """Internal: ``abort`` gave a reason (already in the details)."""


async def confirmed_command(
    network: Network,
    system_id: int,
    command: int,
    params: Iterable[float],
    confirmation: Confirmation,
    *,
    timeout_s: float,
    retries: int,
    ack_timeout_s: float = 0.5,
    ack_retries: int = 3,
    in_progress_timeout_s: float | None = None,
    telemetry_grace_s: float = 0.5,
    clock: Clock | None = None,
) -> tuple[int, str]:
    """Send ``command`` until telemetry shows ``confirmation.done``; up to ``retries`` more attempts.

    ``timeout_s`` bounds each wait for ``done`` once the vehicle accepted (or is seen
    doing it). Returns ``(attempt, detail)``: the attempt that succeeded (1-based) and
    notes on earlier attempts and on successes telemetry decided ("" when the first
    attempt was simply accepted and confirmed). Raises :class:`CommandFailedError`
    when every attempt is spent, at once on UNSUPPORTED, or when ``abort`` says why.
    """
    clk = clock or network.clock
    conf = confirmation
    p = tuple(float(x) for x in params)
    details: list[str] = []
    copies = 0  # COMMAND_LONGs sent so far: the next one's confirmation field
    attempt = 0

    async def wait(predicate: Callable[[], bool], wait_s: float) -> bool:
        """Poll until ``predicate``; raise _AbortedError as soon as ``abort`` gives a reason."""
        deadline = clk.now() + wait_s
        while True:
            if predicate():
                return True
            why = conf.abort_reason()
            if why:
                details.append(f"attempt {attempt}: {why}")
                raise _AbortedError
            if clk.now() >= deadline:
                return False
            await clk.sleep(_POLL_S)

    async def until_done(why: str) -> bool:
        if await wait(conf.done, timeout_s):
            return True
        details.append(f"attempt {attempt}: {why}, not done in {timeout_s:g} s")
        return False

    try:
        for attempt in range(1, retries + 2):
            if await wait(conf.done, 0.0):
                return attempt, "; ".join(details)
            if conf.is_underway():
                # Still happening from an earlier attempt: sending again could only be refused.
                if await until_done("under way (not resent)"):
                    return attempt, "; ".join(details)
                continue
            res: CommandResult | None = None
            seen_between = False
            sent = 0
            while sent <= ack_retries:
                res = await network.command_long(
                    system_id, command, p, timeout_s=ack_timeout_s, retries=0,
                    in_progress_timeout_s=in_progress_timeout_s, confirmation=copies,
                )  # fmt: skip
                copies += 1
                sent += 1
                if res.result is not None:
                    break
                if conf.seen():  # the ACK was lost, the command was not: no resend
                    seen_between = True
                    break
            assert res is not None
            outcome = res.describe() if res.result is not None else f"no COMMAND_ACK ({sent} sent)"
            if res.accepted or res.in_progress:
                if await until_done(outcome):
                    return attempt, "; ".join(details)
                continue
            # Refused or unanswered: telemetry may still show the effect (a lost ACK, then a
            # resend refused because the first copy is being carried out).
            if seen_between or await wait(conf.seen, telemetry_grace_s):
                note = f"{outcome}, but telemetry shows it {'done' if conf.done() else 'under way'}"
                if await until_done(note):
                    details.append(f"attempt {attempt}: {note}")
                    return attempt, "; ".join(details)
                continue
            details.append(f"attempt {attempt}: {outcome}")
            if res.result == _UNSUPPORTED:
                break
            if attempt <= retries:
                await clk.sleep(max(0.0, _BACKOFF_S * attempt - telemetry_grace_s))
        if conf.done():
            return attempt, "; ".join(details)
    except _AbortedError:
        pass
    raise CommandFailedError(attempt, "; ".join(details))
