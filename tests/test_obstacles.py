"""Obstacle shapes: exact distances, sampling, parsing errors that name the field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmctl.errors import MissionError
from swarmctl.obstacles import (
    Box,
    Circle,
    Diamond,
    PointSet,
    Polygon,
    parse_obstacle,
    parse_obstacles,
)


def test_box_distance_inside_edge_corner_and_yaw() -> None:
    box = Box((0.0, 0.0), (4.0, 2.0))
    d = box.distance([[0.0, 0.0], [5.0, 0.0], [0.0, 4.0], [5.0, 4.0], [2.0, 1.0]])
    assert d == pytest.approx([0.0, 3.0, 3.0, math.hypot(3.0, 3.0), 0.0])
    turned = Box((0.0, 0.0), (4.0, 2.0), yaw_deg=90.0)
    # After 90 degrees the long side lies along y.
    assert turned.distance([[0.0, 3.0], [3.0, 0.0]]) == pytest.approx([1.0, 2.0])


def test_distance_accepts_3d_points_and_batch_axes() -> None:
    circle = Circle((10.0, 0.0), 2.0)
    pts = np.zeros((3, 4, 3))
    pts[..., 2] = -25.0  # altitude is ignored: vertical prism
    d = circle.distance(pts)
    assert d.shape == (3, 4)
    assert np.allclose(d, 8.0)


def test_diamond_vertices_and_paper_points() -> None:
    dia = Diamond((200.0, 300.0), 25.0)
    v = dia.polygon_vertices()
    assert v is not None
    assert {tuple(p) for p in v} == {(200, 300), (225, 275), (250, 300), (225, 325)}
    pts = dia.paper_points()
    assert pts.shape == (36, 2)
    # Every paper point lies on the outline.
    assert np.allclose(dia.distance(pts), 0.0)
    assert pts[:, 0].min() == 200.0 and pts[:, 0].max() == 249.0
    assert dia.distance([[225.0, 300.0]])[0] == 0.0  # centre is inside
    assert dia.distance([[190.0, 300.0]])[0] == pytest.approx(10.0)


def test_boundary_points_spacing_and_on_outline() -> None:
    poly = Polygon([[0, 0], [10, 0], [10, 10], [0, 10]])
    pts = poly.boundary_points(3.0)
    assert np.allclose(poly.distance(pts), 0.0)
    gaps = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    assert gaps.max() <= 3.0 + 1e-9
    circle = Circle((0.0, 0.0), 5.0)
    cp = circle.boundary_points(1.0)
    assert np.allclose(np.linalg.norm(cp, axis=1), 5.0)
    assert len(cp) == math.ceil(2 * math.pi * 5.0)


def test_concave_polygon_inside_test() -> None:
    # An L shape: the notch at (7.5, 7.5) is outside.
    ell = Polygon([[0, 0], [10, 0], [10, 5], [5, 5], [5, 10], [0, 10]])
    d = ell.distance([[2.0, 8.0], [7.5, 7.5], [8.0, 2.0]])
    assert d[0] == 0.0 and d[2] == 0.0
    assert d[1] == pytest.approx(2.5)


def test_winding_is_normalised_counter_clockwise() -> None:
    cw = Polygon([[0, 0], [0, 1], [1, 1], [1, 0]])
    v = cw.vertices
    area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    assert area > 0


def test_pointset_distance_is_min_to_points() -> None:
    ps = PointSet([[0.0, 0.0], [10.0, 0.0]])
    assert ps.distance([[4.0, 3.0], [10.0, 1.0]]) == pytest.approx([5.0, 1.0])
    assert ps.polygon_vertices() is None


def test_parse_every_documented_form() -> None:
    shapes = parse_obstacles(
        [
            {"type": "box", "center": [0, 0], "size": [4, 2], "yaw_deg": 30},
            {"type": "circle", "center": [5, 5], "radius": 2},
            {"type": "diamond", "left": [200, 300], "half_diagonal": 25},
            {"type": "diamond", "center": [225, 300]},
            {"type": "polygon", "vertices": [[0, 0], [1, 0], [0, 1]]},
            {"type": "points", "points": [[1, 2], [3, 4]]},
        ]
    )
    assert [type(s).__name__ for s in shapes] == [
        "Box",
        "Circle",
        "Diamond",
        "Diamond",
        "Polygon",
        "PointSet",
    ]
    a, b = shapes[2], shapes[3]
    assert isinstance(a, Diamond) and isinstance(b, Diamond)
    assert np.allclose(a.vertices, b.vertices)


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        ({"type": "circle", "center": [0, 0], "radius": -1}, "obstacles[3].radius"),
        ({"type": "circle", "center": [0, 0]}, "obstacles[3].radius"),
        ({"type": "box", "center": [0, 0], "size": [1, "x"]}, "obstacles[3].size[1]"),
        ({"type": "hexagon"}, "obstacles[3].type"),
        ({"type": "box", "center": [0, 0], "size": [1, 1], "yaw": 3}, "obstacles[3].yaw"),
        ({"type": "polygon", "vertices": [[0, 0], [1, 1]]}, "obstacles[3].vertices"),
        ({"type": "polygon", "vertices": [[0, 0], [1, 1], [2, 2]]}, "obstacles[3].vertices"),
        ({"type": "points", "points": []}, "obstacles[3].points"),
        ({"type": "circle", "center": [0, float("nan")], "radius": 1}, "obstacles[3].center[1]"),
        ({"type": "diamond", "left": [0, 0], "center": [1, 1]}, "obstacles[3].left"),
        ([1, 2], "obstacles[3]"),
        ({"type": ["box"]}, "obstacles[3].type"),  # unhashable type value
        ({"type": None}, "obstacles[3].type"),
    ],
)
def test_parse_errors_name_the_field(spec: object, field: str) -> None:
    with pytest.raises(MissionError) as info:
        parse_obstacle(spec, field="obstacles[3]")
    assert info.value.field == field
    assert field in str(info.value)


def test_geometry_refused_by_a_shape_is_a_mission_error() -> None:
    # A box so small that its area rounds to zero: the shape's own check must come back
    # as one line naming the entry, not a ValueError traceback.
    with pytest.raises(MissionError) as info:
        parse_obstacle({"type": "box", "center": [0, 0], "size": [1e-300, 1e-300]}, field="obstacles[2]")
    assert info.value.field == "obstacles[2]"


def test_absurd_coordinates_are_refused_before_any_geometry() -> None:
    with pytest.raises(MissionError) as info:
        parse_obstacle({"type": "box", "center": [1e300, 0], "size": [1, 1]}, field="obstacles[2]")
    assert info.value.field == "obstacles[2].center[0]" and "within" in info.value.reason


def test_parse_obstacles_indexes_entries() -> None:
    with pytest.raises(MissionError, match=r"obstacles\[1\]\.radius"):
        parse_obstacles(
            [
                {"type": "circle", "center": [0, 0], "radius": 1},
                {"type": "circle", "center": [0, 0], "radius": 0},
            ]
        )
    with pytest.raises(MissionError, match="obstacles"):
        parse_obstacles("box")
    assert parse_obstacles(None) == []
