"""The MAVLink mission protocol on the vehicle side: mission, fence and rally lists per vehicle.

Owns the stored items of each ``mission_type`` (MAV_MISSION_TYPE_MISSION 0, FENCE 1,
RALLY 2) and the transfers that read and write them, as mavlink.io/en/services/mission.html
describes and PX4 (``src/modules/mavlink/mavlink_mission.cpp``, MavlinkMissionManager) and
ArduPilot (``libraries/GCS_MAVLink/MissionItemProtocol.cpp``) implement it:

- download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT (or the
  deprecated MISSION_REQUEST) n -> MISSION_ITEM_INT (or MISSION_ITEM) n; a request beyond
  the list is answered with MISSION_ACK INVALID_SEQUENCE;
- upload: MISSION_COUNT n -> MISSION_REQUEST_INT 0 .. n-1, each answered with an item,
  then MISSION_ACK ACCEPTED and the new list replaces the old one (count 0 clears it). A
  request not answered is repeated (PX4 every 0.25 s, ArduPilot every 1 s) until the
  transfer times out (5 s / 8 s), which ends it with MISSION_ACK OPERATION_CANCELLED and
  leaves the old list in place. An item of an unsupported frame or command ends it with
  UNSUPPORTED_FRAME / UNSUPPORTED;
- MISSION_CLEAR_ALL (mission_type 255: all three) -> MISSION_ACK ACCEPTED;
- MISSION_SET_CURRENT -> MISSION_CURRENT.

ArduPilot keeps its home position as mission item 0 (``AP_Mission``: the list a ground
station downloads starts with home, and the one it uploads starts with a placeholder for
it); PX4's list is what was uploaded. Flying the mission is ``autopilot.py``'s job; fence and
rally items are stored and reported, not flown or enforced (the parameter fence is).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["NAV_COMMANDS", "MissionItem", "MissionServer"]

MISSION, FENCE, RALLY, ALL = 0, 1, 2, 255
MAX_ITEMS = 500  # per list; a longer upload gets MAV_MISSION_NO_SPACE

# What can be flown (MAV_CMD): waypoint, return, land, takeoff, and the speed change between them.
NAV_COMMANDS = frozenset({16, 20, 21, 22})
DO_CHANGE_SPEED = 178
MISSION_COMMANDS = NAV_COMMANDS | {DO_CHANGE_SPEED}
_FENCE_COMMANDS = frozenset({5000, 5001, 5002, 5003, 5004})  # return point, polygon and circle in/exclusion
_RALLY_COMMANDS = frozenset({5100})
_COMMANDS = {MISSION: MISSION_COMMANDS, FENCE: _FENCE_COMMANDS, RALLY: _RALLY_COMMANDS}
# Frames with latitude/longitude in x/y (degrees in MISSION_ITEM, degE7 in MISSION_ITEM_INT).
GLOBAL_FRAMES = frozenset({0, 3, 5, 6})  # GLOBAL, GLOBAL_RELATIVE_ALT and their _INT twins
RELATIVE_FRAMES = frozenset({3, 6})
_FRAMES = GLOBAL_FRAMES | {2}  # and MAV_FRAME_MISSION for items without a position


@dataclass(frozen=True)
class MissionItem:
    """One stored item; x and y in degE7 for global frames (as MISSION_ITEM_INT carries them)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    mission_type: int = MISSION

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7


@dataclass
class _Upload:
    mission_type: int
    count: int
    items: list[MissionItem]
    peer: tuple[int, int]
    last_request_s: float
    started_s: float


class MissionServer:
    """One vehicle's lists and transfers. ``send`` delivers replies; ``home`` gives the
    vehicle's home (lat, lon, alt AMSL) for ArduPilot's item 0; ``changed`` is told the
    mission_type whose list was replaced or cleared."""

    def __init__(
        self,
        send: Callable[[Any], None],
        px4: bool,
        home: Callable[[], tuple[float, float, float]],
        changed: Callable[[int], None] | None = None,
    ) -> None:
        self.send = send
        self.px4 = px4
        self.home = home
        self.changed = changed
        self.lists: dict[int, list[MissionItem]] = {MISSION: [], FENCE: [], RALLY: []}
        self.current = 0 if px4 else 1  # ArduPilot's item 0 is home
        self.upload: _Upload | None = None
        self.retry_s = 0.25 if px4 else 1.0
        self.timeout_s = 5.0 if px4 else 8.0

    # ------------------------------------------------------------------ reading
    def mission(self) -> list[MissionItem]:
        """The mission as flown and downloaded (ArduPilot: home at 0)."""
        items = self.lists[MISSION]
        if self.px4:
            return items
        lat, lon, alt = self.home()
        home = MissionItem(0, 0, 16, 0, 1, (0.0, 0.0, 0.0, 0.0), round(lat * 1e7), round(lon * 1e7), alt)
        return [home, *items[1:]]

    def _list(self, mission_type: int) -> list[MissionItem]:
        return self.mission() if mission_type == MISSION else self.lists[mission_type]

    # ------------------------------------------------------------------ messages
    def handle(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = int(getattr(msg, "mission_type", MISSION))
        typed = kind not in ("MISSION_SET_CURRENT", "MISSION_ACK")
        known = mission_type in (MISSION, FENCE, RALLY) or (
            kind == "MISSION_CLEAR_ALL" and mission_type == ALL
        )
        if typed and not known:
            self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        if kind == "MISSION_REQUEST_LIST":
            self.send(
                mavlink.MAVLink_mission_count_message(*peer, len(self._list(mission_type)), mission_type)
            )
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._send_item(peer, int(msg.seq), mission_type, as_int=kind == "MISSION_REQUEST_INT")
        elif kind == "MISSION_COUNT":
            self._start_upload(peer, int(msg.count), mission_type, now_s)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._receive_item(peer, msg, mission_type, now_s, as_int=kind == "MISSION_ITEM_INT")
        elif kind == "MISSION_CLEAR_ALL":
            for t in (MISSION, FENCE, RALLY) if mission_type == ALL else (mission_type,):
                self._replace(t, [])
            self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)
        elif kind == "MISSION_SET_CURRENT":
            self.set_current(int(msg.seq))

    def set_current(self, seq: int) -> bool:
        """Make ``seq`` the current mission item (False if there is none such)."""
        first = 0 if self.px4 else 1
        if not first <= seq < len(self.mission()):
            return False
        self.current = seq
        self.send_current()
        return True

    def send_current(self) -> None:
        self.send(mavlink.MAVLink_mission_current_message(self.current, len(self.mission())))

    def update(self, now_s: float) -> None:
        """Repeat an unanswered request, or end a transfer that has timed out."""
        up = self.upload
        if up is None:
            return
        if now_s - up.started_s > self.timeout_s:
            self.upload = None
            self._ack(up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
        elif now_s - up.last_request_s >= self.retry_s:
            self._request(up, now_s)

    # ------------------------------------------------------------------ internals
    def _ack(self, peer: tuple[int, int], result: int, mission_type: int) -> None:
        self.send(mavlink.MAVLink_mission_ack_message(*peer, result, mission_type))

    def _send_item(self, peer: tuple[int, int], seq: int, mission_type: int, as_int: bool) -> None:
        items = self._list(mission_type)
        if not 0 <= seq < len(items):
            self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)
            return
        it = items[seq]
        current = int(mission_type == MISSION and seq == self.current)
        if as_int:
            self.send(
                mavlink.MAVLink_mission_item_int_message(
                    *peer,
                    seq,
                    it.frame,
                    it.command,
                    current,
                    it.autocontinue,
                    *it.params,
                    it.x,
                    it.y,
                    it.z,
                    mission_type,
                )
            )
        else:
            glob = it.frame in GLOBAL_FRAMES
            x, y = (it.x / 1e7, it.y / 1e7) if glob else (float(it.x), float(it.y))
            self.send(
                mavlink.MAVLink_mission_item_message(
                    *peer,
                    seq,
                    it.frame,
                    it.command,
                    current,
                    it.autocontinue,
                    *it.params,
                    x,
                    y,
                    it.z,
                    mission_type,
                )
            )

    def _start_upload(self, peer: tuple[int, int], count: int, mission_type: int, now_s: float) -> None:
        if count < 0 or count > MAX_ITEMS:
            self._ack(peer, mavlink.MAV_MISSION_NO_SPACE, mission_type)
            return
        if count == 0:
            self.upload = None
            self._replace(mission_type, [])
            self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)
            return
        # A new MISSION_COUNT starts over (the ground station restarted its upload).
        self.upload = _Upload(mission_type, count, [], peer, now_s, now_s)
        self._request(self.upload, now_s)

    def _request(self, up: _Upload, now_s: float) -> None:
        up.last_request_s = now_s
        self.send(mavlink.MAVLink_mission_request_int_message(*up.peer, len(up.items), up.mission_type))

    def _receive_item(
        self, peer: tuple[int, int], msg: Any, mission_type: int, now_s: float, as_int: bool
    ) -> None:
        up = self.upload
        if up is None or peer != up.peer or mission_type != up.mission_type:
            return  # not part of a transfer in progress (PX4 and ArduPilot ignore it too)
        seq = int(msg.seq)
        if seq != len(up.items):
            if seq > len(up.items):
                self._request(up, now_s)  # ask again for the one expected
            return  # a repeat of one already taken
        frame, command = int(msg.frame), int(msg.command)
        if frame not in _FRAMES:
            self.upload = None
            self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, mission_type)
            return
        if command not in _COMMANDS[mission_type]:
            self.upload = None
            self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        if as_int:
            x, y = int(msg.x), int(msg.y)
        else:
            if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
                self.upload = None
                self._ack(peer, mavlink.MAV_MISSION_INVALID_PARAM5, mission_type)
                return
            x, y = (
                (round(msg.x * 1e7), round(msg.y * 1e7))
                if frame in GLOBAL_FRAMES
                else (int(msg.x), int(msg.y))
            )
        if frame in GLOBAL_FRAMES and not (abs(x) <= 900_000_000 and abs(y) <= 1_800_000_000):
            self.upload = None
            self._ack(peer, mavlink.MAV_MISSION_INVALID_PARAM5, mission_type)
            return
        params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
        up.items.append(
            MissionItem(
                seq,
                frame,
                command,
                int(msg.current),
                int(msg.autocontinue),
                params,
                x,
                y,
                float(msg.z),
                mission_type,
            )
        )
        up.last_request_s = now_s
        if len(up.items) < up.count:
            self._request(up, now_s)
            return
        self.upload = None
        self._replace(mission_type, up.items)
        self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)

    def _replace(self, mission_type: int, items: list[MissionItem]) -> None:
        self.lists[mission_type] = [replace(it, seq=k) for k, it in enumerate(items)]
        if mission_type == MISSION:
            self.current = 0 if self.px4 else 1
        if self.changed is not None:
            self.changed(mission_type)
