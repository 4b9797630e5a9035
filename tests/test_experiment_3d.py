"""3-D fast-time episodes (world.dimensions: 3): vertical gaps, obstacle columns, 3-D
separation, the shipped 3-D mission, determinism, and the 2-D spec left as it was."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmctl.errors import MissionError
from swarmctl.experiment import episodes, scenario
from swarmctl.experiment.episodes import min_separation, run_episodes
from swarmctl.experiment.scenario import episode_setup
from swarmctl.experiment.spec import ExperimentSpec, load_experiment, spec_from_dict, spec_to_dict
from swarmctl.obstacles import Box
from swarmctl.sim.world import (
    DENSE_MAX_DRONES,
    ObstacleField,
    column_collisions,
    column_distance,
    drone_collisions,
)
from swarmctl.trace import Trace

MISSIONS = Path(__file__).resolve().parent.parent / "missions"

# A law that sees nothing (ranges far below the spacing): each drone flies straight at
# the target at max_speed, so an episode can be worked out by hand.
BLIND = {"perception_radius": 0.02, "separation_range": 0.02, "avoidance_range": 0.02, "d_min": 0.01,
         "max_speed": 1.0}


def _spec(dims: int = 3, **world: Any) -> ExperimentSpec:
    w: dict[str, Any] = {"edges": "open", "arrival_radius": 5.0}
    if dims == 3:
        w.update(dimensions=3, size=[1000, 1000, 100], target=[10000.0, 0.0, 12.5])
    else:
        w.update(size=[1000, 1000], target=[10000.0, 0.0])
    w.update(world)
    return spec_from_dict({
        "name": "hand-3d",
        "world": w,
        "swarm": {"drones": 2, "start_region": [0, 0, 1, 1]},
        "flocking": dict(BLIND),
        "procedure": {"collision_distance": 2.0, "frame_cap": 10},
        "episodes": 1,
    })


def _with_starts(monkeypatch: pytest.MonkeyPatch, starts: list[list[float]]) -> None:
    """Episodes start at the given positions (their obstacle fields as the spec draws them)."""
    real = scenario.episode_setup

    def setup(spec: ExperimentSpec, episode: int) -> tuple[Any, ObstacleField]:
        _, field = real(spec, episode)
        return np.array(starts, dtype=np.float64), field

    monkeypatch.setattr(episodes, "episode_setup", setup)


def test_drones_stacked_vertically_do_not_collide_in_3d(monkeypatch: pytest.MonkeyPatch) -> None:
    """Same x/y, 5 m apart vertically, collision distance 2: no crash in 3-D, a pair in 2-D."""
    starts = [[0.0, 0.0, 10.0], [0.0, 0.0, 15.0]]
    _with_starts(monkeypatch, starts)
    spec = _spec()
    (res,), _ = run_episodes(spec, "adaptive", [0])
    assert res.crashed_drone == 0 and res.crashed == 0 and res.frames == 10
    # By hand: each drone flies at 1 per update along the line to the target.
    p = np.array(starts)
    u = np.array(spec.target) - p
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    gaps = [float(np.linalg.norm((p[0] + k * u[0]) - (p[1] + k * u[1]))) for k in range(1, 11)]
    assert res.min_separation == pytest.approx(min(gaps), rel=1e-12)
    assert 4.99 < res.min_separation < 5.0

    _with_starts(monkeypatch, [s[:2] for s in starts])
    (flat,), _ = run_episodes(_spec(dims=2), "adaptive", [0])
    assert flat.crashed_drone == 2 and flat.min_separation == 0.0


def test_collisions_and_min_separation_by_hand() -> None:
    pos = np.array([[[0.0, 0.0, 0.0], [3.0, 0.0, 4.0], [10.0, 10.0, 10.0]]])
    act = np.ones((1, 3), dtype=bool)
    assert min_separation(pos, act, dims=3)[0] == pytest.approx(5.0)
    assert min_separation(pos, act)[0] == pytest.approx(3.0)  # the default stays horizontal
    assert not drone_collisions(pos, act, 4.0, dims=3).any()
    assert drone_collisions(pos, act, 4.0).tolist() == [[True, True, False]]
    # Many drones (the k-d tree paths) agree with the dense arithmetic in 3-D.
    rng = np.random.default_rng(3)
    many = rng.uniform(0.0, 200.0, (2, 3 * DENSE_MAX_DRONES, 3))
    live = rng.random(many.shape[:2]) < 0.9
    d = many[:, :, None, :] - many[:, None, :, :]
    d2 = np.einsum("bijd,bijd->bij", d, d)
    pair = live[:, :, None] & live[:, None, :] & ~np.eye(many.shape[1], dtype=bool)
    want = np.sqrt(np.where(pair, d2, np.inf).min(axis=(1, 2)))
    assert np.allclose(min_separation(many, live, dims=3), want, rtol=1e-12)
    hit = (pair & (d2 < 3.0**2)).any(axis=-1)
    assert np.array_equal(drone_collisions(many, live, 3.0, dims=3), hit)


def test_column_distance_below_and_above_the_top() -> None:
    field = ObstacleField.from_shapes([Box((0.0, 0.0), (2.0, 2.0))])
    pos = np.array([[3.0, 0.0, 1.0], [3.0, 0.0, 14.0], [0.0, 0.0, 11.0], [0.0, 0.0, 5.0]])
    got = column_distance(field, pos, 10.0)
    assert got == pytest.approx([2.0, math.hypot(2.0, 4.0), 1.0, 0.0])
    assert column_distance(field, pos, None) == pytest.approx([2.0, 2.0, 0.0, 0.0])  # unbounded
    assert column_collisions(field, pos, 1.5, 10.0).tolist() == [False, False, True, True]


@pytest.mark.parametrize(("height", "crashed"), [(10.0, 1), (None, 2)])
def test_a_drone_above_a_column_flies_over_it(
    monkeypatch: pytest.MonkeyPatch, height: float | None, crashed: int
) -> None:
    """A 10 m column across both paths: the drone at 5 m hits it, the one at 15 m passes over
    (with an unbounded column, both hit it)."""
    _with_starts(monkeypatch, [[0.0, 0.0, 5.0], [0.0, 20.0, 15.0]])
    obstacles = {"generator": "fixed", "height": height,
                 "shapes": [{"type": "box", "center": [50, 10], "size": [10, 60]}]}
    spec = _spec(target=[200.0, 10.0, 10.0], obstacles=obstacles)
    spec = spec_from_dict({**spec_to_dict(spec), "procedure": {"collision_distance": 1.0, "frame_cap": 400}})
    (res,), _ = run_episodes(spec, "conventional", [0])
    assert res.crashed_obstacle == crashed and res.crashed_drone == 0
    assert res.arrived == 2 - crashed


def test_the_3d_mission_runs_with_3d_traces(tmp_path: Path) -> None:
    spec = load_experiment(MISSIONS / "metres-3d.yaml")
    assert spec.dimensions == 3 and spec.ceiling == 40.0 and len(spec.target) == 3
    starts, field = episode_setup(spec, 0)
    assert starts.shape == (10, 3) and (starts[:, 2] >= 4.0).all() and (starts[:, 2] <= 24.0).all()
    assert len(field.shapes) == 9  # 8 columns over the paper's diamonds, the walls
    short = spec_from_dict({**spec_to_dict(spec), "procedure": {**spec_to_dict(spec)["procedure"],
                                                                 "frame_cap": 120}})
    results, trace = run_episodes(short, "adaptive", [0, 1], trace_episode=1)
    assert len(results) == 2 and all(r.frames == 120 for r in results)
    assert trace is not None and trace.position.shape == (120, 10, 3) and trace.target.shape == (120, 3)
    assert trace.vectors["avoidance"].shape[-1] == 3
    z = trace.position[..., 2]
    assert (z >= 0.0).all() and (z <= 40.0).all() and np.ptp(z) > 1.0
    back = Trace.load(trace.save(tmp_path / "ep1.npz"))
    assert back.position.shape[-1] == 3
    # The same seed gives the same episodes, figure for figure (and trace for trace).
    again, trace2 = run_episodes(short, "adaptive", [0, 1], trace_episode=1)
    assert [repr(r) for r in again] == [repr(r) for r in results]
    assert trace2 is not None and np.array_equal(trace2.position, trace.position)


def test_3d_spec_round_trip_and_errors() -> None:
    spec = load_experiment(MISSIONS / "metres-3d.yaml")
    assert spec_from_dict(spec_to_dict(spec)) == spec
    data = spec_to_dict(spec)
    assert data["world"]["size"] == [300.0, 175.0, 40.0] and data["swarm"]["start_altitude"] == [4.0, 24.0]
    bad = [
        ("world", {**data["world"], "size": [300, 175]}, "world.size"),
        ("world", {**data["world"], "target": [1, 2, 50]}, "world.target"),
        ("swarm", {**data["swarm"], "start_altitude": [10, 5]}, "swarm.start_altitude"),
        ("guard", {"enabled": True}, "guard.enabled"),
    ]
    for section, value, field in bad:
        with pytest.raises(MissionError) as err:
            spec_from_dict({**data, section: value})
        assert err.value.field == field


def test_the_2d_spec_is_unchanged() -> None:
    """A 2-D file reads as before: no 3-D keys written back, and none accepted."""
    spec = load_experiment(MISSIONS / "metres-obstacles.yaml")
    assert spec.dimensions == 2 and spec.target == (287.5, 162.5)
    data = spec_to_dict(spec)
    assert "dimensions" not in data["world"] and "start_altitude" not in data["swarm"]
    assert "height" not in data["world"]["obstacles"] and len(data["world"]["size"]) == 2
    assert spec_from_dict(data) == spec
    starts, _ = episode_setup(spec, 3)
    assert starts.shape == (10, 2)
    for section, key, value in (("swarm", "start_altitude", [1, 2]), ("world", "obstacles", {"height": 5})):
        with pytest.raises(MissionError, match="3-D"):
            spec_from_dict({**data, section: {**data[section], key: value}})
    # The 3-D starts keep the 2-D draws of x and y (the altitude is drawn after them).
    three = spec_from_dict({**data, "world": {**data["world"], "dimensions": 3, "size": [300, 175, 40],
                                               "target": [287.5, 162.5, 10]},
                            "swarm": {**data["swarm"], "start_altitude": [4, 24]}})
    starts3, _ = episode_setup(three, 3)
    assert np.array_equal(starts3[:, :2], starts)
