"""Experiment results and their JSON file: every episode's figures, summaries, exact spec.

This module owns the results file format (``format: swarmctl-experiment``,
``version: 1``), written by ``swarmctl experiment --json`` and read by ``swarmctl
plot``. The file embeds the complete experiment spec (every default filled in,
seed included), so ``swarmctl experiment --rerun results.json`` reproduces it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from swarmctl import __version__
from swarmctl.errors import UserError
from swarmctl.experiment.metrics import EpisodeResult, Summary
from swarmctl.experiment.spec import ExperimentSpec, spec_from_dict, spec_to_dict
from swarmctl.files import RESULTS_LIMIT, parse_json, read_text_bounded
from swarmctl.flocking import Scheme
from swarmctl.schema import clip, show
from swarmctl.trace import Trace

__all__ = ["FORMAT", "CellResult", "ExperimentResult", "load_results"]

FORMAT = "swarmctl-experiment"
VERSION = 1


@dataclass
class CellResult:
    """Every episode of one scheme (and sweep weight) and their summary."""

    scheme: Scheme
    weight: float | None
    episodes: list[EpisodeResult]
    summary: Summary

    @property
    def label(self) -> str:
        return self.scheme if self.weight is None else f"{self.scheme} w={self.weight:g}"


@dataclass
class ExperimentResult:
    """A whole run: the spec it came from, one CellResult per cell, optional traces."""

    spec: ExperimentSpec
    cells: list[CellResult]
    traces: dict[str, Trace] = field(default_factory=dict)
    command: str = ""
    elapsed_s: float = math.nan

    def cell(self, scheme: str, weight: float | None = None) -> CellResult:
        for c in self.cells:
            if c.scheme == scheme and c.weight == weight:
                return c
        raise KeyError(f"no cell {scheme!r} weight {weight!r}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "swarmctl_version": __version__,
            "command": self.command,
            "elapsed_s": None if math.isnan(self.elapsed_s) else self.elapsed_s,
            "seed": self.spec.seed,
            "episodes": self.spec.episodes,
            "experiment": spec_to_dict(self.spec),
            "cells": [
                {
                    "scheme": c.scheme,
                    "weight": c.weight,
                    "summary": _clean(c.summary.to_dict()),
                    "episodes": [e.to_dict() for e in c.episodes],
                }
                for c in self.cells
            ],
            "traces": sorted(self.traces),
        }

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        try:
            p.write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")
        except OSError as err:
            raise UserError(f"{p}: cannot write results: {err.strerror}") from None
        return p

    @classmethod
    def from_dict(cls, data: Any, source: str = "results") -> ExperimentResult:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise UserError(f"{source}: not a swarmctl experiment results file")
        if data.get("version") != VERSION:
            raise UserError(f"{source}: results version {show(data.get('version'))}, expected {VERSION}")
        try:
            spec = spec_from_dict(data["experiment"], source)
            cells = [_cell_from_dict(c) for c in data["cells"]]
        except (KeyError, TypeError, ValueError) as err:
            raise UserError(f"{source}: malformed results file ({clip(repr(err))})") from None
        elapsed = data.get("elapsed_s")
        return cls(
            spec=spec,
            cells=cells,
            command=str(data.get("command", "")),
            elapsed_s=math.nan if elapsed is None else float(elapsed),
        )


def _cell_from_dict(c: dict[str, Any]) -> CellResult:
    episodes = [EpisodeResult.from_dict(e) for e in c["episodes"]]
    summary = Summary.from_dict(_unclean(c["summary"]))
    if "crashed_drone_all" not in c["summary"]:  # a file from before the field existed
        summary = replace(summary, crashed_drone_all=sum(e.crashed_drone for e in episodes))
    return CellResult(
        scheme=c["scheme"],
        weight=None if c["weight"] is None else float(c["weight"]),
        episodes=episodes,
        summary=summary,
    )


def _clean(d: dict[str, Any]) -> dict[str, Any]:
    """NaN is not JSON: write null."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, float) and math.isnan(v):
            out[k] = None
        elif isinstance(v, list):
            out[k] = [None if isinstance(x, float) and math.isnan(x) else x for x in v]
        else:
            out[k] = v
    return out


def _unclean(d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if v is None:
            out[k] = math.nan
        elif isinstance(v, list):
            out[k] = [math.nan if x is None else x for x in v]
        else:
            out[k] = v
    return out


def load_results(path: str | Path) -> ExperimentResult:
    """Read a results JSON file; UserError (one line) if it is missing or malformed."""
    p = Path(path)
    # a regular file of at most 256 MiB, strict UTF-8, nested at most 64 deep (swarmctl.files)
    text = read_text_bounded(p, limit_bytes=RESULTS_LIMIT, what="results file")
    return ExperimentResult.from_dict(parse_json(text, str(p)), str(p))
