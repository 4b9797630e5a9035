"""Figures: every plot writes a real PNG from real results and traces; bad input is a user error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmctl import plots
from swarmctl.cli import main
from swarmctl.experiment.runner import Cell, run_experiment
from swarmctl.experiment.spec import spec_from_dict
from swarmctl.trace import RULES, Trace

PNG = b"\x89PNG\r\n\x1a\n"


def _small_result():
    spec = spec_from_dict(
        {
            "name": "tiny",
            "world": {"obstacles": {"generator": "paper"}},
            "swarm": {"drones": 4},
            "procedure": {"frame_cap": 60},
            "episodes": 2,
        }
    )
    cells = [Cell("adaptive"), Cell("conventional"), Cell("conventional", 4.0), Cell("conventional", 4.4)]
    return run_experiment(spec, cells, workers=1, trace_episode=1)


def _is_png(p: Path) -> bool:
    return p.read_bytes()[:8] == PNG and p.stat().st_size > 5000


def test_all_figures_are_pngs(tmp_path: Path) -> None:
    result = _small_result()
    trace = result.traces["adaptive"]
    assert _is_png(plots.plot_compactness(result, tmp_path / "c.png"))
    assert _is_png(plots.plot_sweep(result, tmp_path / "s.png"))
    assert _is_png(plots.plot_rule_magnitudes(trace, tmp_path / "r.png", drone=3))
    assert _is_png(plots.plot_trajectories(trace, tmp_path / "t.png"))
    with pytest.raises(ValueError, match="drone 9"):
        plots.plot_rule_magnitudes(trace, tmp_path / "x.png", drone=9)


def test_sweep_figure_needs_a_sweep(tmp_path: Path) -> None:
    result = _small_result()
    result.cells = [c for c in result.cells if c.weight is None]
    with pytest.raises(ValueError, match="no sweep"):
        plots.plot_sweep(result, tmp_path / "s.png")


def test_plot_command_reads_json_and_flight_traces(tmp_path: Path) -> None:
    result = _small_result()
    result.save(tmp_path / "r.json")
    # A flight-recorder style trace: metres, 3-D NED, seconds.
    t = 30
    flight = Trace(
        time_s=np.arange(t, dtype=np.float64) * 0.1,
        position=np.cumsum(np.ones((t, 3, 3)), axis=0),
        velocity=np.ones((t, 3, 3)),
        active=np.ones((t, 3), dtype=bool),
        weights={r: np.ones((t, 3)) for r in RULES},
        vectors={r: np.ones((t, 3, 3)) for r in RULES},
        target=np.full((t, 3), np.nan),
        units="m",
    )
    flight.save(tmp_path / "flight.npz")
    out = tmp_path / "figs"
    assert main(["plot", str(tmp_path / "r.json"), str(tmp_path / "flight.npz"), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "flight-rules-d0.png",
        "flight-trajectories.png",
        "r-compactness.png",
        "r-sweep.png",
    ]
    assert all(_is_png(out / n) for n in names)


def test_plot_command_user_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x.txt").write_text("hello")
    assert main(["plot", str(tmp_path / "x.txt")]) == 2
    assert "expected a results .json or a trace .npz" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("[1, 2")
    assert main(["plot", str(tmp_path / "bad.json")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "none.npz")]) == 2
    assert "no such trace file" in capsys.readouterr().err
