"""Link trust: is a position sample plausible for the vehicle it claims to come from?

Pure arithmetic over one vehicle's accepted samples: no I/O, no clock of its own
(every time is the controller's clock, passed in). The network asks
:meth:`PositionCheck.judge` before it uses a GLOBAL_POSITION_INT and calls
:meth:`PositionCheck.accept` for each one it uses; a rejected sample is counted by
reason, reported, and never reaches the vehicle's state (so the baseline the next
sample is judged against is always a sample that was used). The checks, in order
(docs/mavlink.md, "Link trust"):

``rate``
    more GLOBAL_POSITION_INT than ``rate_factor`` (5) x the requested stream rate
    (50 Hz before one is requested), through a token bucket of ``rate_burst_s``
    seconds' worth: a second sender or a flood. The excess is rejected.
``clock_back``
    ``time_boot_ms`` stepped back by 2 s or more (a smaller step back, or a repeat,
    is reordering: dropped, not rejected). A reboot does that, and is taken (the
    vehicle's clock is learnt anew) once its old clock has gone quiet: no sample
    used for ``quiet_s`` (1 s, and at least 3 stream periods). While the old clock
    still sends, a second clock is a second sender.
``clock_ahead``
    a stamp that puts the measurement after its arrival: the sample's (arrival -
    vehicle time) is smaller than the smallest of the last 10 s of samples used by
    more than the lead limit, ``lead_floor_s`` + ``lead_spread_factor`` x the spread of
    those values (the link's delay jitter), 2 s in the first 5 s of a clock. A
    sender stamping ahead would otherwise make every genuine sample "older" than
    its own and drop them. Taken as a new clock once the old one is quiet, as above.
``speed``
    a reported velocity above ``max_speed_m_s``.
``jump``
    ``|dp - (v_last + v_new) / 2 * dt| > max_speed_m_s * dt + gnss_sigmas * h_acc + gnss_floor_m``:
    the displacement since the last sample used disagrees with the two samples'
    velocities and the time between them. ``dt`` is the vehicle clock's (the true
    time between the measurements), at most the arrival gap + the lead limit (the
    arrival gap + the lead limit across a new clock or without stamps); ``h_acc`` is
    the newest GPS_RAW_INT.h_acc (1 sigma), ``h_acc_default_m`` before one, at most
    ``h_acc_cap_m`` (a sender cannot widen the bound at will).

What it cannot do: tell a forger apart that knows the vehicle's clock and track
and stays within these bounds of it. Only MAVLink 2 signing does that.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

__all__ = ["REASONS", "PositionCheck", "Rejection", "TrustLimits"]

# Why a packet or a sample was rejected; "source" is a packet for a bound vehicle from
# another address (swarmctl.link.network), the others are PositionCheck's.
REASONS: tuple[str, ...] = ("source", "rate", "clock_back", "clock_ahead", "speed", "jump")

_EARTH_RADIUS_M = 6_371_008.8  # mean radius: a displacement of metres is off by < 0.5 %
_DEG = math.pi / 180.0
_M_PER_DEG = _EARTH_RADIUS_M * _DEG


@dataclass(frozen=True)
class TrustLimits:
    """The bounds of :class:`PositionCheck`; see the module doc."""

    max_speed_m_s: float = 20.0  # the fastest a vehicle of the mission can really go
    gnss_sigmas: float = 3.0
    gnss_floor_m: float = 3.0
    h_acc_default_m: float = 2.5  # before the vehicle's first GPS_RAW_INT.h_acc
    h_acc_cap_m: float = 5.0
    rate_factor: float = 5.0
    rate_burst_s: float = 2.0
    default_rate_hz: float = 50.0  # before a stream rate is requested
    quiet_s: float = 1.0
    lead_floor_s: float = 0.25
    lead_spread_factor: float = 1.5
    lead_warmup_s: float = 2.0
    warmup_span_s: float = 5.0
    lead_window_s: float = 10.0

    def allowance_m(self, h_acc_m: float | None) -> float:
        """The GNSS part of the ``jump`` bound for a reported 1-sigma ``h_acc_m``."""
        h = self.h_acc_default_m if h_acc_m is None or not h_acc_m > 0.0 else h_acc_m
        return self.gnss_sigmas * min(h, self.h_acc_cap_m) + self.gnss_floor_m


class Rejection(NamedTuple):
    reason: str  # one of REASONS
    detail: str  # for the warning line


class PositionCheck:
    """One vehicle's baseline: its last sample used, its stream's token bucket, its delays."""

    __slots__ = (
        "_alt",
        "_bucket_s",
        "_last_s",
        "_last_vehicle_s",
        "_lat",
        "_lon",
        "_m_per_deg_lon",
        "_maxs",
        "_mins",
        "_since_s",
        "_tokens",
        "_vel",
        "limits",
    )  # fmt: skip

    def __init__(self, limits: TrustLimits | None = None) -> None:
        self.limits = limits or TrustLimits()
        self._tokens = 0.0
        self._bucket_s: float | None = None
        self._last_s: float | None = None  # arrival of the last sample used (controller clock)
        self._last_vehicle_s: float | None = None
        self._lat = self._lon = self._alt = 0.0
        self._m_per_deg_lon = _M_PER_DEG  # metres per degree of longitude at _lat
        self._vel = (0.0, 0.0, 0.0)
        self._since_s: float | None = None  # arrival of the first sample of the current clock
        # (arrival, arrival - vehicle time) of the samples used: sliding min and max.
        self._mins: deque[tuple[float, float]] = deque()
        self._maxs: deque[tuple[float, float]] = deque()

    # ------------------------------------------------------------ the checks

    def rate_ok(self, now: float, rate_hz: float | None) -> bool:
        """Take one GLOBAL_POSITION_INT from the bucket; False when it is empty."""
        lim = self.limits
        r = lim.rate_factor * (rate_hz if rate_hz is not None and rate_hz > 0.0 else lim.default_rate_hz)
        cap = max(r * lim.rate_burst_s, 10.0)
        if self._bucket_s is None:
            tokens = cap
        else:
            tokens = min(cap, self._tokens + max(0.0, now - self._bucket_s) * r)
        self._bucket_s = now
        if tokens < 1.0:
            self._tokens = tokens
            return False
        self._tokens = tokens - 1.0
        return True

    def quiet(self, now: float, rate_hz: float | None) -> bool:
        """No sample used for ``quiet_s`` (and 3 stream periods): a new clock may be taken."""
        if self._last_s is None:
            return True
        period_s = 1.0 / rate_hz if rate_hz is not None and rate_hz > 0.0 else 0.0
        return now - self._last_s >= max(self.limits.quiet_s, 3.0 * period_s)

    def lead_limit_s(self, now: float) -> float:
        """How far ahead of the fastest recent sample a stamp may put a measurement."""
        lim = self.limits
        self._prune(now)
        if self._since_s is None or self._last_s is None or not self._mins:
            return lim.lead_warmup_s
        if self._last_s - self._since_s < lim.warmup_span_s:
            return lim.lead_warmup_s
        spread = self._maxs[0][1] - self._mins[0][1]
        return lim.lead_floor_s + lim.lead_spread_factor * spread

    def judge(
        self,
        now: float,
        vehicle_s: float | None,
        stepped_back: bool,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        velocity_ned_m_s: tuple[float, float, float],
        h_acc_m: float | None,
        rate_hz: float | None = None,
    ) -> tuple[Rejection | None, bool]:
        """(why the sample is rejected or None, whether it starts a new vehicle clock).

        ``vehicle_s``: its time_boot_ms unwrapped (None: not stamped); ``stepped_back``:
        that stamp is 2 s or more behind the last one used (the unwrapper's reboot).
        The common case (a sample close to the last, on time) takes about 1 us: the lead
        limit is only worked out when a sample comes near it.
        """
        lim = self.limits
        vn, ve, vd = velocity_ned_m_s
        speed2 = vn * vn + ve * ve + vd * vd
        max_speed = lim.max_speed_m_s
        if speed2 > max_speed * max_speed:
            return Rejection("speed", f"reported speed {math.sqrt(speed2):.1f} m/s, above "
                                      f"{max_speed:g} m/s"), False  # fmt: skip
        last_s = self._last_s
        if last_s is None:
            return None, True
        new_clock = stepped_back
        last_vehicle_s = self._last_vehicle_s
        gap_s = now - last_s if now > last_s else 0.0
        lead_limit: float | None = None
        if vehicle_s is not None and last_vehicle_s is not None:
            if stepped_back:
                if not self.quiet(now, rate_hz):
                    back = last_vehicle_s - vehicle_s
                    return Rejection("clock_back", f"time_boot_ms {back:.1f} s behind the samples its "
                                                   "clock still sends"), False  # fmt: skip
            elif self._mins and self._mins[0][1] - (now - vehicle_s) > lim.lead_floor_s:
                lead_limit = self.lead_limit_s(now)  # (prunes the window first)
                lead = self._mins[0][1] - (now - vehicle_s) if self._mins else 0.0
                if lead > lead_limit:
                    if not self.quiet(now, rate_hz):
                        return Rejection("clock_ahead", f"stamped {lead:.2f} s ahead of its clock "
                                                        f"(limit {lead_limit:.2f} s)"), False  # fmt: skip
                    new_clock = True
        if vehicle_s is None or last_vehicle_s is None or new_clock:
            dt = gap_s + (lead_limit if lead_limit is not None else self.lead_limit_s(now))
        else:
            dt = vehicle_s - last_vehicle_s
            if dt < 0.0:
                dt = 0.0
            elif dt > gap_s + lim.lead_floor_s:  # more than the arrivals say: at most + the limit
                cap_s = gap_s + (lead_limit if lead_limit is not None else self.lead_limit_s(now))
                if dt > cap_s:
                    dt = cap_s
        dn = (lat_deg - self._lat) * _M_PER_DEG
        dlon = lon_deg - self._lon
        if not -180.0 <= dlon <= 180.0:
            dlon = (dlon + 180.0) % 360.0 - 180.0
        de = dlon * self._m_per_deg_lon
        dd = self._alt - alt_m
        un, ue, ud = self._vel
        half = 0.5 * dt
        en = dn - (un + vn) * half
        ee = de - (ue + ve) * half
        ed = dd - (ud + vd) * half
        err2 = en * en + ee * ee + ed * ed
        bound = max_speed * dt + lim.allowance_m(h_acc_m)
        if err2 > bound * bound:
            moved = math.sqrt(dn * dn + de * de + dd * dd)
            return Rejection("jump", f"moved {moved:.1f} m in {dt:.2f} s, {math.sqrt(err2):.1f} m from "
                                     f"what its velocity says (bound {bound:.1f} m)"), False  # fmt: skip
        return None, new_clock

    def accept(
        self,
        now: float,
        vehicle_s: float | None,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        velocity_ned_m_s: tuple[float, float, float],
        new_clock: bool = False,
    ) -> None:
        """The network used this sample: it is the baseline of the next."""
        if new_clock or self._since_s is None:
            self._mins.clear()
            self._maxs.clear()
            self._since_s = now
        self._last_s = now
        self._last_vehicle_s = vehicle_s
        if lat_deg != self._lat:
            self._m_per_deg_lon = _M_PER_DEG * math.cos(lat_deg * _DEG)
        self._lat, self._lon, self._alt = lat_deg, lon_deg, alt_m
        self._vel = velocity_ned_m_s
        if vehicle_s is None:
            return
        value = now - vehicle_s
        mins, maxs = self._mins, self._maxs
        while mins and mins[-1][1] >= value:
            mins.pop()
        mins.append((now, value))
        while maxs and maxs[-1][1] <= value:
            maxs.pop()
        maxs.append((now, value))
        self._prune(now)

    def _prune(self, now: float) -> None:
        horizon = now - self.limits.lead_window_s
        mins, maxs = self._mins, self._maxs
        while mins and mins[0][0] < horizon:
            mins.popleft()
        while maxs and maxs[0][0] < horizon:
            maxs.popleft()
