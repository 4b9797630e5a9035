"""Regressions from intermittent test_unit_invariance failures (issue 8, determinism).

Offsets near 1e-160 square to subnormals or 0, so dividing by such a distance gave a
few-bit "direction" that changed with the unit: points closer than 1e-9 of the rule's
natural size now count as coincident (algorithm.md, choices 9 and 10). And the
conventional sum of unit repulsions, which has no length unit, was tested for zero
against 1e-9 * c, a threshold that moved with the unit.
"""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.flocking import RULES, FlockParams, compute

P = FlockParams.paper()
TARGET = np.array([150.0, -90.0])


@pytest.mark.parametrize("k", [1.0, 0.5, 0.01])
@pytest.mark.parametrize("obstacle", [[7.7e-161, 0.0], [7.7e-161, 7.7e-161], [0.0, 5e-324]])
def test_obstacle_a_tiny_distance_away_is_coincident(obstacle: list[float], k: float) -> None:
    out = compute([[0.0, 0.0]], [[0.0, 0.0]], np.array([obstacle]) * k, TARGET * k, P.scaled(k))
    # impact c (the maximum) in the weight, no direction (algorithm.md, choice 10); the
    # old law gave (-28.6, 0) or (-20.2, -20.2) at k = 1 and 0 at k = 0.01
    assert out.weights["avoidance"][0] == pytest.approx(P.t_a * P.avoidance_range)
    assert not out.vectors["avoidance"].any()


@pytest.mark.parametrize("k", [1.0, 0.5, 0.01])
def test_vehicles_a_tiny_distance_apart_are_coincident(k: float) -> None:
    tiny = compute(np.array([[0.0, 0.0], [1e-160, 0.0]]) * k, np.zeros((2, 2)), None, TARGET * k, P.scaled(k))
    same = compute(np.zeros((2, 2)), np.zeros((2, 2)), None, TARGET * k, P.scaled(k))
    assert tiny.weights["separation"][0] == pytest.approx(P.t_s * P.separation_range)
    assert not tiny.vectors["separation"].any()
    np.testing.assert_allclose(tiny.velocity, same.velocity, rtol=1e-15, atol=0.0)


def test_unit_invariance_case_hypothesis_found() -> None:
    # test_unit_invariance, --hypothesis-seed=13175: separation between vehicles 0 and 2
    # (8.2e-159 apart) differed by 1e-7 between k = 1 and k = 0.5
    pos = np.array([[0.0, 8.24999254e-159], [8.24999254e-159, -11.0], [8.24999254e-159, 8.24999254e-159]])
    vel = -np.ones((3, 2))
    a = compute(pos, vel, np.zeros((0, 2)), TARGET, P)
    b = compute(pos * 0.5, vel, np.zeros((0, 2)), TARGET * 0.5, P.scaled(0.5))
    np.testing.assert_allclose(a.velocity, b.velocity, rtol=1e-12, atol=1e-15)
    for r in RULES:
        np.testing.assert_allclose(a.vectors[r], b.vectors[r], rtol=1e-12, atol=1e-15, err_msg=r)


def test_small_but_real_distances_keep_their_direction() -> None:
    # 1e-6 is far above the threshold (1e-9 * c = 4e-8): the push still points away
    out = compute([[0.0, 0.0]], [[0.0, 0.0]], np.array([[1e-6, 0.0]]), None, P)
    np.testing.assert_allclose(out.vectors["avoidance"][0], [-P.t_a * P.avoidance_range, 0.0])
    pair = compute(np.array([[0.0, 0.0], [0.0, 1e-6]]), np.zeros((2, 2)), None, None, P)
    np.testing.assert_allclose(pair.vectors["separation"][0], [0.0, -P.t_s * P.separation_range])


@pytest.mark.parametrize("k", [1.0, 0.01])
def test_target_a_tiny_distance_away_is_reached(k: float) -> None:
    out = compute([[0.0, 0.0]], [[0.0, 0.0]], None, np.array([1e-160, 1e-160]) * k, P.scaled(k))
    assert out.weights["migration"][0] == P.ideal_neighbours
    assert not out.vectors["migration"].any()


def test_tiny_command_under_min_speed_counts_as_at_rest() -> None:
    params = FlockParams.authors_code()
    out = compute([[0.0, 0.0]], [[1e-160, 1e-160]], None, None, params)
    np.testing.assert_array_equal(out.velocity[0], [1.1, 0.0])  # at rest: along +x, at the reset speed


def test_conventional_unit_push_zero_test_does_not_depend_on_the_unit() -> None:
    # test_unit_invariance, --hypothesis-seed=2816: the two unit pushes nearly cancel,
    # |sum| = 8e-7; against 1e-9 * c it was kept at k = 1 (c = 40) but zeroed at k = 20
    pos, obs = np.array([[0.0, 12.5]]), np.array([[38.0, 0.0], [38.0, 0.0], [1e-5, 0.0], [0.0, 13.0]])
    for k in (1.0, 20.0):
        out = compute(pos * k, np.zeros((1, 2)), obs * k, TARGET * k, P.scaled(k), scheme="conventional")
        np.testing.assert_allclose(out.vectors["avoidance"][0], [-5.2, 0.0], rtol=0.0, atol=1e-5)
