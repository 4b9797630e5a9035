"""Property tests for the flocking law: the properties algorithm.md lists."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.flocking import RULES, FlockParams, compute

P = FlockParams.paper()
coords = st.floats(-120.0, 120.0, allow_nan=False, width=64)
speeds = st.floats(-1.5, 1.5, allow_nan=False, width=64)


@st.composite
def swarms(draw: st.DrawFn, d: int = 2, max_n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = draw(st.integers(1, max_n))
    k = draw(st.integers(0, 6))
    pos = draw(arrays(np.float64, (n, d), elements=coords))
    vel = draw(arrays(np.float64, (n, d), elements=speeds))
    obs = draw(arrays(np.float64, (k, d), elements=coords))
    return pos, vel, obs


def _close(
    a: dict[str, np.ndarray], b: dict[str, np.ndarray], rtol: float = 1e-7, atol: float = 0.0
) -> None:
    for r in RULES:
        np.testing.assert_allclose(a[r], b[r], rtol=rtol, atol=atol, err_msg=r)


@settings(max_examples=60, deadline=None)
@given(swarms(), st.floats(0.01, 100.0), st.sampled_from(["adaptive", "conventional"]))
def test_unit_invariance(swarm, k, scheme) -> None:
    pos, vel, obs = swarm
    target = np.array([150.0, -90.0])
    a = compute(pos, vel, obs, target, P, scheme=scheme)
    b = compute(pos * k, vel, obs * k, target * k, P.scaled(k), scheme=scheme)
    _close(a.weights, b.weights, rtol=1e-7, atol=1e-9)
    _close(a.vectors, b.vectors, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(a.velocity, b.velocity, rtol=1e-7, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(swarms(), st.randoms(use_true_random=False))
def test_permutation_equivariance(swarm, rnd) -> None:
    pos, vel, obs = swarm
    perm = np.array(rnd.sample(range(len(pos)), len(pos)))
    a = compute(pos, vel, obs, [200.0, 200.0], P)
    b = compute(pos[perm], vel[perm], obs, [200.0, 200.0], P)
    np.testing.assert_allclose(a.velocity[perm], b.velocity, atol=1e-9)
    for r in RULES:
        np.testing.assert_allclose(a.weights[r][perm], b.weights[r], atol=1e-9)
        np.testing.assert_allclose(a.vectors[r][perm], b.vectors[r], atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(swarms())
def test_weight_ranges(swarm) -> None:
    pos, vel, obs = swarm
    out = compute(pos, vel, obs, [500.0, 0.0], P)
    m = P.ideal_neighbours
    w = out.weights
    lone = out.neighbour_count == 0
    assert np.all(w["migration"][lone] == m)
    assert np.all((w["migration"][~lone] > m) & (w["migration"][~lone] <= 2 * m))
    assert np.all((w["alignment"] >= 0) & (w["alignment"] <= m))
    np.testing.assert_array_equal(w["alignment"], w["cohesion"])
    limit = P.t_s * P.separation_range
    assert np.all((w["separation"] >= 0) & (w["separation"] <= limit + 1e-9))
    assert np.all((w["avoidance"] >= 0) & (w["avoidance"] <= P.t_a * P.avoidance_range + 1e-9))
    speed = np.linalg.norm(out.velocity, axis=-1)
    assert np.all(speed <= P.max_speed + 1e-9)


@settings(max_examples=80, deadline=None)
@given(swarms(), st.floats(0.0, 1.0))
def test_safety_ordering_at_or_below_d_min(swarm, frac) -> None:
    pos, vel, _ = swarm
    # put vehicle 1 within d_min of vehicle 0
    pos = np.vstack([pos, pos[:1] + np.array([frac * P.d_min, 0.0])])
    vel = np.vstack([vel, vel[:1]])
    out = compute(pos, vel, None, [500.0, 0.0], P)
    w = out.weights
    rest = w["migration"] + w["alignment"] + w["cohesion"]
    assert w["separation"][0] >= rest[0] - 1e-9
    assert w["separation"][-1] >= rest[-1] - 1e-9


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 5), st.integers(1, 8), st.integers(0, 5), st.data())
def test_batch_axis_equals_looping_over_episodes(b, n, k, data) -> None:
    pos = data.draw(arrays(np.float64, (b, n, 2), elements=coords))
    vel = data.draw(arrays(np.float64, (b, n, 2), elements=speeds))
    obs = data.draw(arrays(np.float64, (b, k, 2), elements=coords))
    tgt = data.draw(arrays(np.float64, (b, 2), elements=coords))
    act = data.draw(arrays(np.bool_, (b, n)))
    for scheme in ("adaptive", "conventional"):
        batched = compute(pos, vel, obs, tgt, P, scheme=scheme, active=act)
        for e in range(b):
            one = compute(pos[e], vel[e], obs[e], tgt[e], P, scheme=scheme, active=act[e])
            np.testing.assert_allclose(batched.velocity[e], one.velocity, atol=1e-12)
            np.testing.assert_array_equal(batched.neighbour_count[e], one.neighbour_count)
            for r in RULES:
                np.testing.assert_allclose(batched.vectors[r][e], one.vectors[r], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(swarms())
def test_2d_equals_3d_with_zero_altitude(swarm) -> None:
    pos, vel, obs = swarm
    z = lambda a: np.concatenate([a, np.zeros((*a.shape[:-1], 1))], axis=-1)  # noqa: E731
    a = compute(pos, vel, obs, [50.0, 70.0], P)
    b = compute(z(pos), z(vel), z(obs), [50.0, 70.0, 0.0], P)
    np.testing.assert_allclose(b.velocity[:, :2], a.velocity, atol=1e-12)
    assert not b.velocity[:, 2].any()
    _close(a.weights, b.weights, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.integers(2, 60), st.integers(0, 40), st.integers(0, 2**31), st.booleans())
def test_dense_equals_indexed_neighbour_search(b, n, k, seed, three_d) -> None:
    rng = np.random.default_rng(seed)
    d = 3 if three_d else 2
    pos = rng.uniform(0, 150, size=(b, n, d))
    vel = rng.normal(0, 1, size=(b, n, d))
    obs = rng.uniform(0, 150, size=(b, k, d))
    act = rng.random((b, n)) > 0.1
    dense = compute(pos, vel, obs, np.full(d, 300.0), P, active=act, neighbour_search="dense")
    tree = compute(pos, vel, obs, np.full(d, 300.0), P, active=act, neighbour_search="tree")
    np.testing.assert_array_equal(dense.neighbour_count, tree.neighbour_count)
    np.testing.assert_allclose(dense.velocity, tree.velocity, rtol=1e-9, atol=1e-9)
    _close(dense.weights, tree.weights, rtol=1e-9, atol=1e-9)
    _close(dense.vectors, tree.vectors, rtol=1e-9, atol=1e-9)


def test_dense_equals_indexed_at_large_n() -> None:
    rng = np.random.default_rng(7)
    pos = rng.uniform(0, 1500, size=(2000, 2))
    vel = rng.normal(0, 1, size=(2000, 2))
    obs = rng.uniform(0, 1500, size=(500, 2))
    dense = compute(pos, vel, obs, [2000.0, 2000.0], P, neighbour_search="dense")
    auto = compute(pos, vel, obs, [2000.0, 2000.0], P)
    assert dense.neighbour_count.mean() > 2  # a flock-like density, not an empty sky
    np.testing.assert_array_equal(dense.neighbour_count, auto.neighbour_count)
    np.testing.assert_allclose(dense.velocity, auto.velocity, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 60), st.integers(0, 30), st.integers(0, 2**31),
       st.sampled_from(["dense", "tree"]), st.sampled_from(["adaptive", "conventional"]))
def test_evaluating_a_subset_equals_those_rows_of_the_full_call(b, n, k, seed, search, scheme) -> None:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 150, size=(b, n, 2))
    vel = rng.normal(0, 1, size=(b, n, 2))
    obs = rng.uniform(0, 150, size=(b, k, 2))
    act = rng.random((b, n)) > 0.1
    ev = rng.random((b, n)) > 0.6
    full = compute(pos, vel, obs, [300.0, 300.0], P, scheme=scheme, active=act, neighbour_search=search)
    part = compute(pos, vel, obs, [300.0, 300.0], P, scheme=scheme, active=act, evaluate=ev,
                   neighbour_search=search)
    shown = ev & act
    np.testing.assert_allclose(part.velocity[shown], full.velocity[shown], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(part.neighbour_count[shown], full.neighbour_count[shown])
    assert not part.velocity[~shown].any() and not part.neighbour_count[~shown].any()
    for r in RULES:
        np.testing.assert_allclose(part.vectors[r][shown], full.vectors[r][shown], rtol=1e-12, atol=1e-12)
        assert not part.weights[r][~shown].any()
