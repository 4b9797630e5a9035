"""`swarmctl experiment` end to end, and the results JSON round trip."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarmctl.cli import main
from swarmctl.commands.experiment import parse_sweep
from swarmctl.errors import UserError
from swarmctl.experiment.results import load_results
from swarmctl.trace import Trace

BLIND = [
    "flocking.perception_radius=0.02",
    "flocking.separation_range=0.02",
    "flocking.avoidance_range=0.02",
    "flocking.d_min=0.01",
]


def _blind_args() -> list[str]:
    out: list[str] = []
    for s in BLIND:
        out += ["--set", s]
    return out


def test_cli_runs_writes_json_and_traces(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.json"
    code = main(
        [
            "experiment",
            "missions/paper-free.yaml",
            "--episodes",
            "3",
            "--seed",
            "5",
            "--workers",
            "1",
            "--sweep",
            "4.0:4.4:0.4",
            "--json",
            str(out),
            "--trace-episode",
            "1",
            *_blind_args(),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "adaptive" in text and "conventional w=4.4" in text
    data = json.loads(out.read_text())
    assert data["seed"] == 5 and data["episodes"] == 3
    assert [(c["scheme"], c["weight"]) for c in data["cells"]] == [
        ("adaptive", None),
        ("conventional", None),
        ("conventional", 4.0),
        ("conventional", 4.4),
    ]
    assert data["experiment"]["flocking"]["perception_radius"] == 0.02
    trace = Trace.load(tmp_path / "out.adaptive.ep1.npz")
    assert trace.vehicles == 10

    # Round trip: the file loads back to the same spec and figures ...
    loaded = load_results(out)
    assert loaded.spec.seed == 5 and loaded.spec.flocking.perception_radius == 0.02
    again = tmp_path / "again.json"
    loaded.save(again)
    assert json.loads(again.read_text())["cells"] == data["cells"]
    # ... and --rerun regenerates the same episodes from it.
    rerun = tmp_path / "rerun.json"
    assert main(["experiment", "--rerun", str(out), "--scheme", "adaptive", "--json", str(rerun)]) == 0
    assert json.loads(rerun.read_text())["cells"][0] == data["cells"][0]


def test_cli_user_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such experiment file" in err[0]
    assert main(["experiment", "missions/paper-free.yaml", "--set", "procedure.update=often"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "procedure.update" in err[0]
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["experiment", "--rerun", str(bad)]) == 2
    assert "not a swarmctl experiment results file" in capsys.readouterr().err


def test_parse_sweep() -> None:
    assert parse_sweep("4.0:6.0:0.4") == [4.0, 4.4, 4.8, 5.2, 5.6, 6.0]
    assert parse_sweep("5:5:1") == [5.0]
    with pytest.raises(UserError, match="--sweep"):
        parse_sweep("6:4:0.4")
    with pytest.raises(UserError, match="--sweep"):
        parse_sweep("a:b")
