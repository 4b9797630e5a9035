"""The clock estimator alone (swarmctl.link.timesync): synthetic TIMESYNC exchanges and samples.

Conventions as in the module: offset = controller clock - vehicle boot clock, so a
vehicle timestamp v stands for controller time v + offset.
"""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.link.timesync import ARRIVAL, TIMESYNC, WRAP_S, BootTimeUnwrapper, TimesyncEstimator

TRUE_OFFSET_S = -1000.25  # the vehicle had been up 1000.25 s when the controller started


def exchange(
    est: TimesyncEstimator, t_s: float, out_s: float, back_s: float, offset_s: float = TRUE_OFFSET_S
) -> bool:
    """One request sent at controller time t_s, out_s to the vehicle, back_s back."""
    ts1 = est.request(t_s)
    tc1 = round((t_s + out_s - offset_s) * 1e9)  # the vehicle's clock when it answers
    return est.add_timesync(tc1, ts1, t_s + out_s + back_s)


def jittery_delay(rng: random.Random, base_s: float = 0.2, jitter_s: float = 0.3) -> float:
    # Queueing delays: mostly well above the base, exponential tail, capped.
    return base_s + min(jitter_s, rng.expovariate(1.0 / (0.4 * jitter_s)))


def test_converges_near_the_true_offset_through_hundreds_of_ms_of_jitter() -> None:
    rng = random.Random(7)
    est = TimesyncEstimator()
    errors = []
    for k in range(40):
        t = 10.0 + k
        if k in (11, 23, 31):  # a few exchanges that met no queue either way
            out, back = 0.2 + rng.uniform(0, 0.002), 0.2 + rng.uniform(0, 0.002)
        else:
            out, back = jittery_delay(rng), jittery_delay(rng)
        assert exchange(est, t, out, back)
        offset = est.offset_s
        unc = est.uncertainty_s
        assert offset is not None and unc is not None
        errors.append(abs(offset - TRUE_OFFSET_S))
        assert errors[-1] <= unc + 1e-9  # the reported bound always holds
    assert est.source == TIMESYNC and est.samples == 16
    assert errors[-1] < 0.002  # within 2 ms, though single exchanges are off by up to 150 ms
    assert max(errors[11:]) < 0.002
    assert est.best_rtt_s == pytest.approx(0.4, abs=0.005)
    assert est.rtt_s is not None and 0.4 <= est.rtt_s <= 1.0
    assert est.to_controller_time(5.0) == pytest.approx(5.0 + TRUE_OFFSET_S, abs=0.002)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.5), st.floats(0.0, 0.5)), min_size=1, max_size=30))
def test_the_estimate_is_always_within_its_stated_bound(delays: list[tuple[float, float]]) -> None:
    est = TimesyncEstimator()
    for k, (out, back) in enumerate(delays):
        exchange(est, 3.0 + 0.7 * k, out, back)
        offset, unc = est.offset_s, est.uncertainty_s
        assert offset is not None and unc is not None
        # 2 us of slack: tc1 is rounded to the ns, and floats of ~1e3 s carry ~1e-13 s
        assert abs(offset - TRUE_OFFSET_S) <= unc + 2e-6
        best = est.best_rtt_s
        assert best is not None and unc <= best + 1e-9  # never worse than one round trip
        # the extremes (kept as the window changes, read at every tick) are the window's
        rtts = [s.rtt_s for s in est._samples]
        assert best == min(rtts) and est.worst_rtt_s == max(rtts)


def test_answers_that_are_not_ours_are_ignored() -> None:
    est = TimesyncEstimator()
    assert not est.add_timesync(123_000_000_000, 42, 1.0)  # a ts1 we never sent
    ts1 = est.request(1.0)
    assert est.add_timesync(5_000_000_000, ts1, 1.01)
    assert not est.add_timesync(5_000_000_000, ts1, 1.02)  # the same answer twice
    assert not est.add_timesync(0, est.request(2.0), 2.01)  # tc1 = 0 is a request, not an answer
    assert est.answers == 1 and est.samples == 1
    # Two requests in the same nanosecond still get distinct ts1 values.
    assert est.request(3.0) != est.request(3.0)


def test_a_clock_jump_restarts_the_window_at_once() -> None:
    est = TimesyncEstimator()
    for k in range(10):
        exchange(est, float(k), 0.01, 0.01)
    assert est.offset_s == pytest.approx(TRUE_OFFSET_S, abs=1e-6)
    # The vehicle rebooted (or its clock was set): its time is now 3 s since boot at t = 10.
    exchange(est, 10.0, 0.05, 0.05, offset_s=7.0)
    assert est.samples == 1 and est.resets == 1
    assert est.offset_s == pytest.approx(7.0, abs=1e-6)


def test_a_vehicle_clock_running_slow_is_tracked_within_the_newest_bounds() -> None:
    # A SITL that cannot keep up: its clock runs 10 % slow; old answers drift out of the window.
    est = TimesyncEstimator()
    for k in range(30):
        t = float(k)
        vehicle_t = 0.9 * t
        ts1 = est.request(t)
        est.add_timesync(round((vehicle_t + 0.001) * 1e9), ts1, t + 0.002)
        offset = est.offset_s
        assert offset is not None
        assert abs(offset - (t - vehicle_t)) <= 0.003  # the newest answer's bounds, plus slack
    assert est.samples < est.window


def test_fallback_offset_from_the_fastest_arrival_and_its_assumption() -> None:
    rng = random.Random(3)
    est = TimesyncEstimator()
    assert est.source is None and est.offset_s is None
    assert est.to_controller_time(1.0) != est.to_controller_time(1.0)  # NaN before anything
    min_latency_s = 0.03
    for k in range(100):  # 20 Hz, 5 s
        t = 50.0 + 0.05 * k  # controller time of the measurement
        latency = min_latency_s if k % 25 == 0 else min_latency_s + rng.uniform(0.0, 0.4)
        est.add_arrival(t - TRUE_OFFSET_S, t + latency)
    assert est.source == ARRIVAL and est.samples == 0 and est.rtt_s is None
    assert est.uncertainty_s is None  # the fallback cannot bound its error
    # It assumed the fastest sample had no latency: ages come out short by the minimum latency.
    assert est.offset_s == pytest.approx(TRUE_OFFSET_S + min_latency_s, abs=1e-9)
    # Once TIMESYNC answers, they win; the arrival bound still caps them.
    exchange(est, 60.0, 0.001, 0.001)
    assert est.source == TIMESYNC
    assert est.offset_s == pytest.approx(TRUE_OFFSET_S, abs=1e-6)


def test_a_timesync_estimate_never_dates_a_sample_after_its_arrival() -> None:
    est = TimesyncEstimator()
    exchange(est, 1.0, 0.0, 0.4)  # a lopsided exchange: the midpoint is 0.2 s too late
    offset = est.offset_s
    assert offset is not None and offset == pytest.approx(TRUE_OFFSET_S + 0.2)
    est.add_arrival(2.0 - TRUE_OFFSET_S, 2.05)  # taken at 2.0, arrived at 2.05
    assert est.offset_s == pytest.approx(TRUE_OFFSET_S + 0.05)
    assert est.to_controller_time(2.0 - TRUE_OFFSET_S) <= 2.05


def test_the_arrival_window_forgets_old_samples() -> None:
    est = TimesyncEstimator(arrival_window_s=5.0)
    est.add_arrival(-TRUE_OFFSET_S, 0.001)  # a very fast one, long ago
    for k in range(1, 200):
        t = 0.05 * k
        est.add_arrival(t - TRUE_OFFSET_S, t + 0.1)
    assert est.offset_s == pytest.approx(TRUE_OFFSET_S + 0.1)


def test_reset_forgets_samples_but_keeps_requests_in_flight_matchable() -> None:
    est = TimesyncEstimator()
    exchange(est, 1.0, 0.01, 0.01)
    est.add_arrival(1.0 - TRUE_OFFSET_S, 1.5)
    ts1 = est.request(2.0)
    est.reset()  # rebooted: its clock now reads 0.01 s at controller time 2.01
    assert est.source is None and est.samples == 0 and est.requests == 0
    assert est.best_rtt_s is None and est.worst_rtt_s is None
    assert est.add_timesync(round(0.01 * 1e9), ts1, 2.02)
    assert est.offset_s == pytest.approx(2.0, abs=1e-6)


# --- time_boot_ms --------------------------------------------------------------------------


def test_unwrap_crosses_the_32_bit_wrap_and_drops_old_and_repeated_samples() -> None:
    u = BootTimeUnwrapper()
    near_wrap = (1 << 32) - 100
    assert u.unwrap(near_wrap) == (near_wrap / 1000.0, False)
    assert u.unwrap(near_wrap) is None  # duplicate
    assert u.unwrap(near_wrap - 50) is None  # reordered: older than the one held
    assert u.unwrap(20) == ((near_wrap + 120) / 1000.0, False)  # past the wrap: 120 ms later
    assert u.unwrap((1 << 32) - 10) is None  # a straggler from before the wrap
    assert u.unwrap(70) == ((near_wrap + 170) / 1000.0, False)
    assert u.last_s == (near_wrap + 170) / 1000.0


def test_unwrap_takes_a_big_step_back_for_a_reboot() -> None:
    u = BootTimeUnwrapper(reboot_backward_s=2.0)
    assert u.unwrap(600_000) == (600.0, False)
    assert u.unwrap(598_500) is None  # 1.5 s back: reordering, not a reboot
    assert u.unwrap(1_500) == (1.5, True)  # 598.5 s back: a fresh boot clock
    assert u.reboots == 1
    assert u.unwrap(1_520) == (1.52, False)


def test_a_vehicle_up_for_60_days_maps_through_the_wrap() -> None:
    # time_boot_ms has wrapped once (49.7 days); TIMESYNC's tc1 (int64 ns) has not.
    up_s = 60 * 86400.0
    u, est = BootTimeUnwrapper(), TimesyncEstimator()
    offset = -up_s + 30.0  # controller clock = vehicle boot clock - 60 days + 30 s
    samples = []
    for k in range(20):
        t = 40.0 + 0.1 * k
        vehicle_ms = round((t - offset) * 1000)
        unwrapped = u.unwrap(vehicle_ms & 0xFFFFFFFF)
        assert unwrapped is not None
        samples.append(unwrapped[0])
        est.add_arrival(unwrapped[0], t + 0.02)
        ts1 = est.request(t)
        est.add_timesync(round((t + 0.001 - offset) * 1e9), ts1, t + 0.002)
    assert samples[0] == pytest.approx((40.0 - offset) % WRAP_S, abs=1e-3)
    assert est.source == TIMESYNC
    assert est.to_controller_time(samples[-1]) == pytest.approx(40.0 + 0.1 * 19, abs=0.002)
