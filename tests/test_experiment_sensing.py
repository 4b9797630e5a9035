"""The fast-time link and sensing model, the guard in experiments, and the defaults unchanged."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmctl.cli import main
from swarmctl.errors import MissionError
from swarmctl.experiment.episodes import min_separation, run_episodes
from swarmctl.experiment.metrics import EpisodeResult, summarize
from swarmctl.experiment.results import load_results
from swarmctl.experiment.scenario import episode_setup
from swarmctl.experiment.sensing import CommandLink, ObservedSwarm, delay_updates, link_generators
from swarmctl.experiment.spec import (
    ExperimentSpec,
    LinkSpec,
    SensingSpec,
    apply_override,
    load_experiment,
    spec_from_dict,
    spec_to_dict,
)

DT = 0.1


def _gens(episodes: range | list[int], seed: int = 0) -> list[tuple[np.random.Generator, ...]]:
    return [link_generators(seed, k) for k in episodes]


def _ramp(update: int, b: int, n: int) -> np.ndarray:
    """Every drone's x is the update index (so an observation tells which sample it is)."""
    pos = np.zeros((b, n, 2))
    pos[..., 0] = update
    pos[..., 1] = np.arange(n)
    return pos


def _observe_ramp(link: LinkSpec, updates: int, b: int = 4, n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(sample index seen (T, B, N), age (T, B, N)) over ``updates`` updates."""
    sw = ObservedSwarm(link, SensingSpec(), DT, _gens(range(b)), _ramp(0, b, n), np.zeros((b, n, 2)))
    seen, age = [], []
    for u in range(updates):
        obs = sw.observe(u, _ramp(u, b, n), np.zeros((b, n, 2)))
        seen.append(obs.position[..., 0].copy())
        age.append(obs.age_s.copy())
    return np.array(seen), np.array(age)


# --------------------------------------------------------------------------- the model


def test_delay_in_updates() -> None:
    assert delay_updates(0.3, 0.1) == 3  # 0.3 / 0.1 = 2.9999999999999996
    assert delay_updates(0.25, 0.1) == 3  # due between two updates: used at the next one
    assert delay_updates(0.0, 0.1) == 0


def test_latency_shifts_observations_by_its_updates() -> None:
    seen, age = _observe_ramp(LinkSpec(latency_ms=300), 40)
    t = np.arange(40)[:, None, None]
    assert np.array_equal(seen, np.broadcast_to(np.maximum(t - 3, 0), seen.shape))
    assert np.allclose(age[3:], 0.3)
    assert np.allclose(age[:3], 0.3 + np.arange(3)[:, None, None] * DT)  # the start, reported before


def test_zero_link_sees_the_truth() -> None:
    seen, age = _observe_ramp(LinkSpec(), 10)
    assert np.array_equal(seen[:, 0, 0], np.arange(10)) and np.all(age == 0.0)


def test_jitter_keeps_the_newest_sample_within_the_delay_bounds() -> None:
    seen, age = _observe_ramp(LinkSpec(latency_ms=200, jitter_ms=300), 400, b=8, n=4)
    ages = np.rint(age[10:] / DT).astype(int)
    # Delays are in (200, 500] ms, used from the next update: 3 to 5 updates old; a
    # sample overtaken by a newer one is never shown.
    assert set(np.unique(ages)) == {3, 4, 5}
    assert np.all(np.diff(seen, axis=0) >= 0)
    # Some samples were overtaken: the seen index sometimes jumps by more than one.
    assert np.any(np.diff(seen, axis=0) > 1)


def test_loss_keeps_the_old_sample_and_it_ages() -> None:
    seen, age = _observe_ramp(LinkSpec(loss=0.3), 2000, b=5, n=4)
    fresh = age == 0.0
    assert fresh.mean() == pytest.approx(0.7, abs=0.02)
    # A stale observation is exactly the last fresh one, its age counting up in updates.
    stale = ~fresh[1:]
    assert np.all(seen[1:][stale] == seen[:-1][stale])
    assert np.allclose(age[1:][stale], age[:-1][stale] + DT)
    assert np.all(seen[fresh] == np.broadcast_to(np.arange(2000)[:, None, None], seen.shape)[fresh])


def test_command_link_delays_and_holds_commands() -> None:
    b, n = 3, 2
    link = CommandLink(LinkSpec(latency_ms=300), DT, _gens(range(b)), (b, n, 2))
    applied = [link.send(u, np.full((b, n, 2), float(u + 1)))[0, 0, 0] for u in range(10)]
    assert applied == [0.0, 0.0, 0.0] + [float(u - 2) for u in range(3, 10)]  # hover, then 3 late
    lossy = CommandLink(LinkSpec(loss=0.5), DT, _gens(range(b)), (b, n, 2))
    got = np.array([lossy.send(u, np.full((b, n, 2), float(u + 1)))[..., 0] for u in range(200)])
    assert np.all(np.diff(got, axis=0) >= 0) and 0.4 < (np.diff(got, axis=0) > 0).mean() < 0.6


def test_gauss_markov_noise_statistics() -> None:
    sigma, tau = 0.8, 1.0  # 10 updates
    b, n, t = 100, 5, 3000
    sw = ObservedSwarm(LinkSpec(), SensingSpec(sigma, tau), DT, _gens(range(b)), np.zeros((b, n, 2)),
                       np.zeros((b, n, 2)))
    e = np.array([sw.observe(u, np.zeros((b, n, 2)), np.zeros((b, n, 2))).position.copy() for u in range(t)])
    assert e.std() == pytest.approx(sigma, rel=0.02)
    assert abs(e.mean()) < 0.02
    assert e[0].std() == pytest.approx(sigma, rel=0.05)  # stationary from the start
    for lag in (1, 5, 10, 20):
        rho = np.mean(e[lag:] * e[:-lag]) / np.mean(e * e)
        assert rho == pytest.approx(math.exp(-lag * DT / tau), abs=0.02)
    # tau = 0: white noise.
    w = ObservedSwarm(LinkSpec(), SensingSpec(sigma, 0.0), DT, _gens(range(b)), np.zeros((b, n, 2)),
                      np.zeros((b, n, 2)))
    zero = np.zeros((b, n, 2))
    ew = np.array([w.observe(u, zero, zero).position.copy() for u in range(500)])
    assert ew.std() == pytest.approx(sigma, rel=0.03)
    assert abs(np.mean(ew[1:] * ew[:-1]) / np.mean(ew * ew)) < 0.03


def test_model_is_seeded_per_episode() -> None:
    link, sensing = LinkSpec(latency_ms=100, jitter_ms=200, loss=0.2), SensingSpec(1.0, 2.0)

    def run(episodes: list[int], seed: int) -> np.ndarray:
        b = len(episodes)
        sw = ObservedSwarm(link, sensing, DT, _gens(episodes, seed), _ramp(0, b, 3), np.zeros((b, 3, 2)))
        return np.array([sw.observe(u, _ramp(u, b, 3), np.zeros((b, 3, 2))).position.copy()
                         for u in range(150)])

    a = run([0, 1, 2], 7)
    assert np.array_equal(a, run([0, 1, 2], 7))
    assert np.array_equal(a[:, 1], run([1], 7)[:, 0])  # an episode's link is its own, in any batch
    assert not np.array_equal(a, run([0, 1, 2], 8))
    assert not np.array_equal(a[:, 0], a[:, 1])


def test_min_separation_by_hand() -> None:
    pos = np.array([[[0.0, 0.0], [3.0, 4.0], [10.0, 0.0]]])
    assert min_separation(pos, np.array([[True, True, True]]))[0] == pytest.approx(5.0)
    assert min_separation(pos, np.array([[True, False, True]]))[0] == pytest.approx(10.0)
    assert min_separation(pos, np.array([[True, False, False]]))[0] == math.inf


# --------------------------------------------------------------------------- the spec


def _metres(**over: Any) -> ExperimentSpec:
    data = spec_to_dict(load_experiment("missions/metres-obstacles.yaml"))
    for key, value in over.items():
        apply_override(data, f"{key}={value}")
    return spec_from_dict(data, "x.yaml")


def test_spec_sections_round_trip_and_default_off() -> None:
    spec = load_experiment("missions/metres-obstacles.yaml")
    assert not spec.degraded and not spec.link.enabled and not spec.guard.enabled
    on = _metres(**{
        "link": "{latency_ms: 300, jitter_ms: 200, loss: 0.1}",
        "sensing": "{gps_noise_m: 1.0, gps_correlation_s: 5.0}",
        "guard": "{enabled: true, min_separation_m: 1.0, max_decel_m_s2: 3.0}",
    })
    assert on.link == LinkSpec(300.0, 200.0, 0.1, True)
    assert on.sensing == SensingSpec(1.0, 5.0)
    assert on.guard.enabled and on.guard.min_separation_m == 1.0 and on.guard.delay_s is None
    assert spec_from_dict(spec_to_dict(on)) == on
    assert spec_from_dict(spec_to_dict(spec)) == spec


@pytest.mark.parametrize(
    ("key", "value", "field", "reason"),
    [
        ("link.loss", "1.5", "link.loss", "must be at most 1"),
        ("link.latency_ms", "-5", "link.latency_ms", "must be at least 0"),
        ("link.latency_ms", "200000", "link.latency_ms", "must be at most 60000"),
        ("link.jitterms", "5", "link.jitterms", "unknown key (did you mean 'jitter_ms'?)"),
        ("sensing.gps_noise_m", "fuzzy", "sensing.gps_noise_m", "expected a number"),
        ("guard.enabled", "1", "guard.enabled", "expected true or false"),
        ("guard.min_separation_m", "0", "guard.min_separation_m", "must be greater than 0"),
        ("guard.from_frame", "-1", "guard.from_frame", "must be at least 0"),
        ("procedure.update", "sequential", "procedure.update", "need 'simultaneous' updates"),
    ],
)
def test_spec_errors_name_the_field(key: str, value: str, field: str, reason: str) -> None:
    data = spec_to_dict(load_experiment("missions/metres-obstacles.yaml"))
    apply_override(data, "link.latency_ms=100")
    apply_override(data, f"{key}={value}")
    with pytest.raises(MissionError) as info:
        spec_from_dict(data, "x.yaml")
    assert info.value.field == field
    assert reason in str(info.value) and "\n" not in str(info.value)


def test_results_files_from_before_the_new_fields_still_load() -> None:
    old = {"index": 3, "compactness": 1.5, "crashed": 0, "crashed_obstacle": 0, "crashed_drone": 0,
           "arrived": 10, "frames": 9, "capped": False}
    r = EpisodeResult.from_dict(old)
    assert r.min_separation == math.inf and r.guard_interventions == 0
    assert r.to_dict()["min_separation"] is None  # inf is not JSON
    assert EpisodeResult.from_dict(r.to_dict()) == r
    s = summarize([r, EpisodeResult(4, 2.0, 2, 0, 2, 8, 9, False, 1.25, 7)], exclude_capped=False)
    assert (s.crashed_drone_all, s.min_separation, s.min_separation_mean, s.guard_interventions) == (
        2, 1.25, 1.25, 7)
    # A whole results file of the old format: no new sections, summary or episode fields.
    from swarmctl.experiment.results import CellResult, ExperimentResult

    spec = load_experiment("missions/paper-free.yaml")
    eps = [r, EpisodeResult(4, 2.0, 2, 0, 2, 8, 9, False, 1.25, 7)]
    data = ExperimentResult(spec, [CellResult("adaptive", None, eps, s)]).to_dict()
    for section in ("link", "sensing", "guard"):
        del data["experiment"][section]
    for key in ("crashed_drone_all", "min_separation", "min_separation_mean", "guard_interventions"):
        del data["cells"][0]["summary"][key]
    for e in data["cells"][0]["episodes"]:
        del e["min_separation"], e["guard_interventions"]
    back = ExperimentResult.from_dict(json.loads(json.dumps(data)))
    assert back.spec == spec and not back.spec.degraded
    assert back.cells[0].summary.crashed_drone_all == 2  # recomputed from the episodes
    assert back.cells[0].episodes[1].min_separation == math.inf


# --------------------------------------------------------------------------- defaults unchanged

# EpisodeResult figures (index, compactness, crashed, crashed_obstacle, crashed_drone, arrived,
# frames, capped) computed with the code as it was before the link, sensing and guard options
# existed (commit ce8272c, `run_episodes(spec, scheme, range(k))` on the shipped files,
# floats printed with repr): with every new option off they must not change by one bit.
BEFORE: dict[tuple[str, str], list[tuple[float, int, int, int, int, int, bool]]] = {
    ("paper-obstacles", "adaptive"): [
        (87.68378171225213, 0, 0, 0, 10, 541, False),
        (84.94153706607808, 0, 0, 0, 10, 561, False),
    ],
    ("paper-obstacles", "conventional"): [
        (127.59137063466754, 0, 0, 0, 10, 699, False),
        (137.50612823733388, 0, 0, 0, 7, 900, True),
    ],
    ("metres-obstacles", "adaptive"): [
        (21.9977048988254, 0, 0, 0, 10, 1106, False),
        (20.87979281910662, 0, 0, 0, 10, 1129, False),
    ],
    ("metres-obstacles", "conventional"): [
        (26.01103814916214, 1, 1, 0, 9, 1201, False),
        (17.884027236150622, 2, 2, 0, 7, 3000, True),
    ],
}


def _figures(results: list[EpisodeResult]) -> list[tuple[float, int, int, int, int, int, bool]]:
    return [(r.compactness, r.crashed, r.crashed_obstacle, r.crashed_drone, r.arrived, r.frames, r.capped)
            for r in results]


@pytest.mark.parametrize(("name", "scheme"), sorted(BEFORE))
def test_defaults_reproduce_the_results_from_before(name: str, scheme: str) -> None:
    spec = load_experiment(f"missions/{name}.yaml")
    assert not spec.degraded
    results, _ = run_episodes(spec, scheme, range(2))  # type: ignore[arg-type]
    assert _figures(results) == BEFORE[(name, scheme)]
    assert all(r.guard_interventions == 0 and r.min_separation > 2.0 for r in results)


@pytest.mark.parametrize("name", ["paper-obstacles", "metres-obstacles"])
def test_zero_options_through_the_model_change_nothing(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The controller's-view code path with a perfect link and no noise flies the same episodes."""
    spec = load_experiment(f"missions/{name}.yaml")
    monkeypatch.setattr(ExperimentSpec, "degraded", property(lambda self: True))
    results, _ = run_episodes(spec, "adaptive", range(2))
    assert _figures(results) == BEFORE[(name, "adaptive")]


# --------------------------------------------------------------------------- episodes with a link

LINK = {"link.latency_ms": 300, "link.jitter_ms": 100, "link.loss": 0.1, "sensing.gps_noise_m": 0.5}


def _free(drones: int = 20, cap: int = 600, episodes: int = 8, **over: Any) -> ExperimentSpec:
    """The metres scenario in a free sky: 20 drones for 60 s, a second per episode or less."""
    return _metres(**{"world.obstacles.generator": "none", "swarm.drones": drones,
                      "procedure.frame_cap": cap, "episodes": episodes, **over})


def test_link_episodes_are_batch_and_executor_independent() -> None:
    from swarmctl.experiment.runner import Cell, run_experiment

    spec = _metres(**LINK, **{"episodes": 4, "procedure.frame_cap": 300})
    whole, _ = run_episodes(spec, "adaptive", range(4))
    parts = run_episodes(spec, "adaptive", [2])[0] + run_episodes(spec, "adaptive", [0, 3, 1])[0]
    assert sorted(parts, key=lambda r: r.index) == whole
    pool = run_experiment(spec, [Cell("adaptive")], workers=2, chunk_size=2)
    assert pool.cell("adaptive").episodes == whole
    # The link changes the flight, and only the flight: the starts are the same.
    plain, _ = run_episodes(_metres(**{"procedure.frame_cap": 300}), "adaptive", range(4))
    assert [r.compactness for r in plain] != [r.compactness for r in whole]


def test_latency_shrinks_the_separation() -> None:
    near = [run_episodes(_free(**{"link.latency_ms": lat}), "adaptive", range(8))[0] for lat in (0, 300)]
    closest = [min(r.min_separation for r in res) for res in near]
    assert closest[1] < closest[0] - 2.0


def test_cli_prints_and_writes_the_new_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "link.json"
    args = ["experiment", "missions/metres-obstacles.yaml", "--episodes", "2", "--workers", "1",
            "--scheme", "adaptive", "--json", str(out), "--set", "procedure.frame_cap=100"]
    for key, value in LINK.items():
        args += ["--set", f"{key}={value}"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "link 300 ms + U(0, 100) ms, loss 0.1 (both ways); position noise 0.5 m" in text
    assert "min sep" in text and "drone" in text
    data = json.loads(out.read_text())
    link = {"latency_ms": 300.0, "jitter_ms": 100.0, "loss": 0.1, "commands": True}
    assert data["experiment"]["link"] == link
    ep = data["cells"][0]["episodes"][0]
    assert ep["min_separation"] > 0 and ep["guard_interventions"] == 0
    summary = data["cells"][0]["summary"]
    assert summary["min_separation"] == min(e["min_separation"] for e in data["cells"][0]["episodes"])
    loaded = load_results(out)
    assert loaded.spec.link.latency_ms == 300.0 and loaded.spec.sensing.gps_noise_m == 0.5
    assert loaded.cell("adaptive").summary.min_separation == summary["min_separation"]
    rerun = tmp_path / "rerun.json"
    assert main(["experiment", "--rerun", str(out), "--scheme", "adaptive", "--json", str(rerun)]) == 0
    assert json.loads(rerun.read_text())["cells"][0]["episodes"] == data["cells"][0]["episodes"]


# --------------------------------------------------------------------------- the guard

# The metres obstacle scenario (missions/metres-obstacles.yaml: 10 drones, multicopter
# dynamics at 10 Hz, crash closer than 2 m) for 60 s, with a 300 ms link both ways.
SLOW_LINK = {"link.latency_ms": 300, "procedure.frame_cap": 600}


def test_guard_prevents_the_collisions_latency_causes() -> None:
    plain, _ = run_episodes(_metres(**SLOW_LINK), "adaptive", range(10))
    guarded, _ = run_episodes(_metres(**SLOW_LINK, **{"guard.enabled": "true"}), "adaptive", range(10))
    assert sum(r.crashed_drone for r in plain) >= 2  # 4 when written
    assert sum(r.crashed for r in guarded) == 0
    assert min(r.min_separation for r in guarded) > min(r.min_separation for r in plain)
    assert min(r.min_separation for r in guarded) >= 2.0
    assert all(r.guard_interventions > 0 for r in guarded)
    assert all(r.guard_interventions == 0 for r in plain)


def test_guard_engages_each_drone_once_clear(monkeypatch: pytest.MonkeyPatch) -> None:
    """Random starts closer than the guard's margin: those drones fly unguarded until clear
    (the guard would hold them together), the others are guarded from the first update."""
    import swarmctl.experiment.episodes as ep

    short = {**SLOW_LINK, "procedure.frame_cap": 60, "procedure.drone_collisions_from_frame": 0,
             "swarm.start_region": "[7.5, 7.5, 20, 15]"}  # 10 drones in 12.5 m x 7.5 m
    starts = episode_setup(_metres(**short), 0)[0]
    assert min_separation(starts[None], np.ones((1, 10), bool))[0] < 2.0
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    call = ep._GuardStep.__call__

    def spy(self: Any, live: Any, obs: Any, predicted: Any, command: Any, active: Any, *rest: Any) -> Any:
        out = call(self, live, obs, predicted, command, active, *rest)
        seen.append((self.engaged[live][0].copy(), active[0].copy()))
        return out

    monkeypatch.setattr(ep._GuardStep, "__call__", spy)
    res, _ = run_episodes(_metres(**short, **{"guard.enabled": "true"}), "adaptive", [0])
    first_engaged, first_active = seen[0]
    assert first_active.all() and 0 < first_engaged.sum() < 10  # some start too close
    last_engaged, last_active = seen[-1]
    assert np.all(last_engaged[last_active])  # nobody waits for good
    assert res[0].guard_interventions > 0
    monkeypatch.undo()
    late, _ = run_episodes(_metres(**short, **{"guard.enabled": "true", "guard.from_frame": 61}),
                           "adaptive", [0])
    plain, _ = run_episodes(_metres(**short), "adaptive", [0])
    assert late[0].guard_interventions == 0 and _figures(late) == _figures(plain)


@pytest.mark.parametrize("obstacles", ["false", "true"])
def test_guarded_runs_are_reproducible_on_any_executor(obstacles: str) -> None:
    """With the guard on, a fixed default chunking: the same episodes on 1 or 2 workers
    and on a rerun (the guard's round-off can depend on the batch, docs/experiments.md)."""
    from swarmctl.experiment.runner import GUARD_CHUNK, Cell, run_experiment

    spec = _metres(**LINK, **{"guard.enabled": "true", "guard.obstacles": obstacles, "episodes": 6,
                              "procedure.frame_cap": 200, "procedure.drone_collisions_from_frame": 10})
    one = run_experiment(spec, [Cell("adaptive")], workers=1).cell("adaptive").episodes
    two = run_experiment(spec, [Cell("adaptive")], workers=2).cell("adaptive").episodes
    assert one == two == run_episodes(spec, "adaptive", range(6))[0]  # 6 < GUARD_CHUNK: one batch
    assert GUARD_CHUNK >= 8
    assert all(r.guard_interventions > 0 for r in one)
