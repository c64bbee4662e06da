"""Polygon geometry: validation, masks, areas, Jaccard index.  Pure functions on numpy arrays.

Polygons are ``(N, 2)`` float arrays of ``(x, y)`` pixel coordinates, vertices in order.
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

#: fillPoly's fixed-point shift: polygons are rasterised with 1/16 px vertex precision.
_SHIFT = 4


class PolygonError(ValueError):
    """A polygon that cannot be an active constraint; the message says why, in one line."""


def as_polygon(points: Sequence[Sequence[float]]) -> np.ndarray:
    """Converts a list of ``[x, y]`` to an ``(N, 2)`` float64 array, checking only the shape."""
    try:
        poly = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise PolygonError("polygon must be a list of [x, y] number pairs") from None
    if poly.ndim != 2 or poly.shape[1] != 2:
        raise PolygonError("polygon must be a list of [x, y] number pairs")
    return poly


def signed_area(poly: np.ndarray) -> float:
    """Shoelace area, positive for counter-clockwise vertices (in x-right, y-up axes)."""
    x, y = poly[:, 0], poly[:, 1]
    # the next vertex's coordinates by concatenating two slices: what np.roll(., -1) gives, at a
    # quarter of its cost (it is taken ten times a tracked frame)
    return float(np.dot(x, np.concatenate((y[1:], y[:1]))) - np.dot(y, np.concatenate((x[1:], x[:1])))) / 2.0


def polygon_area(poly: np.ndarray) -> float:
    """Unsigned shoelace area."""
    return abs(signed_area(poly))


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid of a simple polygon (the vertex mean for a degenerate one)."""
    x, y = poly[:, 0], poly[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    a = cross.sum() / 2.0
    if abs(a) < 1e-9:
        return poly.mean(axis=0)
    cx = ((x + np.roll(x, -1)) * cross).sum() / (6.0 * a)
    cy = ((y + np.roll(y, -1)) * cross).sum() / (6.0 * a)
    return np.array([cx, cy])


def _segments_cross(p1, p2, q1, q2) -> bool:
    """Proper or touching intersection of segments p1p2 and q1q2."""

    def orient(a, b, c):
        v = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        return 0 if abs(v) < 1e-12 else (1 if v > 0 else -1)

    def on_segment(a, b, c):
        return (min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12
                and min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12)

    o1, o2 = orient(p1, p2, q1), orient(p1, p2, q2)
    o3, o4 = orient(q1, q2, p1), orient(q1, q2, p2)
    if o1 != o2 and o3 != o4:
        return True
    return ((o1 == 0 and on_segment(p1, p2, q1)) or (o2 == 0 and on_segment(p1, p2, q2))
            or (o3 == 0 and on_segment(q1, q2, p1)) or (o4 == 0 and on_segment(q1, q2, p2)))


@functools.lru_cache(maxsize=16)
def _non_adjacent_pairs(n: int) -> np.ndarray:
    """(n, n) bool, read-only: the pairs (i, j) of a closed polygon's edges that are not neighbours,
    each once (j >= i + 2, and not the first edge with the closing one)."""
    pairs = np.triu(np.ones((n, n), bool), k=2)
    pairs[0, n - 1] = False
    pairs.flags.writeable = False
    return pairs


def is_self_intersecting(poly: np.ndarray) -> bool:
    """True when two non-adjacent edges of the closed polygon meet (cross or touch).

    Every pair of edges at once, in numpy (the test of :func:`_segments_cross`, vectorized): the
    pair-by-pair loop took 0.2-0.7 s for 256 vertices on the 2-core machine, while holding the GIL
    of the tracker node that checks a polygon from the service."""
    poly = np.asarray(poly, dtype=np.float64)
    n = len(poly)
    if n < 4:
        return False  # a triangle's edges are all adjacent
    start, end = poly, np.roll(poly, -1, axis=0)
    # only edges whose bounding boxes overlap can meet: for a drawn outline, a few pairs of the
    # N^2, found on the N x N table of overlaps (faster than listing every pair: the tracker checks
    # a 96-vertex AC on every frame)
    lo, hi = np.minimum(start, end) - 1e-12, np.maximum(start, end) + 1e-12
    near = ((lo[:, None, 0] <= hi[None, :, 0]) & (lo[None, :, 0] <= hi[:, None, 0])
            & (lo[:, None, 1] <= hi[None, :, 1]) & (lo[None, :, 1] <= hi[:, None, 1]))
    i, j = np.nonzero(near & _non_adjacent_pairs(n))
    p1, p2, q1, q2 = start[i], end[i], start[j], end[j]

    def orient(a, b, c):
        v = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        return np.where(np.abs(v) < 1e-12, 0, np.sign(v))

    def on_segment(a, b, c):
        lo, hi = np.minimum(a, b) - 1e-12, np.maximum(a, b) + 1e-12
        return np.all((lo <= c) & (c <= hi), axis=1)

    o1, o2, o3, o4 = orient(p1, p2, q1), orient(p1, p2, q2), orient(q1, q2, p1), orient(q1, q2, p2)
    meet = ((o1 != o2) & (o3 != o4)) \
        | ((o1 == 0) & on_segment(p1, p2, q1)) | ((o2 == 0) & on_segment(p1, p2, q2)) \
        | ((o3 == 0) & on_segment(q1, q2, p1)) | ((o4 == 0) & on_segment(q1, q2, p2))
    return bool(meet.any())


def validate_polygon(points, frame_size: Tuple[int, int], max_vertices: int = 1000) -> np.ndarray:
    """Checks that ``points`` can be an active constraint on a frame of ``(width, height)``.

    Returns the polygon as an ``(N, 2)`` array; raises :class:`PolygonError` naming the problem:
    fewer than 3 vertices, too many, non-finite coordinates, a vertex outside the frame,
    self-intersection or zero area.  Consecutive duplicate vertices (a double click) are dropped
    first.  Cheap checks come before expensive ones: too many vertices (counted as given, before
    any conversion: a million of them are refused at once) first, self-intersection (O(N^2)) last.
    """
    if not isinstance(points, (str, bytes)) and hasattr(points, "__len__") and len(points) > max_vertices:
        raise PolygonError(f"polygon has {len(points)} vertices; at most {max_vertices} are accepted")
    poly = as_polygon(points)
    if not np.all(np.isfinite(poly)):
        raise PolygonError("polygon has non-finite coordinates")
    keep = np.any(np.abs(poly - np.roll(poly, 1, axis=0)) > 1e-9, axis=1) if len(poly) > 1 else [True]
    poly = poly[np.asarray(keep, dtype=bool)]
    if len(poly) < 3:
        raise PolygonError(f"polygon needs at least 3 distinct vertices, got {len(poly)}")
    if len(poly) > max_vertices:
        raise PolygonError(f"polygon has {len(poly)} vertices; at most {max_vertices} are accepted")
    width, height = frame_size
    outside = (poly[:, 0] < 0) | (poly[:, 1] < 0) | (poly[:, 0] > width - 1) | (poly[:, 1] > height - 1)
    if outside.any():
        x, y = poly[np.argmax(outside)]
        raise PolygonError(
            f"polygon vertex ({x:g}, {y:g}) lies outside the {width}x{height} frame")
    if polygon_area(poly) < 1.0:
        # a bow-tie's two halves cancel in the signed area: name the crossing, not the symptom
        raise PolygonError("polygon is self-intersecting" if is_self_intersecting(poly)
                           else "polygon has zero area")
    if is_self_intersecting(poly):
        raise PolygonError("polygon is self-intersecting")
    return poly


def polygon_mask(poly: np.ndarray, shape: Tuple[int, int]) -> np.ndarray:
    """A uint8 mask (0/255) of ``shape = (height, width)`` with the polygon filled."""
    mask = np.zeros(shape, np.uint8)
    pts = np.round(np.asarray(poly) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(mask, [pts], 255, lineType=cv2.LINE_8, shift=_SHIFT)
    return mask


def in_view_fraction(poly: np.ndarray, size: Tuple[int, int]) -> float:
    """The share of ``poly``'s area inside a ``size`` = (width, height) image: 1.0 when it lies
    wholly inside (no raster needed, the common case), else its raster's pixel count over its
    area; 0.0 for a polygon without area."""
    pts = np.asarray(poly, np.float64).reshape(-1, 2)
    w, h = size
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if lo[0] >= 0 and lo[1] >= 0 and hi[0] <= w - 1 and hi[1] <= h - 1:
        return 1.0
    area = polygon_area(pts)
    if area <= 0:
        return 0.0
    return cv2.countNonZero(polygon_mask(pts, (h, w))) / area


def mask_jaccard(a: np.ndarray, b: np.ndarray) -> float:
    """Jaccard index |a and b| / |a or b| of two boolean-like masks (1.0 when both are empty)."""
    a, b = a > 0, b > 0
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def polygon_jaccard(p: np.ndarray, q: np.ndarray) -> float:
    """Jaccard index of two polygons, rasterised together on their joint bounding box."""
    both = np.vstack([p, q])
    origin = np.floor(both.min(axis=0)) - 1
    size = np.ceil(both.max(axis=0) - origin).astype(int) + 2
    shape = (int(size[1]), int(size[0]))
    return mask_jaccard(polygon_mask(p - origin, shape), polygon_mask(q - origin, shape))


def transform_points(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Applies the 3x3 homography ``h`` to ``(N, 2)`` points."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 1, 2)
    return cv2.perspectiveTransform(pts, h).reshape(-1, 2)


def largest_contour(mask: np.ndarray, epsilon: float = 1.0) -> Optional[np.ndarray]:
    """The outer contour of the largest blob of ``mask`` as a simplified polygon, or None."""
    contours, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    best = max(contours, key=cv2.contourArea)
    approx = cv2.approxPolyDP(best, epsilon, True).reshape(-1, 2).astype(np.float64)
    return approx if len(approx) >= 3 else None


def is_plausible_quad_warp(h: np.ndarray, poly: np.ndarray, max_area_change: float,
                           allow_horizon_in_view: bool = False,
                           min_horizon_distance: float = 0.0) -> bool:
    """Rejects homographies that fold, flip or blow up the polygon (RANSAC can return them), and,
    unless ``allow_horizon_in_view``, those whose horizon (the line sent to infinity) passes
    between the image origin and the polygon: so strongly projective a warp is not followed
    (measured both ways on the real-texture scenes, docs/results.md, 17 Dec 2026). With
    ``allow_horizon_in_view``, the horizon may cross the view but must be at least
    ``min_horizon_distance`` times the polygon's size (square root of its area) from each of its
    vertices: that bound does not depend on where the image origin happens to be (24 Dec 2026)."""
    if h is None or not np.all(np.isfinite(h)):
        return False
    denom = h[2, 0] * poly[:, 0] + h[2, 1] * poly[:, 1] + h[2, 2]
    # every vertex must stay on one side of the horizon (no fold-over): the image origin's side
    # (h[2, 2]), or, when a horizon in view is allowed, whichever side the AC is on (h and -h are
    # one homography)
    side = np.median(denom) if allow_horizon_in_view else h[2, 2]
    if abs(side) < 1e-12 or np.any(denom / side <= 1e-3):
        return False
    if allow_horizon_in_view and min_horizon_distance > 0 and (h[2, 0] or h[2, 1]):
        # |denom| / |(h20, h21)| is a vertex's distance from the horizon
        nearest = np.abs(denom).min() / np.hypot(h[2, 0], h[2, 1])
        if nearest < min_horizon_distance * np.sqrt(max(polygon_area(poly), 0.0)):
            return False
    moved = transform_points(h, poly)
    a0, a1 = polygon_area(poly), polygon_area(moved)
    if a0 <= 0 or not (1.0 / max_area_change <= a1 / a0 <= max_area_change):
        return False
    # orientation must be preserved (no mirror image)
    return signed_area(poly) * signed_area(moved) > 0


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` in float64 by OpenCV's single-threaded GEMM.  numpy's goes to OpenBLAS, whose
    second thread the shared 2-core machine often has not scheduled: products of a few hundred
    thousand flops then waited milliseconds (a fit took 20 ms of wall clock for 3 ms of CPU)."""
    return cv2.gemm(np.ascontiguousarray(a, np.float64), np.ascontiguousarray(b, np.float64), 1.0, None, 0.0)


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, N) squared distances between the rows of ``a`` (M, 2) and ``b`` (N, 2), in float64, by
    |a|^2 + |b|^2 - 2 a.b (a tenth of the time of broadcasting the differences); never negative."""
    a = np.asarray(a, np.float64).reshape(-1, 2)
    b = np.asarray(b, np.float64).reshape(-1, 2)
    d2 = (a * a).sum(axis=1)[:, None] + (b * b).sum(axis=1)[None, :] - 2.0 * matmul(a, b.T)
    return np.maximum(d2, 0.0)
