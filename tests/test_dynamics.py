"""Dynamics backends behind one step() contract."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmctl.errors import ParamsError
from swarmctl.sim.dynamics import KinematicState, make_dynamics


def _state(n: int = 3, d: int = 2) -> KinematicState:
    return KinematicState(np.zeros((n, d)), np.zeros((n, d)))


def test_ideal_move_first_is_the_authors_adaptive_update() -> None:
    ideal = make_dynamics("ideal")
    s = KinematicState(np.zeros((1, 2)), np.array([[1.0, 0.0]]))
    out = ideal.step(s, np.array([[0.0, 1.2]]), 1.0)
    assert out.position == pytest.approx(np.array([[1.0, 0.0]]))  # moved with the old velocity
    assert out.velocity == pytest.approx(np.array([[0.0, 1.2]]))
    assert s.position[0, 0] == 0.0  # input untouched


def test_ideal_command_first_moves_with_the_command() -> None:
    ideal = make_dynamics("ideal", order="command_first")
    s = KinematicState(np.zeros((1, 2)), np.array([[1.0, 0.0]]))
    out = ideal.step(s, np.array([[0.0, 1.2]]), 2.0)
    assert out.position == pytest.approx(np.array([[0.0, 2.4]]))


def test_moving_mask_freezes_vehicles_and_batches() -> None:
    ideal = make_dynamics("ideal", order="command_first")
    s = KinematicState(np.zeros((4, 3, 2)), np.zeros((4, 3, 2)))
    moving = np.zeros((4, 3), dtype=bool)
    moving[:, 1] = True
    out = ideal.step(s, np.ones((4, 3, 2)), 1.0, moving=moving)
    assert np.all(out.position[:, 1] == 1.0)
    assert np.all(out.position[:, [0, 2]] == 0.0)
    assert np.all(out.velocity[:, [0, 2]] == 0.0)


def test_multicopter_first_order_response_without_saturation() -> None:
    mc = make_dynamics("multicopter", time_constant_s=0.5, max_accel_m_s2=1e9)
    s = _state(1, 3)
    cmd = np.array([[2.0, 0.0, 0.0]])
    t = 0.0
    for _ in range(100):
        s = mc.step(s, cmd, 0.01)
        t += 0.01
    expected = 2.0 * (1.0 - math.exp(-t / 0.5))
    assert s.velocity[0, 0] == pytest.approx(expected, rel=1e-9)
    # Trapezoid integration of the exact velocity is close to the analytic position.
    analytic = 2.0 * (t - 0.5 * (1.0 - math.exp(-t / 0.5)))
    assert s.position[0, 0] == pytest.approx(analytic, rel=1e-3)


def test_multicopter_acceleration_limit() -> None:
    mc = make_dynamics("multicopter", time_constant_s=0.1, max_accel_m_s2=2.0)
    s = _state(2, 2)
    cmd = np.array([[10.0, 0.0], [0.0, -10.0]])
    s = mc.step(s, cmd, 0.5)
    assert np.linalg.norm(s.velocity, axis=1) == pytest.approx([1.0, 1.0])
    assert s.velocity[1, 1] == pytest.approx(-1.0)


def test_multicopter_wind_drifts_to_command_plus_wind() -> None:
    mc = make_dynamics("multicopter", time_constant_s=0.2, max_accel_m_s2=50.0)
    s = _state(1, 2)
    for _ in range(200):
        s = mc.step(s, np.array([[1.0, 0.0]]), 0.05, wind_m_s=np.array([0.0, 0.5]))
    assert s.velocity[0] == pytest.approx([1.0, 0.5], abs=1e-6)


def test_bad_names_and_values_are_params_errors() -> None:
    with pytest.raises(ParamsError, match="unknown dynamics"):
        make_dynamics("rocket")
    with pytest.raises(ParamsError, match="time_constant_s"):
        make_dynamics("multicopter", time_constant_s=0.0)
    with pytest.raises(ParamsError, match="order"):
        make_dynamics("ideal", order="sideways")
    with pytest.raises(ParamsError, match="ideal"):
        make_dynamics("ideal", tau=1.0)
    with pytest.raises(ParamsError, match="dt_s"):
        make_dynamics("ideal").step(_state(), np.zeros((3, 2)), 0.0)


def test_ideal_wind_drifts_and_3d_works() -> None:
    ideal = make_dynamics("ideal", order="command_first")
    s = KinematicState(np.zeros((2, 3)), np.zeros((2, 3)))
    cmd = np.array([[1.0, 0.0, -0.5], [0.0, 0.0, 0.0]])
    out = ideal.step(s, cmd, 0.5, wind_m_s=np.array([0.0, 2.0, 0.0]))
    assert out.velocity.tolist() == [[1.0, 2.0, -0.5], [0.0, 2.0, 0.0]]
    assert out.position.tolist() == [[0.5, 1.0, -0.25], [0.0, 1.0, 0.0]]
