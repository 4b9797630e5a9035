"""Experiment files: the YAML schema of a fast-time scenario, validated into an ExperimentSpec.

This module owns what an experiment file may say (documented in docs/experiments.md)
and turns it into plain, picklable dataclasses that worker processes receive.
``spec_to_dict`` gives back a complete dict (every default filled in) that
``spec_from_dict`` reads to an equal spec, so a results file can regenerate its run.
Every validation failure is a MissionError naming the field, e.g.
``procedure.frame_cap.adaptive: must be at least 1, got 0``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from swarmctl.errors import MissionError, ParamsError, UserError
from swarmctl.experiment.metrics import CompactnessConvention
from swarmctl.files import YAML_LIMIT, parse_yaml, read_yaml_bounded
from swarmctl.flocking import FixedWeights, FlockParams, get_law
from swarmctl.obstacles import parse_obstacles
from swarmctl.schema import (
    MAX_ACCEL_M_S2,
    MAX_DISTANCE_M,
    MAX_FRAMES,
    MAX_LATENCY_MS,
    MAX_SPEED_M_S,
    MAX_TIME_S,
    Section,
    check_number,
    check_sequence,
    show,
)

__all__ = [
    "MAX_DELAY_UPDATES",
    "DynamicsSpec",
    "ExperimentSpec",
    "GuardSpec",
    "LayoutSpec",
    "LinkSpec",
    "ProcedureSpec",
    "SensingSpec",
    "apply_override",
    "load_experiment",
    "place_shape",
    "read_experiment_data",
    "spec_from_dict",
    "spec_to_dict",
]

Generator = Literal["none", "paper", "random", "fixed"]
UpdateMode = Literal["simultaneous", "sequential"]
UpdateOrder = Literal["authors", "command_first", "move_first"]
CappedPolicy = Literal["exclude", "include"]
GuardEngage = Literal["when_clear", "at_start"]

_PARAM_KEYS = tuple(
    f.name for f in dataclasses.fields(FlockParams) if f.name != "fixed_weights"
)

_NULLABLE = frozenset({"min_speed", "min_speed_reset", "separation_factor", "avoidance_factor"})

# Upper bounds of the file's numbers (docs/mission-format.md, "Files and limits"). Lengths
# are in the file's units (paper units or metres), speeds in units per second.
MAX_LENGTH = MAX_DISTANCE_M       # world size, coordinates, ranges, radii, spacings
MAX_DRONES = 10_000               # per episode (fast-time scaling studies go past a real swarm)
MAX_GAIN = 1000.0                 # weights, transformation factors, ideal_neighbours
MAX_STEP_S = 60.0                 # dt, time constants, the guard's delay
_PARAM_MAX = {
    "perception_radius": MAX_LENGTH,
    "separation_range": MAX_LENGTH,
    "avoidance_range": MAX_LENGTH,
    "d_min": MAX_LENGTH,
    "ideal_neighbours": MAX_GAIN,
    "max_speed": MAX_SPEED_M_S,
    "min_speed": MAX_SPEED_M_S,
    "min_speed_reset": MAX_SPEED_M_S,
    "separation_factor": MAX_GAIN,
    "avoidance_factor": MAX_GAIN,
}


@dataclass(frozen=True)
class LayoutSpec:
    """How each episode's obstacles are made.

    ``paper``: the paper's generator (8 diamonds + walls; ``count`` and ``walls``
    adjustable). ``random``: ``count`` copies of ``shape`` (a dict without its
    position) placed uniformly in ``region``. ``fixed``: the same ``shapes`` every
    episode. ``none``: an empty sky.
    """

    generator: Generator = "none"
    count: int = 8
    walls: bool = True
    region: tuple[float, float, float, float] = (200.0, 200.0, 950.0, 450.0)
    shape: dict[str, Any] = field(default_factory=lambda: {"type": "circle", "radius": 15.0})
    shapes: tuple[dict[str, Any], ...] = ()
    spacing: float = 5.0
    collide_with: Literal["shapes", "points"] = "shapes"
    scale: float = 1.0  # paper generator: world length per paper unit (e.g. 0.25 m)
    # 3-D worlds (world.dimensions: 3): every shape is a vertical column from the ground
    # to ``height`` (None = to the ceiling); its avoidance points are its outline points
    # repeated in layers every ``vertical_spacing`` (None = spacing x scale) up to its top.
    height: float | None = None
    vertical_spacing: float | None = None

    @property
    def layer_spacing(self) -> float:
        """The vertical spacing of the avoidance points' layers in a 3-D world."""
        if self.vertical_spacing is not None:
            return self.vertical_spacing
        return self.spacing * self.scale if self.generator == "paper" else self.spacing


@dataclass(frozen=True)
class DynamicsSpec:
    """Which backend moves the drones, its options, and the time per update."""

    backend: Literal["ideal", "multicopter"] = "ideal"
    dt: float = 1.0
    time_constant_s: float = 0.5
    max_accel_m_s2: float = 5.0
    wind: tuple[float, float] = (0.0, 0.0)
    wind_rejection_s: float = 0.0  # multicopter: the velocity loop takes a steady wind out (0 = never)


@dataclass(frozen=True)
class ProcedureSpec:
    """How an episode is run and scored (reproduction.md's procedure, made explicit)."""

    updates_per_frame: int = 1
    update: UpdateMode = "simultaneous"
    order: UpdateOrder = "command_first"
    collision_distance: float = 8.0
    drone_collisions_from_frame: int = 0
    frame_cap_adaptive: int = 2000
    frame_cap_conventional: int = 2000
    capped_episodes: CappedPolicy = "include"
    near_miss_distance: float | None = None  # None = 2 x collision_distance (docs/experiments.md, "Metrics")
    compactness: CompactnessConvention = "authors"  # authors: a frame with one drone left scores 0

    def frame_cap(self, scheme: str) -> int:
        return self.frame_cap_adaptive if scheme == "adaptive" else self.frame_cap_conventional

    @property
    def near_miss(self) -> float:
        """The near-miss distance in use."""
        return 2.0 * self.collision_distance if self.near_miss_distance is None else self.near_miss_distance


MAX_DELAY_UPDATES = 1000  # bound on (latency + jitter) / dt: the link model's ring buffer length


@dataclass(frozen=True)
class LinkSpec:
    """The radio link between the drones and the one ground controller (off by default).

    Every sample a drone sends (its state, once per update) arrives ``latency_ms`` +
    U(0, ``jitter_ms``) later, or never with probability ``loss``; the controller keeps
    the newest sample it has. With ``commands`` the velocity commands cross the same
    link back (independent draws): a lost command leaves the previous one in force.
    """

    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    commands: bool = True

    @property
    def enabled(self) -> bool:
        return self.latency_ms > 0.0 or self.jitter_ms > 0.0 or self.loss > 0.0


@dataclass(frozen=True)
class SensingSpec:
    """Position error of each drone's own estimate (GNSS/EKF): first-order Gauss-Markov.

    Stationary standard deviation ``gps_noise_m`` per axis, correlation time
    ``gps_correlation_s`` (0 = white noise). Off while ``gps_noise_m`` is 0.
    """

    gps_noise_m: float = 0.0
    gps_correlation_s: float = 5.0

    @property
    def enabled(self) -> bool:
        return self.gps_noise_m > 0.0


@dataclass(frozen=True)
class GuardSpec:
    """The separation guard (``swarmctl.guard``) between the law and the link (off by default).

    ``min_separation_m`` None = ``procedure.collision_distance``; ``delay_s`` None = from
    the link and the dynamics: latency + jitter (when commands cross the link) + one
    update + the multicopter's velocity time constant. ``obstacles``: the guard also
    keeps its distance from every obstacle point (without, its corrections can push
    drones into obstacles the law was avoiding). ``from_frame``: the frame the guard
    starts at; each drone is guarded from when its state is first safe for the guard
    (its stopping distance fits in its half of every gap; the guard holds any pair
    inside its margin, so random starts that close would freeze).
    """

    enabled: bool = False
    min_separation_m: float | None = None
    max_decel_m_s2: float = 3.0
    delay_s: float | None = None
    hysteresis_m: float = 0.5
    obstacles: bool = True
    from_frame: int = 0
    noise_sigmas: float = 3.0  # the position noise the guard plans for, in sigmas of gps_noise_m
    engage: GuardEngage = "when_clear"  # at_start: every drone guarded from the guard's first update


@dataclass(frozen=True)
class ExperimentSpec:
    """A complete fast-time scenario."""

    name: str
    description: str = ""
    units: Literal["unit", "m"] = "unit"
    world_size: tuple[float, float] = (1200.0, 700.0)
    edges: Literal["wrap", "walls", "open"] = "wrap"
    target: tuple[float, ...] = (1150.0, 650.0)  # (x, y), or (x, y, z) in 3-D
    arrival_radius: float = 50.0
    layout: LayoutSpec = field(default_factory=LayoutSpec)
    drones: int = 10
    start_region: tuple[float, float, float, float] = (30.0, 30.0, 200.0, 116.7)
    start_min_spacing: float = 0.0  # least distance between two starts (0 = uniform starts)
    # 3-D (world.dimensions: 3): the world's ceiling (world.size[2]; z from 0 to it) and the
    # starts' altitude range (swarm.start_altitude). Unused in 2-D.
    dimensions: Literal[2, 3] = 2
    ceiling: float = 0.0
    start_altitude: tuple[float, float] = (0.0, 0.0)
    flocking_preset: Literal["paper", "authors_code"] = "paper"
    flocking: FlockParams = field(default_factory=FlockParams.paper)
    # flocking.law (swarmctl.flocking.laws): a registered name or module:function; None = the cell's scheme
    flocking_law: str | None = None
    dynamics: DynamicsSpec = field(default_factory=DynamicsSpec)
    procedure: ProcedureSpec = field(default_factory=ProcedureSpec)
    link: LinkSpec = field(default_factory=LinkSpec)
    sensing: SensingSpec = field(default_factory=SensingSpec)
    guard: GuardSpec = field(default_factory=GuardSpec)
    episodes: int = 200
    seed: int = 0

    @property
    def degraded(self) -> bool:
        """True when the link, the sensing or the guard is on (the law no longer sees the truth)."""
        return self.link.enabled or self.sensing.enabled or self.guard.enabled

    def with_conventional_weight(self, weight: float) -> ExperimentSpec:
        """The conventional separation = avoidance weight set to ``weight`` (the Fig. 2 sweep)."""
        fw = replace(self.flocking.fixed_weights, separation=weight, avoidance=weight)
        return replace(self, flocking=replace(self.flocking, fixed_weights=fw))


# ------------------------------------------------------------------ reading


def _box(sec: Section, key: str, default: tuple[float, float, float, float]) -> tuple[
    float, float, float, float
]:
    if not sec.has(key):
        return default
    seq = check_sequence(sec.raw(key), sec.field(key), sec.source)
    if len(seq) != 4:
        sec.fail(key, f"expected [min_x, min_y, max_x, max_y], got {len(seq)} numbers")
    vals = [
        check_number(v, f"{sec.field(key)}[{i}]", sec.source, minimum=-MAX_LENGTH, maximum=MAX_LENGTH)
        for i, v in enumerate(seq)
    ]
    if not (vals[2] > vals[0] and vals[3] > vals[1]):
        sec.fail(key, "max must exceed min on both axes")
    return vals[0], vals[1], vals[2], vals[3]


def _pair(
    sec: Section, key: str, default: tuple[float, float], positive: bool = False, limit: float = MAX_LENGTH
) -> tuple[float, float]:
    if not sec.has(key):
        return default
    seq = check_sequence(sec.raw(key), sec.field(key), sec.source)
    if len(seq) != 2:
        sec.fail(key, f"expected [x, y], got {len(seq)} numbers")
    vals = [
        check_number(
            v,
            f"{sec.field(key)}[{i}]",
            sec.source,
            minimum=0.0 if positive else -limit,
            maximum=limit,
            exclusive_minimum=positive,
        )
        for i, v in enumerate(seq)
    ]
    return vals[0], vals[1]


def _world_3d(sec: Section) -> tuple[tuple[float, float], float, tuple[float, float, float]]:
    """``world.size`` [width, depth, ceiling] and ``world.target`` [x, y, z] of a 3-D world."""
    if not sec.has("size"):
        sec.fail("size", "a 3-D world needs its size with a ceiling: [width, height, ceiling]")
    if not sec.has("target"):
        sec.fail("target", "a 3-D world needs a target with an altitude: [x, y, z]")
    vals = []
    for key, what in (("size", "[width, height, ceiling]"), ("target", "[x, y, z]")):
        seq = check_sequence(sec.raw(key), sec.field(key), sec.source)
        if len(seq) != 3:
            sec.fail(key, f"a 3-D world expects {what}, got {len(seq)} numbers")
        vals.append([
            check_number(v, f"{sec.field(key)}[{i}]", sec.source,
                         minimum=0.0 if key == "size" else -MAX_LENGTH, maximum=MAX_LENGTH,
                         exclusive_minimum=key == "size")
            for i, v in enumerate(seq)
        ])
    (w, h, ceiling), (x, y, z) = vals
    if not 0.0 <= z <= ceiling:
        sec.fail("target", f"the target's altitude {z:g} is not between the ground and the ceiling "
                           f"{ceiling:g}")
    return (w, h), ceiling, (x, y, z)


def _altitude(sec: Section, key: str, default: tuple[float, float], ceiling: float) -> tuple[float, float]:
    """[min_z, max_z] within [0, ceiling] (equal ends: every start at one altitude)."""
    if not sec.has(key):
        return default
    seq = check_sequence(sec.raw(key), sec.field(key), sec.source)
    if len(seq) != 2:
        sec.fail(key, f"expected [min_z, max_z], got {len(seq)} numbers")
    lo, hi = (
        check_number(v, f"{sec.field(key)}[{i}]", sec.source, minimum=0.0, maximum=ceiling)
        for i, v in enumerate(seq)
    )
    if hi < lo:
        sec.fail(key, "max_z must not be below min_z")
    return lo, hi


def _layout(sec: Section | None, dims: int = 2) -> LayoutSpec:
    d = LayoutSpec()
    if sec is None:
        return d
    height = vertical = None
    if dims == 3:
        height = sec.optional_number("height", minimum=0.0, exclusive_minimum=True, maximum=MAX_LENGTH)
        vertical = sec.optional_number(
            "vertical_spacing", minimum=0.0, exclusive_minimum=True, maximum=MAX_LENGTH
        )
    else:
        for key in ("height", "vertical_spacing"):
            if sec.has(key):
                sec.fail(key, "only a 3-D world (world.dimensions: 3) has column heights")
    gen = sec.choice("generator", ("none", "paper", "random", "fixed"), d.generator)
    count = sec.integer("count", d.count, minimum=0, maximum=100_000)
    walls = sec.boolean("walls", d.walls)
    region = _box(sec, "region", d.region)
    spacing = sec.number("spacing", d.spacing, minimum=0.0, exclusive_minimum=True, maximum=MAX_LENGTH)
    scale = sec.number("scale", d.scale, minimum=0.0, exclusive_minimum=True, maximum=100.0)
    collide = sec.choice("collide_with", ("shapes", "points"), "points" if gen == "paper" else "shapes")
    shape: dict[str, Any] = dict(d.shape)
    if sec.has("shape"):
        raw = sec.raw("shape")
        if not isinstance(raw, Mapping):
            sec.fail("shape", "expected a mapping such as {type: circle, radius: 15}")
        shape = {str(k): v for k, v in raw.items()}
        # Validate by placing it once at the origin.
        place_shape(shape, 0.0, 0.0, sec.field("shape"), sec.source)
    shapes: tuple[dict[str, Any], ...] = ()
    if sec.has("shapes"):
        raw_list = check_sequence(sec.raw("shapes"), sec.field("shapes"), sec.source)
        try:
            parse_obstacles(raw_list, sec.field("shapes"))
        except MissionError as err:
            raise MissionError(err.field, err.reason, sec.source) from None
        shapes = tuple({str(k): v for k, v in s.items()} for s in raw_list)
    if gen == "fixed" and not shapes:
        sec.fail("shapes", "a fixed layout needs a list of shapes")
    sec.finish()
    return LayoutSpec(gen, count, walls, region, shape, shapes, spacing, collide, scale,  # type: ignore[arg-type]
                      height, vertical)


def place_shape(shape: Mapping[str, Any], x: float, y: float, field_name: str, source: str | None) -> Any:
    """The template shape with its reference point (centre, or left vertex) at (x, y)."""
    from swarmctl.obstacles import parse_obstacle

    spec = dict(shape)
    kind = spec.get("type")
    if kind == "diamond":
        spec.setdefault("left", [x, y])
        spec["left"] = [x, y]
    elif kind in ("circle", "box"):
        spec["center"] = [x, y]
    elif kind in ("polygon", "points"):
        key = "vertices" if kind == "polygon" else "points"
        pts = spec.get(key)
        if isinstance(pts, list):
            spec[key] = [[float(p[0]) + x, float(p[1]) + y] for p in pts if isinstance(p, list)]
    try:
        return parse_obstacle(spec, field_name)
    except MissionError as err:
        raise MissionError(err.field, err.reason, source) from None


def _law(sec: Section | None) -> str | None:
    """``flocking.law``: a law of swarmctl.flocking.laws (checked now: a module:function is imported)."""
    if sec is None or not sec.has("law"):
        return None
    name = sec.string("law").strip()
    try:
        get_law(name)
    except UserError as err:
        sec.fail("law", str(err).removeprefix("flocking.law: "))
    return name


def _flocking(sec: Section | None) -> tuple[str, FlockParams]:
    if sec is None:
        return "paper", FlockParams.paper()
    preset = sec.choice("preset", ("paper", "authors_code"), "paper")
    base = FlockParams.paper() if preset == "paper" else FlockParams.authors_code()
    changes: dict[str, Any] = {}
    for key in _PARAM_KEYS:
        if key in _NULLABLE and key in sec.data and sec.data[key] is None:
            sec.raw(key, None)
            changes[key] = None  # null switches an optional limit or factor off
            continue
        if not sec.has(key):
            continue
        if key == "conventional_repulsion":
            changes[key] = sec.choice(key, ("unit", "raw"))
        else:
            changes[key] = sec.number(key, maximum=_PARAM_MAX[key])
    fw = base.fixed_weights
    fws = sec.section("fixed_weights")
    if fws is not None:
        fw = FixedWeights(
            **{
                r: fws.number(r, getattr(fw, r), minimum=0.0, maximum=MAX_GAIN)
                for r in ("separation", "avoidance", "migration", "alignment", "cohesion")
            }
        )
        fws.finish()
    sec.finish()
    try:
        return preset, replace(base, fixed_weights=fw, **changes)
    except ParamsError as err:
        raise MissionError(sec.field(str(err).split(":")[0]), str(err), sec.source) from None


def _dynamics(sec: Section | None) -> DynamicsSpec:
    d = DynamicsSpec()
    if sec is None:
        return d
    out = DynamicsSpec(
        backend=sec.choice("backend", ("ideal", "multicopter"), d.backend),  # type: ignore[arg-type]
        dt=sec.number("dt", d.dt, minimum=0.0, exclusive_minimum=True, maximum=MAX_STEP_S),
        time_constant_s=sec.number(
            "time_constant_s", d.time_constant_s, minimum=0.0, exclusive_minimum=True, maximum=MAX_STEP_S
        ),
        max_accel_m_s2=sec.number(
            "max_accel_m_s2", d.max_accel_m_s2, minimum=0.0, exclusive_minimum=True, maximum=MAX_ACCEL_M_S2
        ),
        wind=_pair(sec, "wind", d.wind, limit=MAX_SPEED_M_S),
        wind_rejection_s=sec.number("wind_rejection_s", d.wind_rejection_s, minimum=0.0, maximum=3600.0),
    )
    if out.wind_rejection_s > 0.0 and out.backend != "multicopter":
        sec.fail("wind_rejection_s", "only the multicopter backend has a velocity loop to reject wind")
    sec.finish()
    return out


def _procedure(sec: Section | None) -> ProcedureSpec:
    d = ProcedureSpec()
    if sec is None:
        return d
    cap_a, cap_c = d.frame_cap_adaptive, d.frame_cap_conventional
    if sec.has("frame_cap"):
        raw = sec.raw("frame_cap")
        if isinstance(raw, int) and not isinstance(raw, bool):
            cap_a = cap_c = sec.integer("frame_cap", minimum=1, maximum=MAX_FRAMES)
        else:
            caps = sec.section("frame_cap")
            assert caps is not None
            cap_a = caps.integer("adaptive", cap_a, minimum=1, maximum=MAX_FRAMES)
            cap_c = caps.integer("conventional", cap_c, minimum=1, maximum=MAX_FRAMES)
            caps.finish()
    out = ProcedureSpec(
        updates_per_frame=sec.integer("updates_per_frame", d.updates_per_frame, minimum=1, maximum=100),
        update=sec.choice("update", ("simultaneous", "sequential"), d.update),  # type: ignore[arg-type]
        order=sec.choice("order", ("authors", "command_first", "move_first"), d.order),  # type: ignore[arg-type]
        collision_distance=sec.number("collision_distance", d.collision_distance, minimum=0.0,
                                      maximum=MAX_LENGTH),
        drone_collisions_from_frame=sec.integer(
            "drone_collisions_from_frame", d.drone_collisions_from_frame, minimum=0, maximum=MAX_FRAMES
        ),
        frame_cap_adaptive=cap_a,
        frame_cap_conventional=cap_c,
        capped_episodes=sec.choice("capped_episodes", ("exclude", "include"), d.capped_episodes),  # type: ignore[arg-type]
        near_miss_distance=sec.optional_number("near_miss_distance", minimum=0.0, maximum=MAX_LENGTH),
        compactness=sec.choice("compactness", ("authors", "two_or_more"), d.compactness),  # type: ignore[arg-type]
    )
    sec.finish()
    return out


def _link(sec: Section | None) -> LinkSpec:
    d = LinkSpec()
    if sec is None:
        return d
    out = LinkSpec(
        latency_ms=sec.number("latency_ms", d.latency_ms, minimum=0.0, maximum=MAX_LATENCY_MS),
        jitter_ms=sec.number("jitter_ms", d.jitter_ms, minimum=0.0, maximum=MAX_LATENCY_MS),
        loss=sec.number("loss", d.loss, minimum=0.0, maximum=1.0),
        commands=sec.boolean("commands", d.commands),
    )
    sec.finish()
    return out


def _sensing(sec: Section | None) -> SensingSpec:
    d = SensingSpec()
    if sec is None:
        return d
    out = SensingSpec(
        gps_noise_m=sec.number("gps_noise_m", d.gps_noise_m, minimum=0.0, maximum=1000.0),
        gps_correlation_s=sec.number(
            "gps_correlation_s", d.gps_correlation_s, minimum=0.0, maximum=MAX_TIME_S
        ),
    )
    sec.finish()
    return out


def _guard(sec: Section | None) -> GuardSpec:
    d = GuardSpec()
    if sec is None:
        return d
    out = GuardSpec(
        enabled=sec.boolean("enabled", d.enabled),
        min_separation_m=sec.optional_number(
            "min_separation_m", minimum=0.0, exclusive_minimum=True, maximum=MAX_LENGTH
        ),
        max_decel_m_s2=sec.number(
            "max_decel_m_s2", d.max_decel_m_s2, minimum=0.0, exclusive_minimum=True, maximum=MAX_ACCEL_M_S2
        ),
        delay_s=sec.optional_number("delay_s", minimum=0.0, maximum=MAX_STEP_S),
        hysteresis_m=sec.number("hysteresis_m", d.hysteresis_m, minimum=0.0, maximum=MAX_LENGTH),
        obstacles=sec.boolean("obstacles", d.obstacles),
        from_frame=sec.integer("from_frame", d.from_frame, minimum=0, maximum=MAX_FRAMES),
        noise_sigmas=sec.number("noise_sigmas", d.noise_sigmas, minimum=0.0, maximum=100.0),
        engage=sec.choice("engage", ("when_clear", "at_start"), d.engage),  # type: ignore[arg-type]
    )
    sec.finish()
    return out


# Densest packing of discs in the plane (hexagonal): no layout of starts beats it.
_HEX_DENSITY = math.pi / math.sqrt(12.0)


def _check_spacing(
    sec: Section,
    drones: int,
    region: tuple[float, float, float, float],
    spacing: float,
    altitude: tuple[float, float] | None = None,
) -> None:
    """Reject a start spacing no layout can meet: discs of radius spacing/2 around the
    starts are disjoint and lie in the region grown by spacing/2, so their area is at
    most the hexagonal density times that (the starts are drawn at random, so a spacing
    near the bound can still fail at run time, naming the episode)."""
    if spacing <= 0.0 or drones < 2:
        return
    w, h = region[2] - region[0], region[3] - region[1]
    fits = _HEX_DENSITY * (w + spacing) * (h + spacing) / (math.pi * spacing**2 / 4.0)
    size = f"{w:g} x {h:g}"
    if altitude is not None:
        # 3-D: balls of radius spacing/2 at most at the densest sphere packing, pi / sqrt(18).
        dz = altitude[1] - altitude[0]
        fits = (math.pi / math.sqrt(18.0)) * (w + spacing) * (h + spacing) * (dz + spacing) / (
            math.pi * spacing**3 / 6.0
        )
        size += f" x {dz:g}"
    if drones > fits:
        sec.fail(
            "start_min_spacing_m",
            f"{drones} drones cannot start {spacing:g} apart in the start region "
            f"{size} (at most about {math.floor(fits)} fit); lower it or enlarge swarm.start_region",
        )


def _scaled(b: tuple[float, float, float, float], k: float) -> tuple[float, float, float, float]:
    """A box [min_x, min_y, max_x, max_y] scaled about the origin by ``k``."""
    return b[0] * k, b[1] * k, b[2] * k, b[3] * k


def _scale_world(spec: ExperimentSpec, reference: int, source: str | None) -> ExperimentSpec:
    """``spec`` (written for ``reference`` drones) grown or shrunk to fly ``spec.drones`` at
    the same density (``swarm.density: constant``).

    Every length of the world scales about the origin by ``k = sqrt(drones / reference)``
    (the area by drones / reference): the world's size, the target and its arrival
    radius, the start region, the obstacle region of a ``paper`` or ``random`` layout;
    their obstacle count scales with the area (rounded) and the frame caps with ``k``
    (the flight is ``k`` times as long). In 3-D only the horizontal lengths scale (the
    ceiling, altitudes and column heights stay). Obstacles keep their size; perception,
    separation and collision distances (the drones' own scale) do not change. Walls
    and fixed layouts have no such scaling: MissionError.
    """
    k = math.sqrt(spec.drones / reference)
    lay = spec.layout
    if lay.generator == "fixed":
        raise MissionError("swarm.density", "a fixed obstacle layout cannot scale with the drones; "
                           "use a random or paper layout, or density: as_given", source)
    if lay.generator == "paper" and lay.walls:
        raise MissionError("swarm.density", "the paper layout's walls cannot scale with the drones; "
                           "set world.obstacles.walls: false, or density: as_given", source)

    count = round(lay.count * k * k) if lay.generator in ("paper", "random") else lay.count
    layout = replace(lay, region=_scaled(lay.region, k), count=count)
    proc = spec.procedure
    procedure = replace(proc, frame_cap_adaptive=min(MAX_FRAMES, math.ceil(proc.frame_cap_adaptive * k)),
                        frame_cap_conventional=min(MAX_FRAMES, math.ceil(proc.frame_cap_conventional * k)))
    return replace(
        spec,
        world_size=(spec.world_size[0] * k, spec.world_size[1] * k),
        target=(spec.target[0] * k, spec.target[1] * k, *spec.target[2:]),  # 3-D: altitudes stay
        arrival_radius=spec.arrival_radius * k,
        start_region=_scaled(spec.start_region, k),
        layout=layout,
        procedure=procedure,
    )


def _check_degraded(
    link: LinkSpec, sensing: SensingSpec, guard: GuardSpec, dt: float, update: str, source: str | None
) -> None:
    """Cross-section rules of the link, sensing and guard sections."""
    if not (link.enabled or sensing.enabled or guard.enabled):
        return
    if update != "simultaneous":
        raise MissionError(
            "procedure.update",
            "link, sensing and guard model one ground controller: they need 'simultaneous' updates",
            source,
        )
    steps = (link.latency_ms + link.jitter_ms) / 1000.0 / dt
    if steps > MAX_DELAY_UPDATES:
        key = "link.latency_ms" if link.latency_ms >= link.jitter_ms else "link.jitter_ms"
        raise MissionError(
            key,
            f"latency + jitter is {steps:.0f} updates of dt {dt:g} s, at most {MAX_DELAY_UPDATES}",
            source,
        )


def spec_from_dict(data: Any, source: str | None = None) -> ExperimentSpec:
    """Validate a parsed experiment document; MissionError names the offending field."""
    top = Section(data, "", source)
    d = ExperimentSpec(name="")
    name = top.string("name", Path(source).stem if source else "experiment")
    description = top.string("description", "", non_empty=False)
    units = top.choice("units", ("unit", "m"), d.units)
    world = top.section("world")
    size, edges, target, arrival, layout = d.world_size, d.edges, d.target, d.arrival_radius, d.layout
    dims, ceiling = 2, d.ceiling
    if world is not None:
        dims = world.integer("dimensions", 2, minimum=2, maximum=3)
        if dims == 3:
            size, ceiling, target = _world_3d(world)
        else:
            size = _pair(world, "size", size, positive=True)
            target = _pair(world, "target", (d.target[0], d.target[1]))
        edges = world.choice("edges", ("wrap", "walls", "open"), edges)  # type: ignore[assignment]
        arrival = world.number("arrival_radius", arrival, minimum=0.0, maximum=MAX_LENGTH)
        layout = _layout(world.section("obstacles"), dims)
        world.finish()
    swarm = top.section("swarm")
    drones, region, spacing = d.drones, d.start_region, d.start_min_spacing
    altitude = (target[2], target[2]) if dims == 3 else d.start_altitude
    density, reference = "as_given", d.drones
    if swarm is not None:
        drones = swarm.integer("drones", drones, minimum=1, maximum=MAX_DRONES)
        region = _box(swarm, "start_region", region)
        if dims == 3:
            altitude = _altitude(swarm, "start_altitude", altitude, ceiling)
        elif swarm.has("start_altitude"):
            swarm.fail("start_altitude", "only a 3-D world (world.dimensions: 3) has altitudes")
        spacing = swarm.number("start_min_spacing_m", spacing, minimum=0.0, maximum=MAX_LENGTH)
        density = swarm.choice("density", ("as_given", "constant"), density)
        reference = swarm.integer("reference_drones", reference, minimum=1, maximum=MAX_DRONES)
        k = math.sqrt(drones / reference) if density == "constant" else 1.0
        # (with constant density the spacing is checked in the scaled region)
        _check_spacing(swarm, drones, _scaled(region, k), spacing, altitude if dims == 3 else None)
        swarm.finish()
    flocking_sec = top.section("flocking")
    law = _law(flocking_sec)
    preset, params = _flocking(flocking_sec)
    dynamics = _dynamics(top.section("dynamics"))
    procedure = _procedure(top.section("procedure"))
    link = _link(top.section("link"))
    sensing = _sensing(top.section("sensing"))
    guard = _guard(top.section("guard"))
    if dims == 3 and guard.enabled:
        raise MissionError("guard.enabled", "the separation guard is planar: not in a 3-D world "
                           "(world.dimensions: 3)", source)
    _check_degraded(link, sensing, guard, dynamics.dt, procedure.update, source)
    episodes = top.integer("episodes", d.episodes, minimum=1, maximum=10_000_000)
    seed = top.integer("seed", d.seed, minimum=0, maximum=2**63 - 1)
    top.finish()
    spec = ExperimentSpec(
        name=name,
        description=description,
        units=units,  # type: ignore[arg-type]
        world_size=size,
        edges=edges,
        target=target,
        arrival_radius=arrival,
        layout=layout,
        drones=drones,
        start_region=region,
        start_min_spacing=spacing,
        dimensions=dims,  # type: ignore[arg-type]
        ceiling=ceiling,
        start_altitude=altitude,
        flocking_preset=preset,  # type: ignore[arg-type]
        flocking_law=law,
        flocking=params,
        dynamics=dynamics,
        procedure=procedure,
        link=link,
        sensing=sensing,
        guard=guard,
        episodes=episodes,
        seed=seed,
    )
    if density == "constant" and drones != reference:
        spec = _scale_world(spec, reference, source)
    return spec


def read_experiment_data(path: str | Path) -> dict[str, Any]:
    """The parsed YAML document of an experiment file (not yet validated): a regular file
    of at most 4 MiB, strict UTF-8, nested at most 64 deep (swarmctl.files)."""
    p = Path(path)
    data = read_yaml_bounded(p, what="experiment file", limit_bytes=YAML_LIMIT)
    if not isinstance(data, dict):
        raise MissionError("file", "expected a mapping of experiment settings", str(p))
    return data


def load_experiment(path: str | Path) -> ExperimentSpec:
    """Read and validate an experiment YAML file; errors are one line naming file and field."""
    return spec_from_dict(read_experiment_data(path), str(path))


def apply_override(data: dict[str, Any], assignment: str) -> None:
    """Apply ``a.b.c=value`` (value parsed as YAML) to a spec dict in place (the --set option)."""
    key, sep, text = assignment.partition("=")
    if not sep or not key.strip():
        raise MissionError(
            "--set", f"expected KEY=VALUE such as procedure.collision_distance=8, got {show(assignment)}"
        )
    try:
        value = parse_yaml(text, None, field=f"--set {key}")
    except MissionError as err:
        raise MissionError(err.field, f"value {show(text)}: {err.reason}") from None
    node: dict[str, Any] = data
    parts = key.strip().split(".")
    for part in parts[:-1]:
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        if not isinstance(child, dict):
            raise MissionError(f"--set {key}", f"{part} is not a section")
        node = child
    node[parts[-1]] = value


# ------------------------------------------------------------------ writing


def spec_to_dict(spec: ExperimentSpec) -> dict[str, Any]:
    """Every setting of ``spec`` as an experiment-file dict (defaults filled in)."""
    p = spec.flocking
    flocking: dict[str, Any] = {"preset": spec.flocking_preset}
    for key in _PARAM_KEYS:
        flocking[key] = getattr(p, key)
    flocking["fixed_weights"] = p.fixed_weights.as_dict()
    if spec.flocking_law is not None:
        flocking["law"] = spec.flocking_law
    lay = spec.layout
    layout: dict[str, Any] = {
        "generator": lay.generator,
        "count": lay.count,
        "walls": lay.walls,
        "region": list(lay.region),
        "shape": dict(lay.shape),
        "spacing": lay.spacing,
        "collide_with": lay.collide_with,
        "scale": lay.scale,
    }
    if lay.shapes:
        layout["shapes"] = [dict(s) for s in lay.shapes]
    dyn = spec.dynamics
    proc = spec.procedure
    world: dict[str, Any] = {
        "size": list(spec.world_size),
        "edges": spec.edges,
        "target": list(spec.target),
        "arrival_radius": spec.arrival_radius,
        "obstacles": layout,
    }
    swarm: dict[str, Any] = {
        "drones": spec.drones,
        "start_region": list(spec.start_region),
        "start_min_spacing_m": spec.start_min_spacing,
    }
    if spec.dimensions == 3:  # (2-D files and results keep exactly their old keys)
        world = {"dimensions": 3, **world, "size": [*spec.world_size, spec.ceiling]}
        layout["height"] = lay.height
        layout["vertical_spacing"] = lay.vertical_spacing
        swarm["start_altitude"] = list(spec.start_altitude)
    return {
        "name": spec.name,
        "description": spec.description,
        "units": spec.units,
        "world": world,
        "swarm": swarm,
        "flocking": flocking,
        "dynamics": {
            "backend": dyn.backend,
            "dt": dyn.dt,
            "time_constant_s": dyn.time_constant_s,
            "max_accel_m_s2": dyn.max_accel_m_s2,
            "wind": list(dyn.wind),
            "wind_rejection_s": dyn.wind_rejection_s,
        },
        "procedure": {
            "updates_per_frame": proc.updates_per_frame,
            "update": proc.update,
            "order": proc.order,
            "collision_distance": proc.collision_distance,
            "drone_collisions_from_frame": proc.drone_collisions_from_frame,
            "frame_cap": {
                "adaptive": proc.frame_cap_adaptive,
                "conventional": proc.frame_cap_conventional,
            },
            "capped_episodes": proc.capped_episodes,
            "near_miss_distance": proc.near_miss_distance,
            "compactness": proc.compactness,
        },
        "link": dataclasses.asdict(spec.link),
        "sensing": dataclasses.asdict(spec.sensing),
        "guard": dataclasses.asdict(spec.guard),
        "episodes": spec.episodes,
        "seed": spec.seed,
    }
