"""Preflight: does the autopilot itself land or return when this ground station dies?

If the controller process, its computer or its link dies mid-flight, nothing it
does matters any more: what happens is decided by the vehicle's own parameters.
This module reads them (:func:`swarmctl.link.params.read_params`) and judges them
against the mission's requirement (``failsafe.autopilot_failsafe_max_s``: seconds
from the last word of the ground station to the start of a land or return).

The model, from the autopilots' sources:

PX4 (PX4/PX4-Autopilot; parameters and enum values in
``src/modules/commander/commander_params.yaml``; behaviour in
``src/modules/commander/failsafe/failsafe.cpp`` and ``framework.cpp``)

- Setpoints stop: after ``COM_OF_LOSS_T`` seconds the ``COM_OBL_RC_ACT`` action
  (``Failsafe::fromOffboardLossActParam``, applied by ``Failsafe::checkModeFallback``
  with no COM_FAIL_ACT_T delay: ``allowUserTakeover(Always)``): 0 Position, 1
  Altitude, 2 Stabilized (manual modes: need a pilot on RC; without RC PX4 falls
  further back), 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm; an unknown
  value is Position mode (the switch's ``default``).
- Heartbeats stop: after ``COM_DL_LOSS_T`` seconds (``Commander::dataLinkCheck``)
  the ``NAV_DLL_ACT`` action (``Failsafe::fromNavDllOrRclActParam``): 0 Disabled,
  1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm (unknown: none). Hold, Return
  and Land come after ``COM_FAIL_ACT_T`` seconds in Hold (``FailsafeBase::checkFailsafe``:
  ``UserTakeoverAllowed::Auto`` and COM_FAIL_ACT_T > 0.1). Ignored while the
  intended mode is OFFBOARD if ``COM_DLL_EXCEPT`` has bit 2 (value 4)
  (``Failsafe::isFailsafeIgnored``); the offboard-loss fallback leaves the intended
  mode OFFBOARD. So with COM_OBL_RC_ACT = Hold, NAV_DLL_ACT may still return or
  land the vehicle later. COM_DL_LOSS_T's range starts at 5 s.

ArduPilot Copter (ArduPilot/ardupilot)

- Velocity commands in GUIDED expire after ``GUID_TIMEOUT`` seconds
  (``ArduCopter/mode_guided.cpp`` ``ModeGuided::velaccel_control_run``,
  ``get_timeout_ms``): the vehicle stops and hovers, still in GUIDED, with no limit.
- The GCS failsafe (``ArduCopter/events.cpp`` ``Copter::failsafe_gcs_check`` /
  ``failsafe_gcs_on_event``): no heartbeat from system ``SYSID_MYGCS``
  (``GCS_MAVLINK::handle_heartbeat``) for ``FS_GCS_TIMEOUT`` seconds
  (``ArduCopter/Parameters.cpp``: default 5, range 2..120) -> ``FS_GCS_ENABLE``:
  0 disabled, 1 RTL, 2 RTL (continue-in-AUTO removed in 4.0), 3 SmartRTL or RTL,
  4 SmartRTL or Land, 5 Land, 6 AUTO DO_LAND_START or RTL, 7 Brake or Land
  (``Copter::set_mode_brake_or_land_with_pause``: BRAKE whenever BRAKE can run,
  which then holds position with no limit); an unknown value is RTL. GUIDED is an
  autopilot mode, so FS_OPTIONS' pilot-mode exception does not apply.

Terminate and Disarm end the flight by cutting the motors: they never count as
"land or return", and a reachable one is a problem of its own.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from swarmctl.link.params import read_params

if TYPE_CHECKING:
    from swarmctl.link.network import Network
    from swarmctl.mission.schema import FailsafeSpec

__all__ = [
    "ARDUPILOT_OPTIONAL_PARAMS",
    "ARDUPILOT_PARAMS",
    "PX4_OPTIONAL_PARAMS",
    "PX4_PARAMS",
    "FailsafeRequirement",
    "FailsafeVerdict",
    "check_autopilot_failsafes",
    "failsafe_param_names",
    "judge_autopilot_failsafes",
]

log = logging.getLogger(__name__)

# Read and needed for a verdict.
PX4_PARAMS: tuple[str, ...] = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DL_LOSS_T", "NAV_DLL_ACT")
ARDUPILOT_PARAMS: tuple[str, ...] = ("GUID_TIMEOUT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT")
# Read too, but firmware may lack them (or a lossy link lose them): a missing PX4 one is
# taken at PX4's default (COM_FAIL_ACT_T 5 s, COM_DLL_EXCEPT 0); without SYSID_MYGCS the
# ArduPilot ground-station id is not checked.
PX4_OPTIONAL_PARAMS: tuple[str, ...] = ("COM_FAIL_ACT_T", "COM_DLL_EXCEPT")
ARDUPILOT_OPTIONAL_PARAMS: tuple[str, ...] = ("SYSID_MYGCS",)

Kind = Literal["land", "return", "hover", "manual", "terminate", "none"]
_GOOD: tuple[Kind, ...] = ("land", "return")

# commander_params.yaml COM_OBL_RC_ACT values; Failsafe::fromOffboardLossActParam.
_PX4_OBL: dict[int, tuple[str, Kind]] = {
    0: ("Position mode", "manual"),
    1: ("Altitude mode", "manual"),
    2: ("Stabilized", "manual"),
    3: ("Return mode", "return"),
    4: ("Land mode", "land"),
    5: ("Hold mode", "hover"),
    6: ("Terminate", "terminate"),
    7: ("Disarm", "terminate"),
}
# commander_params.yaml NAV_DLL_ACT values; Failsafe::fromNavDllOrRclActParam.
_PX4_DLL: dict[int, tuple[str, Kind]] = {
    0: ("Disabled", "none"),
    1: ("Hold mode", "hover"),
    2: ("Return mode", "return"),
    3: ("Land mode", "land"),
    5: ("Terminate", "terminate"),
    6: ("Disarm", "terminate"),
}
_PX4_DLL_EXCEPT_OFFBOARD = 4  # Failsafe::LinkLossExceptionBits::Offboard
_PX4_FAIL_ACT_DEFAULT_S = 5.0  # COM_FAIL_ACT_T default
# ArduCopter/Parameters.cpp FS_GCS_ENABLE values; Copter::failsafe_gcs_on_event.
_ARDUPILOT_GCS: dict[int, tuple[str, Kind]] = {
    0: ("Disabled", "none"),
    1: ("RTL", "return"),
    2: ("RTL; continue in AUTO removed in 4.0", "return"),
    3: ("SmartRTL or RTL", "return"),
    4: ("SmartRTL or Land", "return"),
    5: ("Land", "land"),
    6: ("AUTO DO_LAND_START or RTL", "return"),
    7: ("Brake or Land", "hover"),
}
_ARDUPILOT_GCS_TIMEOUT_MIN_S = 2.0  # FS_GCS_TIMEOUT @Range 2 120


@dataclass(frozen=True)
class FailsafeRequirement:
    """What the mission asks of the autopilot when the ground station dies."""

    max_s: float = 2.0  # from ground-station loss to the start of a land or return
    required: bool = True  # False: a vehicle that falls short flies, with a warning

    @classmethod
    def from_spec(cls, spec: FailsafeSpec) -> FailsafeRequirement:
        return cls(spec.autopilot_failsafe_max_s, spec.require_autopilot_failsafes)


@dataclass(frozen=True)
class FailsafeVerdict:
    """What a vehicle, left alone in OFFBOARD/GUIDED by a dead ground station, does."""

    autopilot: str
    # Seconds until it starts a land or a return; inf: it never does (hovers with no
    # limit, hands over to a pilot, or cuts its motors first).
    land_or_return_after_s: float
    outcome: str  # "land", "return", "hover", "manual", "terminate", "unknown"
    summary: str  # one line, e.g. "offboard loss -> Land mode after 1 s (COM_OBL_RC_ACT 4)"
    problems: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return not self.problems


def failsafe_param_names(autopilot: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(needed, optional) parameter names for ``autopilot`` ("px4" or "ardupilot")."""
    name = autopilot.lower()
    if name == "px4":
        return PX4_PARAMS, PX4_OPTIONAL_PARAMS
    if name == "ardupilot":
        return ARDUPILOT_PARAMS, ARDUPILOT_OPTIONAL_PARAMS
    raise ValueError(f"unknown autopilot {autopilot!r}; expected 'px4' or 'ardupilot'")


def _g(x: float) -> str:
    return f"{x:g}"


def _as_int(name: str, value: float, problems: list[str]) -> int | None:
    if not math.isfinite(value) or value != round(value):
        problems.append(f"{name} = {_g(value)}: not an integer; cannot tell what the failsafe does")
        return None
    return int(value)


def _as_seconds(name: str, value: float, problems: list[str]) -> float | None:
    if not math.isfinite(value) or value < 0:
        problems.append(f"{name} = {_g(value)}: not a valid time; cannot tell when the failsafe acts")
        return None
    return value


def _missing(autopilot: str, values: Mapping[str, float], problems: list[str]) -> bool:
    needed, _ = failsafe_param_names(autopilot)
    gone = [n for n in needed if n not in values]
    for n in gone:
        problems.append(f"{n}: not reported by the vehicle (no PARAM_VALUE); cannot verify its failsafe")
    return bool(gone)


def judge_autopilot_failsafes(
    autopilot: str,
    values: Mapping[str, float],
    requirement: FailsafeRequirement | FailsafeSpec | None = None,
    *,
    gcs_system_id: int | None = None,
) -> FailsafeVerdict:
    """Judge read parameter values against the requirement (pure; no I/O).

    ``values`` maps parameter names to decoded values (:func:`read_params`); a needed
    name that is absent is a problem naming it. ``gcs_system_id`` is this ground
    station's MAVLink system id (ArduPilot only watches SYSID_MYGCS's heartbeat).
    Each problem is one line naming the parameter to change.
    """
    req = _requirement(requirement)
    name = autopilot.lower()
    problems: list[str] = []
    if _missing(name, values, problems):
        return FailsafeVerdict(name, math.inf, "unknown", "parameters missing", tuple(problems))
    if name == "px4":
        return _judge_px4(values, req, problems)
    return _judge_ardupilot(values, req, gcs_system_id, problems)


def _requirement(req: FailsafeRequirement | FailsafeSpec | None) -> FailsafeRequirement:
    if req is None:
        return FailsafeRequirement()
    if isinstance(req, FailsafeRequirement):
        return req
    return FailsafeRequirement.from_spec(req)


def _judge_px4(values: Mapping[str, float], req: FailsafeRequirement, problems: list[str]) -> FailsafeVerdict:
    of_loss = _as_seconds("COM_OF_LOSS_T", values["COM_OF_LOSS_T"], problems)
    obl = _as_int("COM_OBL_RC_ACT", values["COM_OBL_RC_ACT"], problems)
    dl_loss = _as_seconds("COM_DL_LOSS_T", values["COM_DL_LOSS_T"], problems)
    dll = _as_int("NAV_DLL_ACT", values["NAV_DLL_ACT"], problems)
    fail_act = values.get("COM_FAIL_ACT_T", _PX4_FAIL_ACT_DEFAULT_S)
    fail_act = fail_act if math.isfinite(fail_act) and fail_act > 0.1 else 0.0
    except_raw = values.get("COM_DLL_EXCEPT", 0.0)
    dll_except = int(except_raw) if math.isfinite(except_raw) else 0
    if of_loss is None or obl is None or dl_loss is None or dll is None:
        return FailsafeVerdict("px4", math.inf, "unknown", "invalid parameters", tuple(problems))

    unknown_obl = obl not in _PX4_OBL
    obl_label, obl_kind = _PX4_OBL.get(obl, ("unknown; PX4 treats it as Position mode", "manual"))
    dll_label, dll_kind = _PX4_DLL.get(dll, ("unknown; PX4 takes no action", "none"))
    dll_active = dll_kind != "none" and not dll_except & _PX4_DLL_EXCEPT_OFFBOARD
    dll_delay = fail_act if dll_kind in ("hover", "return", "land") else 0.0
    dll_after = dl_loss + dll_delay

    # Timeline: the first land/return wins, unless the motors are cut before it.
    events = [(of_loss, obl_kind, f"COM_OBL_RC_ACT {obl} ({obl_label})", "offboard loss")]
    if dll_active:
        events.append((dll_after, dll_kind, f"NAV_DLL_ACT {dll} ({dll_label})", "data link loss"))
    events.sort(key=lambda e: e[0])
    after, outcome, summary = math.inf, "hover", "offboard loss -> hover with no limit"
    for t, kind, what, cause in events:
        if kind in _GOOD:
            after, outcome, summary = t, kind, f"{cause} -> {what} after {_g(t)} s"
            break
        if kind == "terminate":
            outcome, summary = "terminate", f"{cause} -> {what} after {_g(t)} s: motors cut"
            break
        if kind == "manual" and outcome == "hover":
            outcome = "manual"
    if after == math.inf and outcome in ("hover", "manual"):
        summary = f"offboard loss -> COM_OBL_RC_ACT {obl} ({obl_label}), no land or return follows"

    allowed = req.max_s
    if after > allowed:
        if obl_kind in _GOOD:
            if of_loss > allowed:
                problems.append(
                    f"COM_OF_LOSS_T = {_g(of_loss)}: offboard loss acts after {_g(of_loss)} s, more than "
                    f"the {_g(allowed)} s the mission allows; set {_g(allowed)} or less"
                )
        else:
            if obl_kind == "terminate":
                does = "cuts the motors in flight (the vehicle falls)"
            elif obl_kind == "manual":
                does = (
                    "hands the vehicle to a pilot on RC (without RC PX4 falls back further)"
                    if not unknown_obl
                    else "falls back to Position mode (a pilot on RC)"
                )
            else:
                does = "hovers"
            if dll_active and dll_kind in _GOOD and obl_kind != "terminate":
                tail = (
                    f" until NAV_DLL_ACT {dll} ({dll_label}) after {_g(dll_after)} s "
                    f"(COM_DL_LOSS_T {_g(dl_loss)}"
                    + (f" + COM_FAIL_ACT_T {_g(dll_delay)}" if dll_delay else "")
                    + f"), more than the {_g(allowed)} s the mission allows"
                )
            elif obl_kind == "hover":
                tail = " with no limit"
            else:
                tail = ""
            problems.append(
                f"COM_OBL_RC_ACT = {obl} ({obl_label}): offboard loss {does}{tail}; "
                "set 4 (Land) or 3 (Return)"
            )
            if of_loss > allowed:
                problems.append(
                    f"COM_OF_LOSS_T = {_g(of_loss)}: offboard loss acts after {_g(of_loss)} s, more than "
                    f"the {_g(allowed)} s the mission allows; set {_g(allowed)} or less"
                )
    if dll_active and dll_kind == "terminate":
        problems.append(
            f"NAV_DLL_ACT = {dll} ({dll_label}): {_g(dll_after)} s after the ground station goes quiet "
            f"PX4 cuts the motors, even mid-return or mid-landing; set 3 (Land) or 2 (Return)"
        )
    return FailsafeVerdict("px4", after, outcome, summary, tuple(problems))


def _judge_ardupilot(
    values: Mapping[str, float], req: FailsafeRequirement, gcs_system_id: int | None, problems: list[str]
) -> FailsafeVerdict:
    guided = _as_seconds("GUID_TIMEOUT", values["GUID_TIMEOUT"], problems)
    enable = _as_int("FS_GCS_ENABLE", values["FS_GCS_ENABLE"], problems)
    timeout = _as_seconds("FS_GCS_TIMEOUT", values["FS_GCS_TIMEOUT"], problems)
    if guided is None or enable is None or timeout is None:
        return FailsafeVerdict("ardupilot", math.inf, "unknown", "invalid parameters", tuple(problems))
    guided = max(guided, 0.1)  # ModeGuided::get_timeout_ms: MAX(GUID_TIMEOUT, 0.1)
    label, kind = _ARDUPILOT_GCS.get(enable, ("unknown; ArduPilot falls back to RTL", "return"))
    hover = f"velocity commands stop after GUID_TIMEOUT {_g(guided)} s, then it hovers in GUIDED"
    my_gcs = values.get("SYSID_MYGCS")
    deaf = (
        kind != "none"
        and gcs_system_id is not None
        and my_gcs is not None
        and math.isfinite(my_gcs)
        and int(my_gcs) != gcs_system_id
    )
    allowed = req.max_s
    if kind in _GOOD and not deaf:
        after, outcome = timeout, kind
        summary = f"GCS failsafe -> FS_GCS_ENABLE {enable} ({label}) after {_g(timeout)} s"
    elif kind == "hover":
        after, outcome = math.inf, "hover"
        summary = f"GCS failsafe -> FS_GCS_ENABLE {enable} ({label}) after {_g(timeout)} s: BRAKE, hovers"
    else:
        after, outcome = math.inf, "hover"
        summary = f"{hover} with no limit"
    if deaf:
        assert my_gcs is not None
        problems.append(
            f"SYSID_MYGCS = {int(my_gcs)} but this ground station is system {gcs_system_id}: the GCS "
            f"failsafe watches only SYSID_MYGCS's heartbeat, so it never notices this controller "
            f"going quiet ({hover}); set SYSID_MYGCS {gcs_system_id}"
        )
    if kind == "none":
        problems.append(
            f"FS_GCS_ENABLE = {enable} ({label}): nothing acts on a dead ground station: {hover} "
            f"with no limit; set 5 (Land) or 1 (RTL)"
        )
    elif kind == "hover":
        problems.append(
            f"FS_GCS_ENABLE = {enable} ({label}): the GCS failsafe switches to BRAKE, which hovers with "
            f"no limit (Land only when BRAKE cannot run); set 5 (Land) or 1 (RTL)"
        )
    elif timeout > allowed:
        hint = (
            f" (ArduPilot's range starts at {_g(_ARDUPILOT_GCS_TIMEOUT_MIN_S)} s)"
            if allowed < _ARDUPILOT_GCS_TIMEOUT_MIN_S
            else ""
        )
        problems.append(
            f"FS_GCS_TIMEOUT = {_g(timeout)}: the GCS failsafe acts after {_g(timeout)} s, more than the "
            f"{_g(allowed)} s the mission allows; set {_g(allowed)} or less{hint}"
        )
    return FailsafeVerdict("ardupilot", after, outcome, summary, tuple(problems))


async def check_autopilot_failsafes(
    network: Network,
    system_id: int,
    autopilot: str,
    requirement: FailsafeRequirement | FailsafeSpec | None = None,
    *,
    timeout_s: float = 0.25,
    retries: int = 31,
) -> tuple[list[str], dict[str, float]]:
    """Read one vehicle's failsafe parameters and judge them: (problems, values read).

    ``problems`` is empty when the vehicle meets the requirement; else one line per
    problem, each naming the parameter (a parameter the vehicle never reported
    included). ``values`` holds every parameter read. Whether a problem stops the
    flight is the caller's choice, from ``requirement.required`` (the mission's
    ``failsafe.require_autopilot_failsafes``).

    Unanswered names are asked again every ``timeout_s`` (controller time), up to
    ``retries`` times: the defaults ride out a link losing half its packets both ways
    (8 s at most). The optional names (firmware may lack them) cost one more
    ``timeout_s`` at most once the needed ones are in.
    """
    needed, optional = failsafe_param_names(autopilot)
    values = await read_params(
        network, system_id, needed, optional=optional, timeout_s=timeout_s, retries=retries,
        autopilot=autopilot,
    )  # fmt: skip
    verdict = judge_autopilot_failsafes(autopilot, values, requirement, gcs_system_id=network.system_id)
    log.info(
        "vehicle %d: %s %s%s", system_id, autopilot, verdict.summary,
        "" if verdict.ok else f" ({len(verdict.problems)} problem(s))",
    )  # fmt: skip
    return list(verdict.problems), values
