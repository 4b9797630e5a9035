"""Fast-time experiments: hand-checked episodes, collisions, arrival, caps, pairing, executors."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pytest

from swarmctl.errors import MissionError
from swarmctl.experiment.episodes import run_episodes
from swarmctl.experiment.metrics import EpisodeResult, mean_pairwise_distance, summarize
from swarmctl.experiment.runner import Cell, run_experiment
from swarmctl.experiment.scenario import episode_setup
from swarmctl.experiment.spec import (
    ExperimentSpec,
    apply_override,
    load_experiment,
    spec_from_dict,
    spec_to_dict,
)

# A law that sees nothing: ranges far below the drones' spacing, so each drone flies
# straight at the target at max_speed; the episode can be worked out by hand.
BLIND = {
    "perception_radius": 0.02,
    "separation_range": 0.02,
    "avoidance_range": 0.02,
    "d_min": 0.01,
    "max_speed": 1.0,
}


def _blind_spec(**over: Any) -> ExperimentSpec:
    data: dict[str, Any] = {
        "name": "blind",
        "world": {"size": [1000, 1000], "edges": "open", "target": [100, 15], "arrival_radius": 10},
        "swarm": {"drones": 3, "start_region": [0, 0, 1, 30]},
        "flocking": dict(BLIND),
        "procedure": {"collision_distance": 0.0, "frame_cap": 500},
        "episodes": 3,
        "seed": 11,
    }
    for key, value in over.items():
        apply_override(data, f"{key}={value}")
    return spec_from_dict(data)


def test_mean_pairwise_distance_by_hand() -> None:
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0], [50.0, 50.0]])
    act = np.array([True, True, True, False])
    assert mean_pairwise_distance(pos, act) == pytest.approx(4.0)  # (3 + 4 + 5) / 3
    assert mean_pairwise_distance(pos, np.array([True, False, False, False])) == 0.0


def _hand_episode(
    starts: np.ndarray, target: np.ndarray, radius: float, updates: int
) -> tuple[float, int, int]:
    """Straight flight at 1 unit per update; arrival removes; mean of per-frame pair distances."""
    pos = [np.array(p, dtype=float) for p in starts]
    flying = [True] * len(pos)
    heading = [(target - p) / np.linalg.norm(target - p) for p in pos]
    total, frames_flying, frame, arrived = 0.0, 0, 0, 0
    while any(flying):
        frame += 1
        for _ in range(updates):
            for i in range(len(pos)):
                if flying[i]:
                    pos[i] = pos[i] + heading[i]
        for i in range(len(pos)):
            if flying[i] and math.dist(pos[i], target) < radius:
                flying[i] = False
                arrived += 1
        alive = [p for p, f in zip(pos, flying, strict=True) if f]
        if alive:
            pairs = [math.dist(a, b) for k, a in enumerate(alive) for b in alive[k + 1 :]]
            total += sum(pairs) / len(pairs) if pairs else 0.0
            frames_flying += 1
    return total / frames_flying, frame, arrived


@pytest.mark.parametrize("updates", [1, 2])
@pytest.mark.parametrize("update", ["simultaneous", "sequential"])
def test_episode_matches_hand_computation(updates: int, update: str) -> None:
    spec = _blind_spec(**{"procedure.updates_per_frame": updates, "procedure.update": update})
    results, _ = run_episodes(spec, "adaptive", [0, 1, 2])
    for r in results:
        starts, _ = episode_setup(spec, r.index)
        comp, frames, arrived = _hand_episode(starts, np.array([100.0, 15.0]), 10.0, updates)
        assert r.compactness == pytest.approx(comp, rel=1e-9)
        assert r.frames == frames
        assert r.arrived == arrived == 3
        assert r.crashed == 0 and not r.capped


def test_obstacle_crash_is_exact_for_shapes() -> None:
    # A box across the straight path; the blind law does not avoid it.
    spec = _blind_spec()
    data = spec_to_dict(spec)
    data["world"]["obstacles"] = {
        "generator": "fixed",
        "shapes": [{"type": "box", "center": [50, 15], "size": [4, 200]}],
    }
    data["procedure"]["collision_distance"] = 1.0
    res, _ = run_episodes(spec_from_dict(data), "conventional", [0, 1])
    for r in res:
        assert r.crashed_obstacle == 3 and r.arrived == 0
        # Flying at 1 unit per frame from x <= 1 toward the box's face at x = 48 minus 1.
        assert 46 <= r.frames <= 48


def test_drone_collisions_start_at_the_configured_frame() -> None:
    close = {"swarm.start_region": "[0, 0, 1, 1]", "procedure.collision_distance": 5}
    at_once, _ = run_episodes(_blind_spec(**close), "adaptive", [0])
    assert at_once[0].crashed_drone == 3 and at_once[0].frames == 1
    assert at_once[0].compactness == 0.0  # no frame with a drone still flying
    # The blind drones converge on the target, so from frame 50 they are still within 5.
    later, _ = run_episodes(
        _blind_spec(**close, **{"procedure.drone_collisions_from_frame": 50}), "adaptive", [0]
    )
    assert later[0].crashed_drone == 3 and later[0].frames == 50


def test_frame_cap_marks_and_can_exclude() -> None:
    spec = _blind_spec(**{"procedure.frame_cap": 20})
    res, _ = run_episodes(spec, "adaptive", [0, 1])
    assert all(r.capped and r.frames == 20 for r in res)
    extra = EpisodeResult(7, 50.0, 1, 1, 0, 2, 80, False)
    summary = summarize([*res, extra], exclude_capped=True)
    assert summary.counted == 1 and summary.capped == 2
    assert summary.compactness_mean == 50.0 and summary.crashed == 1


def test_summary_confidence_interval() -> None:
    eps = [EpisodeResult(i, float(v), 0, 0, 0, 10, 100, False) for i, v in enumerate([1, 2, 3, 4])]
    s = summarize(eps, exclude_capped=False)
    half = 3.182446305284263 * np.std([1, 2, 3, 4], ddof=1) / 2.0  # t(0.975, 3)
    assert s.compactness_ci95 == pytest.approx((2.5 - half, 2.5 + half))


def _paper_small(episodes: int = 4) -> ExperimentSpec:
    data = spec_to_dict(load_experiment("missions/paper-obstacles.yaml"))
    data["episodes"] = episodes
    return spec_from_dict(data)


def test_paired_episodes_share_starts_and_layouts() -> None:
    spec = _paper_small()
    a = [episode_setup(spec, k) for k in range(4)]
    b = [episode_setup(spec.with_conventional_weight(4.0), k) for k in reversed(range(4))][::-1]
    for (sa, fa), (sb, fb) in zip(a, b, strict=True):
        assert np.array_equal(sa, sb)
        assert np.array_equal(fa.points, fb.points)
    assert not np.array_equal(a[0][1].points, a[1][1].points)
    # Both schemes' traces of an episode show the same obstacle field.
    result = run_experiment(spec, [Cell("adaptive"), Cell("conventional")], workers=1, trace_episode=2)
    ta, tc = result.traces["adaptive"], result.traces["conventional"]
    assert np.array_equal(ta.obstacle_points, tc.obstacle_points)
    assert np.array_equal(ta.obstacle_points, a[2][1].points)


def test_small_paper_experiment_and_batch_independence() -> None:
    spec = _paper_small(4)
    whole = run_experiment(spec, [Cell("adaptive"), Cell("conventional")], workers=1, trace_episode=0)
    split = run_experiment(spec, [Cell("adaptive"), Cell("conventional")], workers=1, chunk_size=3)
    for scheme in ("adaptive", "conventional"):
        assert whole.cell(scheme).episodes == split.cell(scheme).episodes
        s = whole.cell(scheme).summary
        assert s.episodes == 4 and s.arrived_all + s.crashed_all <= 40
        assert 40.0 < s.compactness_mean < 200.0 or s.counted == 0
    trace = whole.traces["adaptive"]
    # The trace is per update: two per frame; every rule's vector magnitude is recorded.
    assert trace.ticks == 2 * whole.cell("adaptive").episodes[0].frames
    assert trace.units == "unit" and trace.obstacle_points.shape == (383, 2)
    mig = np.linalg.norm(trace.vectors["migration"], axis=-1)
    assert np.all(mig[trace.active] > 0)


def test_process_pool_and_custom_executor_agree() -> None:
    spec = _blind_spec(**{"episodes": 6})
    cells = [Cell("adaptive"), Cell("conventional", 4.4)]
    local = run_experiment(spec, cells, workers=1)
    pool = run_experiment(spec, cells, workers=2, chunk_size=2)
    with ThreadPoolExecutor(2) as ex:
        threads = run_experiment(spec, cells, executor=ex, chunk_size=3)
    for c in ("adaptive", "conventional"):
        w = None if c == "adaptive" else 4.4
        assert local.cell(c, w).episodes == pool.cell(c, w).episodes == threads.cell(c, w).episodes
        assert [e.index for e in pool.cell(c, w).episodes] == list(range(6))


def test_sweep_weight_is_applied() -> None:
    spec = _paper_small()
    assert spec.flocking.fixed_weights.separation == 4.8
    s2 = spec.with_conventional_weight(5.6)
    assert s2.flocking.fixed_weights.separation == s2.flocking.fixed_weights.avoidance == 5.6
    assert s2.flocking.fixed_weights.migration == 2.0


def test_spec_dict_round_trip() -> None:
    for path in ("missions/paper-obstacles.yaml", "missions/paper-free.yaml"):
        spec = load_experiment(path)
        assert spec_from_dict(spec_to_dict(spec)) == spec
    spec = _blind_spec(**{"flocking.min_speed": "null"})
    assert spec.flocking.min_speed is None
    assert spec_from_dict(spec_to_dict(spec)) == spec


@pytest.mark.parametrize(
    ("key", "value", "field"),
    [
        ("procedure.collision_distance", "-1", "procedure.collision_distance"),
        ("procedure.update", "random", "procedure.update"),
        ("procedure.frame_cap.adaptive", "0", "procedure.frame_cap.adaptive"),
        ("swarm.drones", "0", "swarm.drones"),
        ("world.obstacles.generator", "maze", "world.obstacles.generator"),
        ("world.obstacles.shape", "{type: circle, radius: -2}", "world.obstacles.shape.radius"),
        ("world.target", "[1, 2, 3]", "world.target"),
        ("flocking.max_speed", "0", "flocking.max_speed"),
        ("flocking.colour", "1", "flocking.colour"),
        ("dynamics.backend", "rocket", "dynamics.backend"),
    ],
)
def test_spec_errors_name_the_field(key: str, value: str, field: str) -> None:
    data = spec_to_dict(load_experiment("missions/paper-obstacles.yaml"))
    apply_override(data, f"{key}={value}")
    with pytest.raises(MissionError) as info:
        spec_from_dict(data, "x.yaml")
    assert info.value.field == field
    assert str(info.value).startswith("x.yaml: ")


def test_missing_and_malformed_files(tmp_path: Any) -> None:
    with pytest.raises(MissionError, match="no such experiment file"):
        load_experiment(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(MissionError, match="not valid YAML"):
        load_experiment(bad)


def test_scaled_paper_layout_is_the_same_layout_in_metres() -> None:
    from swarmctl.experiment.scenario import episode_rngs, make_layout

    units = load_experiment("missions/paper-obstacles.yaml").layout
    metres = load_experiment("missions/metres-obstacles.yaml").layout
    a = make_layout(units, episode_rngs(0, 5)[1])
    b = make_layout(metres, episode_rngs(0, 5)[1])
    assert np.allclose(b.points, 0.25 * a.points)
    assert b.collide_with == "shapes"
    # Exact shapes: a diamond's centre is inside (distance 0), unlike the point test.
    centre = 0.25 * (a.points[0] + np.array([25.0, 0.0]))
    assert b.distance(centre[None])[0] == 0.0
    assert a.distance((4.0 * centre)[None])[0] > 9.0


def test_sequential_trace_records_every_drone() -> None:
    spec = _blind_spec(**{"procedure.update": "sequential"})
    results, trace = run_episodes(spec, "adaptive", [0, 1], trace_episode=1)
    assert trace is not None and trace.ticks == results[1].frames
    mig = np.linalg.norm(trace.vectors["migration"], axis=-1)
    assert np.allclose(mig[trace.active], 6.0)  # a lone drone: weight M, unit direction
    assert np.all(mig[~trace.active] == 0.0)


@pytest.mark.parametrize("update", ["simultaneous", "sequential"])
def test_obstacle_culling_is_exact(update: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The law sees only nearby obstacle points; with every point instead, not one
    episode may differ (the dynamics are chaotic, so any missed point would show)."""
    import swarmctl.experiment.episodes as ep

    data = spec_to_dict(load_experiment("missions/paper-obstacles.yaml"))
    data["procedure"]["update"] = update
    data["swarm"]["drones"] = 5 if update == "sequential" else 10
    spec = spec_from_dict(data)
    culled, _ = run_episodes(spec, "adaptive", range(3))
    original = ep._Candidates.__init__

    def everything(self: Any, points: Any, radius: float, margin: float) -> None:
        original(self, points, radius, margin=1e7)  # the candidate radius covers the world

    monkeypatch.setattr(ep._Candidates, "__init__", everything)
    full, _ = run_episodes(spec, "adaptive", range(3))
    assert culled == full
