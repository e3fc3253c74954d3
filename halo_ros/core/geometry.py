"""Planar polygons for the form optimizer: validation, area centroid, signed distance. Pure numpy.

An object outline is a simple polygon (convex or not) given by its vertices in a planar frame
(m). :meth:`Polygon.from_points` validates it and stores it counter-clockwise without a repeated
closing vertex. The signed distance of a point is positive inside, negative outside, and comes
with the unit inward normal ``n`` used by the contact limit (Eq. 26-27):

- foot of the nearest boundary point inside an edge: ``n`` is that edge's inward normal;
- foot at a vertex (the point lies in the vertex's Voronoi region): ``n`` is the unit vector
  from the vertex to the point (inside) or from the point to the vertex (outside). That is the
  exact gradient of the signed distance, as the edge normal is on an edge, so ``n . dp`` is the
  first-order change of ``d`` everywhere except on the medial axis (where the nearest feature
  switches);
- a point on the boundary (distance < 1e-12 m): the nearest edge's inward normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Points closer than this (m) are the same vertex; a boundary point is within it of an edge.
EPS = 1e-9
#: Outlines with more vertices are simplified (Douglas-Peucker) to this tolerance, m: 1 mm,
#: well below the 30 mm gripper margin, so a margin measured on the simplified outline is at
#: most 1 mm off the given one.
MAX_VERTICES = 1000
SIMPLIFY_TOLERANCE = 1e-3
#: More vertices than this are refused outright (a message this size is not an outline).
HARD_MAX_VERTICES = 200_000


class PolygonError(ValueError):
    """An outline is not a usable simple polygon; the message is the reason (one line)."""


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z component of a x b for (..., 2) vectors."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def shoelace(vertices: np.ndarray) -> tuple[float, np.ndarray]:
    """Signed area (m^2, > 0 counter-clockwise) and area centroid (2,) of a closed vertex ring."""
    v = np.asarray(vertices, dtype=float)
    w = np.roll(v, -1, axis=0)
    c = _cross(v, w)
    area = 0.5 * float(c.sum())
    if area == 0.0:
        return 0.0, v.mean(axis=0)
    centroid = ((v + w) * c[:, None]).sum(axis=0) / (6.0 * area)
    return area, centroid


def _segments_intersect(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray,
                        tol: float) -> bool:
    """True when segments p1-p2 and q1-q2 touch or cross (collinear overlap included)."""
    r, s = p2 - p1, q2 - q1
    d1 = _cross(s, p1 - q1)
    d2 = _cross(s, p2 - q1)
    d3 = _cross(r, q1 - p1)
    d4 = _cross(r, q2 - p1)
    ls, lr = max(np.linalg.norm(s), tol), max(np.linalg.norm(r), tol)
    t = tol
    if ((d1 > t * ls and d2 < -t * ls) or (d1 < -t * ls and d2 > t * ls)) and \
       ((d3 > t * lr and d4 < -t * lr) or (d3 < -t * lr and d4 > t * lr)):
        return True

    def on_segment(a: np.ndarray, b: np.ndarray, p: np.ndarray, dist: float) -> bool:
        if abs(dist) > tol * max(np.linalg.norm(b - a), tol):
            return False
        return bool(min(a[0], b[0]) - tol <= p[0] <= max(a[0], b[0]) + tol
                    and min(a[1], b[1]) - tol <= p[1] <= max(a[1], b[1]) + tol)

    return (on_segment(q1, q2, p1, d1) or on_segment(q1, q2, p2, d2)
            or on_segment(p1, p2, q1, d3) or on_segment(p1, p2, q2, d4))


def _pairs_intersect(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, tol: float
                     ) -> np.ndarray:
    """Vectorised :func:`_segments_intersect` over k segment pairs a-b, c-d (k, 2) each."""
    r, s = b - a, d - c
    d1, d2 = _cross(s, a - c), _cross(s, b - c)
    d3, d4 = _cross(r, c - a), _cross(r, d - a)
    lr = np.maximum(np.linalg.norm(r, axis=1), tol)
    ls = np.maximum(np.linalg.norm(s, axis=1), tol)
    ts, tr = tol * ls, tol * lr
    proper = (((d1 > ts) & (d2 < -ts)) | ((d1 < -ts) & (d2 > ts))) & \
             (((d3 > tr) & (d4 < -tr)) | ((d3 < -tr) & (d4 > tr)))

    def on_segment(p0: np.ndarray, p1: np.ndarray, x: np.ndarray, dist: np.ndarray,
                   length: np.ndarray) -> np.ndarray:
        lo, hi = np.minimum(p0, p1) - tol, np.maximum(p0, p1) + tol
        return (np.abs(dist) <= tol * length) & np.all((lo <= x) & (x <= hi), axis=1)

    return (proper | on_segment(c, d, a, d1, ls) | on_segment(c, d, b, d2, ls)
            | on_segment(a, b, c, d3, lr) | on_segment(a, b, d, d4, lr))


def self_intersections(vertices: np.ndarray, tol: float = EPS, first_only: bool = False,
                       chunk: int = 1 << 20) -> list[tuple[int, int]]:
    """Pairs of edges (i, j), i < j, that touch or cross other than at their shared vertex.

    Edge i runs from vertex i to vertex i+1 (cyclic). Adjacent edges count when they fold back
    over each other (a zero-angle spike). Sweep over one axis (the one with fewer candidates):
    edges sorted by their lower extent; only pairs whose extents overlap along the sweep axis
    and across it are tested exactly, vectorised, ``chunk`` pairs at a time. O(m log m + K) for
    K overlapping pairs (a few per edge for a real outline: a 10 000-vertex outline validates in
    a few ms). ``first_only`` stops at the first chunk with a hit.
    """
    v = np.asarray(vertices, dtype=float)
    m = len(v)
    if m < 3:
        return []
    a, b = v, np.roll(v, -1, axis=0)
    bad: list[tuple[int, int]] = []
    # Adjacent pairs (i, i+1): only a fold-back (anti-parallel, collinear) overlaps.
    e1, e2 = b - a, np.roll(b - a, -1, axis=0)
    n1, n2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
    fold = (np.abs(_cross(e1, e2)) <= tol * n1 * n2) & (np.einsum("ij,ij->i", e1, e2) < 0.0)
    for i in np.flatnonzero(fold):
        bad.append((int(min(i, (i + 1) % m)), int(max(i, (i + 1) % m))))
    if bad and first_only:
        return sorted(bad)
    lo, hi = np.minimum(a, b) - tol, np.maximum(a, b) + tol
    best: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
    for axis in (0, 1):
        order = np.argsort(lo[:, axis], kind="stable")
        start = lo[order, axis]
        stop = np.searchsorted(start, hi[order, axis], side="right")
        counts = np.maximum(stop - np.arange(m) - 1, 0)
        if best is None or counts.sum() < best[1].sum():
            best = (axis, counts, order, stop)
    assert best is not None
    axis, counts, order, _ = best
    cross = 1 - axis
    total = np.concatenate([[0], np.cumsum(counts)])
    i0 = 0
    while i0 < m:
        i1 = int(np.searchsorted(total, total[i0] + chunk, side="right"))
        i1 = min(max(i1 - 1, i0 + 1), m)
        cnt = counts[i0:i1]
        k = int(cnt.sum())
        if k:
            si = np.repeat(np.arange(i0, i1), cnt)
            sj = si + 1 + (np.arange(k) - np.repeat(total[i0:i1] - total[i0], cnt))
            ei, ej = order[si], order[sj]
            keep = (lo[ei, cross] <= hi[ej, cross]) & (lo[ej, cross] <= hi[ei, cross])
            diff = np.abs(ei - ej)
            keep &= (diff != 1) & (diff != m - 1)  # adjacent pairs: handled above
            ei, ej = ei[keep], ej[keep]
            hit = _pairs_intersect(a[ei], b[ei], a[ej], b[ej], tol)
            for x, y in zip(ei[hit], ej[hit], strict=True):
                bad.append((int(min(x, y)), int(max(x, y))))
            if bad and first_only:
                break
        i0 = i1
    return sorted(set(bad))


def simplify_ring(vertices: np.ndarray, tolerance: float) -> np.ndarray:
    """Douglas-Peucker on a closed vertex ring: every dropped vertex is within ``tolerance`` m
    of the kept outline (so the outline moves by at most that much). Keeps vertex 0 and the
    vertex farthest from it; returns the kept vertices in order."""
    v = np.asarray(vertices, dtype=float)
    m = len(v)
    far = int(np.argmax(np.linalg.norm(v - v[0], axis=1)))
    keep = np.zeros(m, dtype=bool)
    keep[0] = keep[far] = True
    ring = np.vstack([v, v[:1]])
    stack = [(0, far), (far, m)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        p = ring[i]
        seg = ring[j] - p
        ll = float(seg @ seg)
        rel = ring[i + 1:j] - p
        if ll > 0.0:
            t = np.minimum(np.maximum(rel @ (seg / ll), 0.0), 1.0)
            rel = rel - t[:, None] * seg
        dist2 = np.einsum("ij,ij->i", rel, rel)  # squared distance to the segment
        k = int(np.argmax(dist2))
        if dist2[k] > tolerance * tolerance:
            idx = i + 1 + k
            keep[idx % m] = True
            stack.extend([(i, idx), (idx, j)])
    return v[keep]


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull vertices (h, 2), counter-clockwise (Andrew's monotone chain)."""
    pts = sorted({(float(x), float(y)) for x, y in np.asarray(points, dtype=float)})
    if len(pts) <= 2:
        return np.array(pts)

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2 and (
                (out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])
            ) <= 0.0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


@dataclass(frozen=True)
class SignedDistance:
    """Signed distances of k points to a polygon (positive inside)."""

    d: np.ndarray  # (k,) m
    normal: np.ndarray  # (k, 2) unit inward normal = d(d)/d(point)
    edge: np.ndarray  # (k,) index of the nearest edge (edge i: vertex i -> i+1)
    foot: np.ndarray  # (k, 2) nearest boundary point, m


@dataclass(frozen=True)
class Polygon:
    """A validated simple polygon: counter-clockwise vertices (m, 2) in m, no closing repeat."""

    vertices: np.ndarray
    area: float  # m^2, > 0
    centroid: np.ndarray  # (2,) area centroid, m

    @classmethod
    def from_points(cls, points: object, tol: float = EPS, max_vertices: int = MAX_VERTICES,
                    simplify_tolerance: float = SIMPLIFY_TOLERANCE) -> Polygon:
        """Validate an outline and build the polygon; raises :class:`PolygonError` with a reason.

        Accepts (m, 2) or (m, 3) (z ignored) vertex lists, either orientation, with or without a
        repeated closing vertex. Consecutive duplicates (within ``tol`` m) are merged. An outline
        of more than ``max_vertices`` vertices is validated as given, then simplified
        (:func:`simplify_ring`, ``simplify_tolerance`` m, so the outline moves by at most that)
        and the result validated again; still more than ``max_vertices`` (or more than
        ``HARD_MAX_VERTICES`` given) is refused. Validation is O(m log m) in practice
        (:func:`self_intersections`).
        """
        try:
            v = np.asarray(points, dtype=float)
        except (TypeError, ValueError) as exc:
            raise PolygonError(f"vertices are not numbers: {exc}") from exc
        if v.ndim != 2 or v.shape[1] not in (2, 3):
            if v.size == 0 or (v.ndim == 2 and v.shape[0] == 0):
                raise PolygonError("needs at least 3 vertices, got 0")
            raise PolygonError(f"vertices must be an (m, 2) array, got shape {v.shape}")
        v = v[:, :2]
        if len(v) > HARD_MAX_VERTICES:
            raise PolygonError(f"outline has {len(v)} vertices; at most {HARD_MAX_VERTICES} "
                               "are accepted")
        if len(v) < 3:
            raise PolygonError(f"needs at least 3 vertices, got {len(v)}")
        if not np.all(np.isfinite(v)):
            raise PolygonError("vertices contain NaN or infinite coordinates")
        step = np.linalg.norm(np.diff(v, axis=0), axis=1)
        v = v[np.concatenate([[True], step > tol])]
        if len(v) > 1 and np.linalg.norm(v[-1] - v[0]) <= tol:
            v = v[:-1]
        if len(v) < 3:
            raise PolygonError(f"needs at least 3 distinct vertices, got {len(v)}")
        area, centroid = shoelace(v)
        scale = float(np.ptp(v, axis=0).max())
        if abs(area) <= max(1e-12, 1e-9 * scale * scale):
            raise PolygonError(f"outline has zero area ({area:.3g} m^2)")
        if area < 0.0:
            v = v[::-1].copy()
            area = -area
        bad = self_intersections(v, tol, first_only=True)
        if bad:
            i, j = bad[0]
            raise PolygonError(f"outline is self-intersecting (edges {i} and {j} touch or cross)")
        if len(v) > max_vertices:
            given = len(v)
            v = simplify_ring(v, simplify_tolerance)
            if len(v) > max_vertices:
                raise PolygonError(
                    f"outline has {given} vertices; simplified within "
                    f"{simplify_tolerance * 1e3:g} mm it still has {len(v)} (max {max_vertices})")
            if self_intersections(v, tol, first_only=True):
                raise PolygonError(
                    f"outline of {given} vertices self-intersects once simplified within "
                    f"{simplify_tolerance * 1e3:g} mm (features narrower than that)")
            area, centroid = shoelace(v)
        return cls(vertices=v, area=float(area), centroid=np.asarray(centroid, dtype=float))

    # ---------------------------------------------------------------- queries
    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Edge start points (m, 2) and edge vectors (m, 2)."""
        a = self.vertices
        return a, np.roll(a, -1, axis=0) - a

    def inward_normals(self) -> np.ndarray:
        """Unit inward normal of every edge (m, 2) (left of a counter-clockwise edge)."""
        _, e = self.edges
        n = np.stack([-e[:, 1], e[:, 0]], axis=1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Even-odd point-in-polygon test (k,) bool (boundary points: either)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        a = self.vertices
        b = np.roll(a, -1, axis=0)
        px, py = p[:, 0:1], p[:, 1:2]
        straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
                b[None, :, 1] - a[None, :, 1])
        hits = straddle & (px < x_cross)
        return (hits.sum(axis=1) % 2) == 1

    def signed_distance(self, points: np.ndarray) -> SignedDistance:
        """Signed distance (m, positive inside) of points (k, 2) with inward normals (gradients)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        a, e = self.edges
        ee = np.einsum("ij,ij->i", e, e)
        rel = p[:, None, :] - a[None, :, :]  # (k, m, 2)
        t = np.clip(np.einsum("kmj,mj->km", rel, e) / ee[None, :], 0.0, 1.0)
        foot_all = a[None] + t[..., None] * e[None]
        dist_all = np.linalg.norm(p[:, None, :] - foot_all, axis=2)
        idx = np.argmin(dist_all, axis=1)
        k = np.arange(len(p))
        dist = dist_all[k, idx]
        foot = foot_all[k, idx]
        sign = np.where(self.contains(p), 1.0, -1.0)
        edge_n = self.inward_normals()[idx]
        t_near = t[k, idx]
        on_vertex = ((t_near <= 0.0) | (t_near >= 1.0)) & (dist > 1e-12)
        away = (p - foot) / np.maximum(dist, 1e-300)[:, None]
        normal = np.where(on_vertex[:, None], sign[:, None] * away, edge_n)
        return SignedDistance(d=sign * dist, normal=normal, edge=idx, foot=foot)

    def inradius(self, samples: int = 40, rounds: int = 6) -> tuple[float, np.ndarray]:
        """Largest inscribed circle, approximately: (radius m, centre (2,)) by grid refinement.

        A grid over the bounding box, then ``rounds`` finer grids around the best point; the
        radius is a lower bound on the true one, within a few 1e-4 of the box size.
        """
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        best_r, best_c = -np.inf, self.centroid
        half = 0.5 * (hi - lo)
        centre = 0.5 * (lo + hi)
        for _ in range(rounds + 1):
            xs = np.linspace(centre[0] - half[0], centre[0] + half[0], samples)
            ys = np.linspace(centre[1] - half[1], centre[1] + half[1], samples)
            grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
            d = self.signed_distance(grid).d
            i = int(np.argmax(d))
            if d[i] > best_r:
                best_r, best_c = float(d[i]), grid[i]
            centre = best_c
            half = half * 4.0 / samples
        return best_r, np.asarray(best_c)

    def thinner_than(self, depth: float, levels: int = 7, max_cells: int = 20000) -> bool:
        """True only when certainly no point lies ``depth`` m or more inside (branch and bound).

        Cells of a grid over the bounding box, each bounded by its centre's signed distance plus
        its half diagonal (the signed distance is 1-Lipschitz); cells that could hold such a
        point are split in four, ``levels`` times. False as soon as a centre is that deep, or
        when undecided (too many cells or levels): a certain answer, not an estimate.
        """
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        n = 16
        size = (hi - lo) / n
        ij = np.stack(np.meshgrid(np.arange(n), np.arange(n)), axis=-1).reshape(-1, 2)
        centres = lo + (ij + 0.5) * size
        for _ in range(levels):
            d = self.signed_distance(centres).d
            if np.any(d >= depth):
                return False
            half = 0.5 * float(np.hypot(*size))
            centres = centres[d + half >= depth]
            if len(centres) == 0:
                return True
            if 4 * len(centres) > max_cells:
                return False
            size = 0.5 * size
            offs = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]]) * 0.5 * size
            centres = (centres[:, None, :] + offs[None]).reshape(-1, 2)
        return False

    def principal_axis(self) -> float:
        """Heading (rad, in [0, pi)) of the outline's long principal axis (area moments)."""
        v = self.vertices - self.centroid
        w = np.roll(v, -1, axis=0)
        c = _cross(v, w)
        ixx = float(((v[:, 1] ** 2 + v[:, 1] * w[:, 1] + w[:, 1] ** 2) * c).sum()) / 12.0
        iyy = float(((v[:, 0] ** 2 + v[:, 0] * w[:, 0] + w[:, 0] ** 2) * c).sum()) / 12.0
        ixy = float(((v[:, 0] * w[:, 1] + 2 * v[:, 0] * v[:, 1] + 2 * w[:, 0] * w[:, 1]
                      + w[:, 0] * v[:, 1]) * c).sum()) / 24.0
        # Second moments of x (iyy) and y (ixx): the long axis maximises the spread.
        return float(0.5 * np.arctan2(2.0 * ixy, iyy - ixx)) % np.pi

    def diameter(self) -> float:
        """Largest distance between two vertices, m."""
        v = self.vertices
        return float(np.max(np.linalg.norm(v[:, None] - v[None], axis=2)))

    def hull_width(self) -> float:
        """Minimum width of the convex hull (smallest strip holding the polygon), m."""
        h = convex_hull(self.vertices)
        e = np.roll(h, -1, axis=0) - h
        n = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.linalg.norm(e, axis=1, keepdims=True)
        extent = (h @ n.T)  # (h, edges)
        return float(np.min(extent.max(axis=0) - extent.min(axis=0)))


def points_from_flat(values: object) -> np.ndarray:
    """[x0, y0, x1, y1, ...] (m) to an (m, 2) array; raises PolygonError on an odd length."""
    v = np.asarray(values, dtype=float).reshape(-1)
    if v.size % 2:
        raise PolygonError(f"a flat vertex list needs an even number of values, got {v.size}")
    return v.reshape(-1, 2)
