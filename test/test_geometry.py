"""Polygon validation, area centroid, signed distance and its gradient (halo_ros.core.geometry)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from halo_ros.core.geometry import Polygon, PolygonError, convex_hull, points_from_flat

SQUARE = [[0, 0], [2, 0], [2, 2], [0, 2]]
L_SHAPE = [[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]]
C_SHAPE = [[0, 0], [3, 0], [3, 1], [1, 1], [1, 2], [3, 2], [3, 3], [0, 3]]


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize("points, words", [
    ([], "at least 3"),
    ([[0, 0], [1, 0]], "at least 3"),
    ([[0, 0], [1, 0], [0, 0]], "3 distinct"),
    ([[0, 0], [1, 0], [float("nan"), 1]], "NaN"),
    ([[0, 0], [1, 0], [math.inf, 1]], "NaN or infinite"),
    ([[0, 0], [1, 1], [2, 2], [3, 3]], "zero area"),
    ([[0, 0], [2, 0], [0.5, 1.5], [1.8, 1.2]], "self-intersecting"),  # asymmetric bow-tie
    ([[0, 0], [4, 0], [4, 2], [2, -1], [0, 2]], "self-intersecting"),
    ([[0, 0], [2, 0], [2, 2], [1, 2], [1, 3], [1, 2], [0, 2]], "self-intersecting"),  # spike
    ([[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]], "shape"),
])
def test_invalid_outlines_are_rejected_with_a_reason(points, words):
    with pytest.raises(PolygonError, match=words):
        Polygon.from_points(points)


def test_touching_non_adjacent_edges_count_as_self_intersection():
    # Vertex 4 lies exactly on edge 0-1: a pinched outline.
    with pytest.raises(PolygonError, match="self-intersecting"):
        Polygon.from_points([[0, 0], [2, 0], [2, 1], [1.5, 1], [1, 0], [0.5, 1], [0, 1]])


def test_orientation_duplicates_and_closing_vertex_are_normalised():
    cw = [[0, 0], [0, 2], [2, 2], [2, 2], [2, 0], [0, 0]]  # clockwise, duplicate, closed
    p = Polygon.from_points(cw)
    assert len(p.vertices) == 4
    assert p.area == pytest.approx(4.0)
    x, y = p.vertices.T
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0.0  # now counter-clockwise
    # z is ignored, flat lists convert
    p3 = Polygon.from_points([[0, 0, 5], [2, 0, 5], [2, 2, 5], [0, 2, 5]])
    assert p3.area == pytest.approx(4.0)
    assert np.allclose(points_from_flat([0, 0, 1, 0, 1, 1]), [[0, 0], [1, 0], [1, 1]])
    with pytest.raises(PolygonError, match="even"):
        points_from_flat([0, 0, 1])


# ---------------------------------------------------------- area, centroid
def test_area_and_centroid_of_l_shape_by_decomposition():
    p = Polygon.from_points(L_SHAPE)
    # Two rectangles: [0,2]x[0,1] (area 2, centroid (1, .5)) and [0,1]x[1,2] (1, (.5, 1.5)).
    assert p.area == pytest.approx(3.0)
    assert np.allclose(p.centroid, (2 * np.array([1, 0.5]) + np.array([0.5, 1.5])) / 3)


def test_centroid_of_c_shape_is_outside_the_material_side():
    p = Polygon.from_points(C_SHAPE)
    # 9 - 2 (the slot [1,3]x[1,2]); centroid x = (9*1.5 - 2*2)/7.
    assert p.area == pytest.approx(7.0)
    assert np.allclose(p.centroid, [(13.5 - 4.0) / 7.0, 1.5])


@given(st.floats(0.1, 5), st.floats(0.1, 5), st.floats(-3, 3), st.floats(-3, 3),
       st.floats(-math.pi, math.pi))
@settings(max_examples=60, deadline=None)
def test_area_and_centroid_of_any_placed_rectangle(w, h, cx, cy, psi):
    c, s = math.cos(psi), math.sin(psi)
    R = np.array([[c, -s], [s, c]])
    corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2 @ R.T + [cx, cy]
    p = Polygon.from_points(corners)
    assert p.area == pytest.approx(w * h, rel=1e-9)
    assert np.allclose(p.centroid, [cx, cy], atol=1e-9)


# ---------------------------------------------------------- signed distance
def test_signed_distance_of_a_square():
    p = Polygon.from_points(SQUARE)
    pts = np.array([[1, 1], [0.5, 1], [3, 1], [3, 3], [-1, 1], [1, 0]])
    sd = p.signed_distance(pts)
    assert np.allclose(sd.d, [1.0, 0.5, -1.0, -math.sqrt(2), -1.0, 0.0])
    # Inward normals: left edge -> +x; outside right -> -x; corner region -> towards corner.
    assert np.allclose(sd.normal[1], [1, 0])
    assert np.allclose(sd.normal[2], [-1, 0])
    assert np.allclose(sd.normal[3], [-1 / math.sqrt(2), -1 / math.sqrt(2)])
    assert np.allclose(sd.normal[5], [0, 1])  # on the bottom edge: its inward normal
    assert np.allclose(np.linalg.norm(sd.normal, axis=1), 1.0)


def test_signed_distance_in_a_non_convex_c():
    p = Polygon.from_points(C_SHAPE)
    sd = p.signed_distance(np.array([[2.5, 1.5], [0.5, 1.5], [2.0, 0.5], [1.2, 1.5],
                                     [0.9, 1.5]]))
    # In the slot: outside, 0.5 from the slot's top and bottom edges.
    assert sd.d[0] == pytest.approx(-0.5)
    assert sd.d[1] == pytest.approx(0.5)
    assert sd.d[2] == pytest.approx(0.5)  # bottom arm: 0.5 to its edges
    assert sd.d[3] == pytest.approx(-0.2)  # in the slot, 0.2 from its back wall x=1
    assert np.allclose(sd.normal[3], [-1, 0])
    # 0.1 behind the slot's back wall, inside: nearest is that wall.
    assert sd.d[4] == pytest.approx(0.1)
    assert np.allclose(sd.normal[4], [-1, 0])
    # Near the re-entrant (reflex) corner (1, 1): the distance is to the vertex.
    q = np.array([[0.9, 0.9]])
    sq = p.signed_distance(q)
    assert sq.d[0] == pytest.approx(math.hypot(0.1, 0.1))
    assert np.allclose(sq.normal[0], [-1 / math.sqrt(2), -1 / math.sqrt(2)])


def test_contains_matches_sign():
    p = Polygon.from_points(C_SHAPE)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.5, 3.5, (400, 2))
    sd = p.signed_distance(pts)
    away = np.abs(sd.d) > 1e-9
    assert np.array_equal(p.contains(pts)[away], sd.d[away] > 0.0)
    # Independent reference: inside the square [0,3]^2 and not in the slot (1,3]x(1,2).
    x, y = pts.T
    inside = (x > 0) & (x < 3) & (y > 0) & (y < 3) & ~((x > 1) & (y > 1) & (y < 2))
    assert np.array_equal(inside[away], sd.d[away] > 0.0)


@pytest.mark.parametrize("outline", [SQUARE, L_SHAPE, C_SHAPE,
                                     [[0, 0], [1.9, -0.3], [2.5, 0.9], [1.8, 2.0], [0.6, 2.1],
                                      [-0.4, 1.1]]])
def test_normal_is_the_gradient_of_the_signed_distance(outline):
    """Central finite differences of d equal the returned normal off the medial axis."""
    p = Polygon.from_points(outline)
    rng = np.random.default_rng(7)
    lo, hi = p.vertices.min(axis=0) - 0.6, p.vertices.max(axis=0) + 0.6
    pts = rng.uniform(lo, hi, (300, 2))
    h = 1e-6
    sd = p.signed_distance(pts)
    checked = 0
    for i, x in enumerate(pts):
        probes = np.array([x + [h, 0], x - [h, 0], x + [0, h], x - [0, h]])
        sp = p.signed_distance(probes)
        if np.any(sp.edge != sd.edge[i]) or abs(sd.d[i]) < 1e-4:
            continue  # the nearest feature switches here (medial axis) or on the boundary
        fd = np.array([sp.d[0] - sp.d[1], sp.d[2] - sp.d[3]]) / (2 * h)
        assert np.allclose(fd, sd.normal[i], atol=1e-5), (x, fd, sd.normal[i])
        checked += 1
    assert checked > 200


# ------------------------------------------------------- hull, width, inradius
def test_hull_width_diameter_and_inradius_of_a_rectangle():
    p = Polygon.from_points([[0, 0], [3, 0], [3, 1], [0, 1]])
    assert p.hull_width() == pytest.approx(1.0)
    assert p.diameter() == pytest.approx(math.sqrt(10))
    r, c = p.inradius()
    assert r == pytest.approx(0.5, abs=2e-3) and r <= 0.5 + 1e-12
    assert c[1] == pytest.approx(0.5, abs=5e-3)


def test_hull_of_a_c_is_its_square():
    h = convex_hull(np.array(C_SHAPE, dtype=float))
    assert len(h) == 4
    assert Polygon.from_points(h).area == pytest.approx(9.0)
    assert Polygon.from_points(C_SHAPE).hull_width() == pytest.approx(3.0)


# ------------------------------------------------------- large outlines
def _brute_intersections(v):
    """Every edge pair by brute force (this file's own reference)."""
    m = len(v)
    out = []

    def cross(a, b):
        return a[0] * b[1] - a[1] * b[0]

    def touch(p1, p2, q1, q2):
        d1, d2 = cross(q2 - q1, p1 - q1), cross(q2 - q1, p2 - q1)
        d3, d4 = cross(p2 - p1, q1 - p1), cross(p2 - p1, q2 - p1)
        if d1 * d2 < 0 and d3 * d4 < 0:
            return True

        def on(a, b, p, d):
            return d == 0 and min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and \
                min(a[1], b[1]) <= p[1] <= max(a[1], b[1])

        return on(q1, q2, p1, d1) or on(q1, q2, p2, d2) or on(p1, p2, q1, d3) or on(p1, p2, q2, d4)

    for i in range(m):
        for j in range(i + 1, m):
            a, b, c, d = v[i], v[(i + 1) % m], v[j], v[(j + 1) % m]
            if j == i + 1 or (i == 0 and j == m - 1):
                e1 = b - a if j == i + 1 else a - b
                e2 = d - c if j == i + 1 else c - d
                if cross(e1, e2) == 0 and e1 @ e2 < 0:
                    out.append((i, j))
            elif touch(a, b, c, d):
                out.append((i, j))
    return out


def test_sweep_finds_exactly_the_brute_force_intersections():
    from halo_ros.core.geometry import self_intersections

    rng = np.random.default_rng(4)
    hits = 0
    for _ in range(400):  # small integer polygons: many touches, collinear overlaps, crossings
        v = rng.integers(0, 5, (rng.integers(3, 10), 2)).astype(float)
        want = _brute_intersections(v)
        assert self_intersections(v) == want, v.tolist()
        hits += bool(want)
    assert 50 < hits < 400


def _wavy(n, bump=0.05):
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = 1.0 + bump * np.sin(37 * t)
    return np.stack([1.4 * r * np.cos(t), 0.9 * r * np.sin(t)], axis=1)


def test_a_10k_vertex_outline_is_validated_and_simplified_within_the_tolerance():
    pts = _wavy(10_000)
    p = Polygon.from_points(pts)  # defaults: max 1000 vertices, 1 mm Douglas-Peucker
    assert 3 <= len(p.vertices) <= 1000
    # The simplified outline is within 1 mm of every given vertex (own distance: to the
    # simplified edges, by brute force over a subsample) and keeps the area.
    v = p.vertices
    for x in pts[::97]:
        a, b = v, np.roll(v, -1, axis=0)
        t = np.clip(np.einsum("ij,ij->i", x - a, b - a) / np.einsum("ij,ij->i", b - a, b - a),
                    0, 1)
        assert np.min(np.linalg.norm(a + t[:, None] * (b - a) - x, axis=1)) <= 1e-3 + 1e-12
    x, y = pts.T
    area = 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    assert p.area == pytest.approx(area, rel=2e-3)
    # Below the bound nothing is simplified.
    assert len(Polygon.from_points(pts, max_vertices=20_000).vertices) == 10_000


def test_a_self_intersecting_10k_outline_is_refused_with_the_edges():
    pts = _wavy(10_000)
    pts[5000] = [3.0, 0.0]  # a spike across the far side
    pts[5001] = [0.0, -3.0]
    with pytest.raises(PolygonError, match="self-intersecting"):
        Polygon.from_points(pts)
    with pytest.raises(PolygonError, match="at most 200000"):
        Polygon.from_points(np.zeros((200_001, 2)))


def test_thinner_than_is_certain():
    u = [[0, 0], [3, 0], [3, 2], [2.98, 2], [2.98, 0.02], [0.02, 0.02], [0.02, 2], [0, 2]]
    assert Polygon.from_points(u).thinner_than(0.03)       # walls 20 mm: nothing 30 mm inside
    assert not Polygon.from_points(u).thinner_than(0.009)  # 10 mm inside exists
    assert not Polygon.from_points(SQUARE).thinner_than(0.99)
    assert Polygon.from_points(SQUARE).thinner_than(1.01)
