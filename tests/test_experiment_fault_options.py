"""The fault matrix scenario's options: spaced starts, wind rejection, the guard's noise and engagement."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from swarmctl.errors import MissionError, ParamsError
from swarmctl.experiment.episodes import run_episodes
from swarmctl.experiment.scenario import episode_rngs, episode_setup, spaced_starts
from swarmctl.experiment.spec import (
    ExperimentSpec,
    apply_override,
    load_experiment,
    spec_from_dict,
    spec_to_dict,
)
from swarmctl.sim.dynamics import KinematicState, make_dynamics
from swarmctl.sim.world import random_starts

SCENARIO = "missions/fault-matrix.yaml"


def _spec(over: dict[str, Any] | None = None, path: str = SCENARIO) -> ExperimentSpec:
    data = spec_to_dict(load_experiment(path))
    for key, value in (over or {}).items():
        apply_override(data, f"{key}={value}")
    return spec_from_dict(data, "x.yaml")


def _min_gap(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(d.min())


# ------------------------------------------------------------------ wind rejection


def test_steady_wind_is_rejected_like_the_sitl() -> None:
    """5 m/s of wind, 1 m/s commanded: the ground velocity tends to the command."""
    mc = make_dynamics("multicopter", time_constant_s=0.5, max_accel_m_s2=3.0, wind_rejection_s=1.0)
    s = KinematicState(np.zeros((2, 2)), np.zeros((2, 2)))
    cmd = np.array([[1.0, 0.0], [0.0, -1.0]])
    wind = np.array([5.0, 0.0])
    worst_early = 0.0
    for k in range(100):  # 10 s at 10 Hz
        s = mc.step(s, cmd, 0.1, wind_m_s=wind)
        if k < 20:
            worst_early = max(worst_early, float(np.abs(s.velocity - cmd).max()))
    assert worst_early > 1.0  # a step of wind first drifts the vehicle (a gust is not rejected)
    assert np.abs(s.velocity - cmd).max() < 0.01  # after 10 s: within 1 cm/s of the command
    assert s.wind_rejected is not None and s.wind_rejected[0] == pytest.approx([5.0, 0.0], abs=1e-3)
    # The integrator follows exp(-t/T): what is left after 3 s is exp(-3) of the wind.
    s3 = KinematicState(np.zeros((1, 2)), np.zeros((1, 2)))
    for _ in range(30):
        s3 = mc.step(s3, np.zeros((1, 2)), 0.1, wind_m_s=wind)
    assert s3.wind_rejected is not None
    assert 5.0 - s3.wind_rejected[0, 0] == pytest.approx(5.0 * math.exp(-3.0), rel=1e-9)


def test_without_wind_or_rejection_the_multicopter_is_bit_for_bit_unchanged() -> None:
    rng = np.random.default_rng(3)
    plain = make_dynamics("multicopter", time_constant_s=0.5, max_accel_m_s2=3.0)
    rejecting = make_dynamics("multicopter", time_constant_s=0.5, max_accel_m_s2=3.0, wind_rejection_s=1.0)
    zero = make_dynamics("multicopter", time_constant_s=0.5, max_accel_m_s2=3.0, wind_rejection_s=0.0)
    a = b = c = d = KinematicState(rng.normal(size=(4, 5, 2)), rng.normal(size=(4, 5, 2)))
    wind = np.array([2.0, -1.0])
    for _ in range(50):
        cmd = rng.normal(size=(4, 5, 2))
        a = plain.step(a, cmd, 0.1)  # no wind
        b = rejecting.step(b, cmd, 0.1)
        c = plain.step(c, cmd, 0.1, wind_m_s=wind)  # wind, rejection 0
        d = zero.step(d, cmd, 0.1, wind_m_s=wind)
    assert np.array_equal(a.position, b.position) and np.array_equal(a.velocity, b.velocity)
    assert b.wind_rejected is None
    assert np.array_equal(c.position, d.position) and np.array_equal(c.velocity, d.velocity)


def test_vehicles_that_do_not_move_keep_their_integrator() -> None:
    mc = make_dynamics("multicopter", wind_rejection_s=2.0)
    s = KinematicState(np.zeros((2, 2)), np.zeros((2, 2)))
    for _ in range(10):
        s = mc.step(s, np.zeros((2, 2)), 0.1, wind_m_s=np.array([1.0, 0.0]), moving=np.array([True, False]))
    assert s.wind_rejected is not None
    assert s.wind_rejected[0, 0] > 0.3 and s.wind_rejected[1].tolist() == [0.0, 0.0]
    assert s.take([1]).wind_rejected is not None and s.take([1]).position.shape == (1, 2)
    with pytest.raises(ParamsError, match="wind_rejection_s"):
        make_dynamics("multicopter", wind_rejection_s=-1.0)


def test_engine_with_wind_rejection_flies_as_without_wind_once_rejected() -> None:
    """The fault matrix's wind5 condition: the flock arrives against nothing (it is rejected)."""
    calm = _spec({"procedure.frame_cap": 1500, "episodes": 2})
    windy = _spec({"procedure.frame_cap": 1500, "episodes": 2, "dynamics.wind": "[5, 0]"})
    drifting = _spec({"procedure.frame_cap": 1500, "episodes": 2, "dynamics.wind": "[5, 0]",
                        "dynamics.wind_rejection_s": 0})  # fmt: skip
    r_calm, _ = run_episodes(calm, "adaptive", [0, 1])
    r_windy, _ = run_episodes(windy, "adaptive", [0, 1])
    r_drift, _ = run_episodes(drifting, "adaptive", [0, 1])
    assert sum(r.arrived for r in r_windy) >= sum(r.arrived for r in r_calm) - 2
    assert sum(r.arrived for r in r_windy) > sum(r.arrived for r in r_drift)


# ------------------------------------------------------------------ spaced starts


def test_spaced_starts_keep_their_distance_and_are_paired_per_episode() -> None:
    spec = _spec()
    assert spec.start_min_spacing == 4.0
    x0, y0, x1, y1 = spec.start_region
    for k in range(30):
        starts, _ = episode_setup(spec, k)
        assert starts.shape == (10, 2) and _min_gap(starts) >= 4.0
        assert np.all((starts >= (x0, y0)) & (starts <= (x1, y1)))
        again, _ = episode_setup(spec, k)
        assert np.array_equal(starts, again)  # one episode, one layout: both schemes fly it
    assert not np.array_equal(episode_setup(spec, 0)[0], episode_setup(spec, 1)[0])


def test_no_spacing_gives_the_uniform_starts_bit_for_bit() -> None:
    spec = _spec({"swarm.start_min_spacing_m": 0})
    rng, _ = episode_rngs(spec.seed, 5)
    assert np.array_equal(episode_setup(spec, 5)[0], random_starts(rng, 10, spec.start_region))
    metres = load_experiment("missions/metres-obstacles.yaml")
    assert metres.start_min_spacing == 0.0


def test_a_spacing_no_layout_can_meet_is_a_one_line_error() -> None:
    with pytest.raises(MissionError) as info:
        _spec({"swarm.start_min_spacing_m": 30})
    assert info.value.field == "swarm.start_min_spacing_m" and "\n" not in str(info.value)
    assert "cannot start 30 apart" in str(info.value)
    with pytest.raises(MissionError, match="must be at least 0") as neg:
        _spec({"swarm.start_min_spacing_m": -1})
    assert neg.value.field == "swarm.start_min_spacing_m"
    # Possible in principle, too tight for random draws: named at run time, with the episode.
    rng = np.random.default_rng(0)
    with pytest.raises(MissionError, match="episode 7: found no place for drone") as late:
        spaced_starts(rng, 4, (0.0, 0.0, 1.0, 1.0), 1.0, episode=7)
    assert late.value.field == "swarm.start_min_spacing_m"


# ------------------------------------------------------------------ spec fields


def test_new_fields_round_trip_and_default_off() -> None:
    spec = load_experiment(SCENARIO)
    assert spec.dynamics.wind_rejection_s == 1.0
    assert spec.guard.noise_sigmas == 5.0 and spec.guard.engage == "at_start"
    assert spec.procedure.drone_collisions_from_frame == 0
    assert spec_from_dict(spec_to_dict(spec)) == spec
    plain = load_experiment("missions/metres-obstacles.yaml")
    assert plain.dynamics.wind_rejection_s == 0.0
    assert plain.guard.noise_sigmas == 3.0 and plain.guard.engage == "when_clear"
    old = spec_to_dict(plain)  # a results file from before the fields: they default
    del old["dynamics"]["wind_rejection_s"], old["guard"]["noise_sigmas"], old["guard"]["engage"]
    del old["swarm"]["start_min_spacing_m"]
    assert spec_from_dict(old) == plain


@pytest.mark.parametrize(
    ("key", "value", "field", "reason"),
    [
        ("dynamics.wind_rejection_s", "-0.5", "dynamics.wind_rejection_s", "must be at least 0"),
        ("dynamics.backend", "ideal", "dynamics.wind_rejection_s", "only the multicopter backend"),
        ("guard.noise_sigmas", "-1", "guard.noise_sigmas", "must be at least 0"),
        ("guard.engage", "sometimes", "guard.engage", "expected one of"),
        ("swarm.start_min_spacing_m", "fast", "swarm.start_min_spacing_m", "expected a number"),
    ],
)
def test_bad_values_name_the_field(key: str, value: str, field: str, reason: str) -> None:
    with pytest.raises(MissionError) as info:
        _spec({key: value})
    assert info.value.field == field
    assert reason in str(info.value) and "\n" not in str(info.value)


# ------------------------------------------------------------------ the guard


def test_every_drone_is_guarded_from_the_first_update_and_noise_is_counted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import swarmctl.experiment.episodes as ep

    spec = _spec({"guard.enabled": "true", "sensing.gps_noise_m": 2.0, "procedure.frame_cap": 30,
                    "episodes": 1})  # fmt: skip
    seen: list[tuple[np.ndarray, float]] = []
    call = ep._GuardStep.__call__

    def spy(self: Any, live: Any, *args: Any) -> Any:
        out = call(self, live, *args)
        seen.append((self.engaged[live][0].copy(), self.sigma))
        return out

    monkeypatch.setattr(ep._GuardStep, "__call__", spy)
    res, _ = run_episodes(spec, "adaptive", [0])
    assert seen[0][0].all()  # 4 m apart, inside the 22 m noise margin, guarded all the same
    assert seen[0][1] == pytest.approx(5.0 * 2.0)
    assert res[0].crashed == 0 and res[0].guard_interventions > 0
    seen.clear()
    run_episodes(_spec({"guard.enabled": "true", "sensing.gps_noise_m": 2.0, "procedure.frame_cap": 3,
                          "guard.engage": "when_clear"}), "adaptive", [0])  # fmt: skip
    assert not seen[0][0].all()  # the old rule: inside the margin, unguarded until clear
