"""The estimator: constant-velocity prediction and the uncertainty the commands sent bound."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from swarmctl.errors import ParamsError
from swarmctl.estimator import CommandHistory, predict

A = 3.0  # m/s^2


def _history(commands: list[np.ndarray], period_s: float = 0.05, sent: bool = True) -> CommandHistory:
    n = commands[0].shape[0]
    h = CommandHistory(n, period_s, horizon_s=4.0)
    for k, c in enumerate(commands):
        h.record(k * period_s, c, np.full(n, sent))
    return h


def test_prediction_moves_each_sample_on_at_its_velocity() -> None:
    pos = np.array([[0.0, 0.0, -10.0], [5.0, 0.0, -10.0]])
    vel = np.array([[2.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    est = predict(pos, vel, np.array([0.5, 1.0]), np.array([0.4, 0.4]), clock_error_s=np.zeros(2),
                  position_error_m=0.5, max_accel_m_s2=A)  # fmt: skip
    assert est.now_ned_m == pytest.approx(np.array([[1.0, 0.0, -10.0], [5.0, -1.0, -10.0]]))
    assert est.effect_ned_m == pytest.approx(np.array([[1.8, 0.0, -10.0], [5.0, -1.4, -10.0]]))
    # without a history: what braking or accelerating at A can do over the age
    assert est.uncertainty_m == pytest.approx(0.5 + 0.5 * A * np.array([0.25, 1.0]))


def test_a_hovering_vehicle_told_to_hover_has_no_deviation_at_any_age() -> None:
    zero = np.zeros((2, 3))
    h = _history([zero] * 80)  # 4 s of hover setpoints
    now = 79 * 0.05
    est = predict(np.zeros((2, 3)), zero, np.array([1.0, 1.0]), np.array([1.3, 1.3]),
                  clock_error_s=np.zeros(2), position_error_m=0.5, max_accel_m_s2=A,
                  history=h, now_s=now)  # fmt: skip
    assert est.uncertainty_m == pytest.approx([0.5, 0.5])


def test_commands_away_from_the_velocity_bound_the_deviation_by_age_times_the_difference() -> None:
    vel = np.array([[1.0, 0.0, 0.0]])
    cmds = [np.array([[1.0, 0.0, 0.0]])] * 60 + [np.array([[1.4, 0.0, 0.0]])] * 20
    h = _history(cmds)
    now = 79 * 0.05
    est = predict(np.zeros((1, 3)), vel, np.array([1.0]), np.array([0.5]), clock_error_s=np.zeros(1),
                  position_error_m=0.0, max_accel_m_s2=A, history=h, now_s=now)  # fmt: skip
    assert est.uncertainty_m[0] == pytest.approx(0.4)  # 1 s x 0.4 m/s, not A / 2 = 1.5 m


def test_commands_not_yet_arrived_do_not_count() -> None:
    vel = np.zeros((1, 3))
    cmds = [np.zeros((1, 3))] * 70 + [np.array([[5.0, 0.0, 0.0]])] * 10  # the last 0.5 s: 5 m/s
    h = _history(cmds)
    now = 79 * 0.05
    args: dict[str, Any] = {"clock_error_s": np.zeros(1), "position_error_m": 0.0, "max_accel_m_s2": A,
                            "history": h, "now_s": now}  # fmt: skip
    slow = predict(np.zeros((1, 3)), vel, np.array([0.5]), np.array([0.8]), fastest_way_out_s=np.array([0.6]),
                   **args)  # fmt: skip
    assert slow.uncertainty_m[0] == pytest.approx(0.0)
    fast = predict(np.zeros((1, 3)), vel, np.array([0.5]), np.array([0.8]), fastest_way_out_s=np.array([0.1]),
                   **args)  # fmt: skip
    assert fast.uncertainty_m[0] == pytest.approx(0.5 * A * 0.25)  # min(A age^2 / 2, 0.5 s x 5 m/s)


def test_a_gap_in_the_commands_or_a_window_older_than_the_history_falls_back() -> None:
    vel = np.zeros((2, 3))
    h = CommandHistory(2, 0.05, horizon_s=4.0)
    for k in range(80):
        h.record(k * 0.05, np.zeros((2, 3)), np.array([True, k != 70]))  # vehicle 2 missed one tick
    now = 79 * 0.05
    est = predict(np.zeros((2, 3)), vel, np.array([1.0, 1.0]), np.array([0.4, 0.4]),
                  clock_error_s=np.zeros(2), position_error_m=0.0, max_accel_m_s2=A,
                  history=h, now_s=now)  # fmt: skip
    assert est.uncertainty_m == pytest.approx([0.0, 0.5 * A])
    short = _history([np.zeros((1, 3))] * 10)  # 0.5 s of history, a 1 s old sample
    est = predict(np.zeros((1, 3)), np.zeros((1, 3)), np.array([1.0]), np.array([0.4]),
                  clock_error_s=np.zeros(1), position_error_m=0.0, max_accel_m_s2=A,
                  history=short, now_s=0.45)  # fmt: skip
    assert est.uncertainty_m[0] == pytest.approx(0.5 * A)


def test_history_parameters_are_checked() -> None:
    with pytest.raises(ParamsError, match="period_s"):
        CommandHistory(2, 0.0, 1.0)
    with pytest.raises(ParamsError, match="horizon_s"):
        CommandHistory(2, 0.05, float("nan"))


def test_history_keeps_the_last_records_in_time_order_across_the_ring() -> None:
    h = CommandHistory(2, 0.05, horizon_s=0.2)  # 6 slots
    for k in range(15):
        h.record(k * 0.05, np.full((2, 3), float(k)), np.array([True, k != 12]))
    assert h.time_s == pytest.approx(np.arange(9, 15) * 0.05)
    assert h.commands_ned_m_s[:, 0, 0] == pytest.approx(np.arange(9, 15))
    assert np.isnan(h.commands_ned_m_s[3, 1]).all()  # not sent at k = 12
    v = np.zeros((2, 3))
    # vehicle 0: rows 10-13 (a command of 13 in every axis); vehicle 1's window holds the gap
    diff = h.max_difference_m_s(np.array([0.5, 0.5]), np.array([0.65, 0.65]), v)
    assert diff[0] == pytest.approx(13.0 * np.sqrt(3.0))
    assert diff[1] == np.inf
    # a window reaching back before the oldest record kept is unknown
    assert h.max_difference_m_s(np.array([0.4, 0.6]), np.array([0.7, 0.7]), v)[0] == np.inf


def test_history_refuses_a_clock_that_runs_backwards() -> None:
    h = CommandHistory(1, 0.05, horizon_s=1.0)
    h.record(1.0, np.zeros((1, 3)), np.array([True]))
    with pytest.raises(ValueError, match="before the last one"):
        h.record(0.9, np.zeros((1, 3)), np.array([True]))
