"""The ``sitl`` section: what ``swarmctl fly --sitl`` needs to start the bundled SITL
(start positions and layouts, per-vehicle EKF origin offsets, faults, pass-through
options). swarmctl never imports sitl_sim, so its fault kinds are repeated here, and
the options and fault settings are checked with the tables the SITL reads its config
with (:mod:`swarmctl.sitl_settings`), so ``swarmctl check`` refuses what the SITL would.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from swarmctl.mission._positions import obstacles_field, pair, unknown_vehicle, vector3
from swarmctl.mission.schema import SitlFault, SitlSpec, SitlVehicle, VehicleSpec
from swarmctl.obstacles import Shape
from swarmctl.schema import Section
from swarmctl.sitl_settings import FAULT_SETTINGS, OPTION_SETTINGS, check_options

__all__ = ["SITL_FAULT_KINDS", "SITL_FAULT_OPTIONS", "SITL_OPTIONS", "parse_sitl"]

# The SITL's fault kinds and their numeric options (sitl_sim/config.py, docs/sitl.md),
# repeated here because swarmctl never imports sitl_sim and `check` should catch typos.
SITL_FAULT_KINDS: tuple[str, ...] = ("link", "gps_noise", "link_silent", "motor_failure")
SITL_FAULT_OPTIONS: tuple[str, ...] = ("loss_fraction", "latency_ms", "jitter_ms", "std_m")
# Settings `options` may pass to the SITL as-is; anything else is a typo.
SITL_OPTIONS: tuple[str, ...] = (*OPTION_SETTINGS, "failsafe", "ports")


def parse_sitl(
    sec: Section | None,
    vehicles: Sequence[VehicleSpec],
    mission_obstacles: tuple[Shape, ...],
    src: str | None,
) -> SitlSpec | None:
    if sec is None:
        return None
    ids = [v.id for v in vehicles]
    speedup = sec.number("speedup", 1.0, minimum=0.0, exclusive_minimum=True, maximum=1000.0)
    wind = (
        vector3(sec, "wind_ned_m_s", limit=30.0) if sec.has("wind_ned_m_s") else (0.0, 0.0, 0.0)
    )
    seed = sec.integer("seed", 0, minimum=0, maximum=2**31 - 1)
    obstacles = (
        obstacles_field(sec.raw("obstacles"), sec.field("obstacles"), src)
        if sec.has("obstacles")
        else mission_obstacles
    )
    starts, offsets = _sitl_vehicles(sec, ids)
    faults = tuple(
        _sitl_fault(Section(entry, f"{sec.field('faults')}[{i}]", src), ids)
        for i, entry in enumerate(sec.sequence("faults", []))
    )
    opts = sec.section("options")
    options: tuple[tuple[str, Any], ...] = ()
    if opts is not None:
        check_options(opts)  # each key within the SITL's own bounds, as it will read them
        options = tuple(opts.data.items())
    sec.finish()
    return SitlSpec(
        vehicles=tuple(
            SitlVehicle(vid, starts[vid], offsets.get(vid, (0.0, 0.0, 0.0))) for vid in ids
        ),
        speedup=speedup,
        wind_ned_m_s=wind,
        obstacles=obstacles,
        faults=faults,
        seed=seed,
        options=options,
    )


def _sitl_vehicles(
    sec: Section, ids: Sequence[str]
) -> tuple[dict[str, tuple[float, float]], dict[str, tuple[float, float, float]]]:
    """Start positions (explicit, else a layout about center_ne_m) and EKF origin offsets."""
    src = sec.source
    layout = sec.section("layout")
    spacing_m, center, kind = 4.0, (0.0, 0.0), "grid"
    if layout is not None:
        kind = layout.choice("type", ("grid", "line", "circle"), "grid")
        spacing_m = layout.number("spacing_m", spacing_m, minimum=0.5, maximum=1000.0)
        if layout.has("center_ne_m"):
            center = pair(layout.raw("center_ne_m"), layout.field("center_ne_m"), src)
        layout.finish()
    starts: dict[str, tuple[float, float]] = {}
    offsets: dict[str, tuple[float, float, float]] = {}
    per_vehicle = sec.section("vehicles")
    if per_vehicle is not None:
        for vid in per_vehicle.data:
            if vid not in ids:
                unknown_vehicle(per_vehicle.field(vid), vid, ids, src)
            one = per_vehicle.section(vid, required=True)
            assert one is not None
            if one.has("start_ne_m"):
                starts[vid] = pair(one.raw("start_ne_m"), one.field("start_ne_m"), src)
            if one.has("origin_offset_ned_m"):
                offsets[vid] = vector3(one, "origin_offset_ned_m", limit=100_000.0)
            one.finish()
        per_vehicle.finish()
    unplaced = [vid for vid in ids if vid not in starts]
    for vid, ne in zip(unplaced, _layout(kind, len(unplaced), spacing_m, center), strict=True):
        starts[vid] = ne
    return starts, offsets


def _layout(kind: str, count: int, spacing_m: float,
            center: tuple[float, float]) -> list[tuple[float, float]]:
    """``count`` ground positions ``spacing_m`` apart, centred on ``center``."""
    if count == 0:
        return []
    if kind == "circle":
        radius = spacing_m / (2.0 * math.sin(math.pi / count)) if count > 1 else 0.0
        return [(center[0] + radius * math.cos(2 * math.pi * k / count),
                 center[1] + radius * math.sin(2 * math.pi * k / count)) for k in range(count)]
    cols = max(1, math.ceil(math.sqrt(count))) if kind == "grid" else count
    rows = math.ceil(count / cols)
    return [(center[0] + (k // cols - (rows - 1) / 2) * spacing_m,
             center[1] + (k % cols - (cols - 1) / 2) * spacing_m) for k in range(count)]


def _sitl_fault(fsec: Section, ids: Sequence[str]) -> SitlFault:
    vid = fsec.string("vehicle")
    if vid not in ids:
        unknown_vehicle(fsec.field("vehicle"), vid, ids, fsec.source)
    kind = fsec.choice("type", SITL_FAULT_KINDS)
    at_s = FAULT_SETTINGS["at_s"].read(fsec, "at_s", 0.0)
    options = tuple(
        (name, FAULT_SETTINGS[name].read(fsec, name, None))
        for name in SITL_FAULT_OPTIONS if fsec.has(name)
    )
    fsec.finish()
    return SitlFault(vid, kind, at_s, options)
