"""How the active constraint (AC) moves from its reference frame to the current frame.

The tracker's step is "track points -> fit motion -> move polygon -> check": :func:`fit` turns
the trackers' positions in the reference frame (where the AC was drawn or re-found) and in the
current frame into a :class:`Motion`; :meth:`Motion.move_polygon` moves the AC with it; and
:func:`is_fold_free` says whether the moved AC may be claimed.

Models (``TrackerConfig.motion_model``):

* ``"homography"``: one RANSAC homography of all trackers (the thesis).  Tissue that deforms is
  followed only as far as one plane's motion can: on locally deforming tissue a tight RANSAC
  threshold fits a locally rigid subset of the trackers and skews the whole polygon.
* ``"mls"`` and ``"tps"``: the homography stays as the robust rigid prior, and a smooth residual
  displacement field on top of it lets the polygon's vertices follow the tissue's local motion:
  moving least squares with affine local maps (Schaefer, McPhail & Warren 2006) or a regularised
  thin-plate spline (as in Richa et al.'s beating-heart tracking).  Only trackers whose residual
  agrees with their neighbours' vote, and no residual may exceed ``deform_max_residual`` of the
  AC's size, so a few outlier tracks cannot drag or fold the polygon; a fit that folds anyway is
  refused by :func:`is_fold_free`.

All coordinates are pixels of the processed frame.  Pure functions and immutable objects: nothing
here holds state between frames.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np
from scipy.spatial import cKDTree

from softtrack import geometry
from softtrack.config import MOTION_MODELS  # noqa: F401  (re-exported: config holds the one list)

DEFORMABLE_MODELS = ("mls", "tps")
__all__ = ["MOTION_MODELS", "DEFORMABLE_MODELS", "Motion", "DeformableMotion", "fit", "better_prior",
           "is_fold_free", "is_simple", "densify", "locally_consistent"]

#: neighbours a tracker's residual is compared with (it must agree with half of them to vote)
_NEIGHBOURS = 8
#: how much more two trackers' residuals may differ per px between them (tissue strain): more
#: than the scenes' strongest compression (tools/eval_motion_model.py), less than a slip
_MAX_STRAIN = 0.5
#: the field is interpolated from at most this many of the voting trackers (evenly picked: they
#: are spread over the AC), which bounds the spline's solve and every evaluation of the field
_MAX_CONTROL = 64
#: a deformable model moves the AC's outline as at most this many vertices (the drawn ones plus
#: points on its edges), so that a curved deformation of a long edge is followed and the
#: self-intersection check (quadratic in the vertices) stays well under a millisecond
_MAX_VERTICES = 96
#: edges are split no finer than this (processed px)
_MIN_SPACING = 3.0
#: fold check: a grid of this many x this many nodes over the reference AC's bounding box
_FOLD_GRID = 8
#: fixed-point iterations of the inverse map (each shrinks the error by the field's slope, < 0.5)
_INVERSE_ITERATIONS = 6


class Motion:
    """Reference frame -> current frame: the homography ``h`` alone."""

    def __init__(self, h: np.ndarray, inliers: np.ndarray):
        self.h = h  #: 3x3 homography reference -> current (the rigid prior of every model)
        self.inliers = inliers  #: (N,) bool: the trackers that the fit used

    @property
    def deformable(self) -> bool:
        return False

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Maps ``(N, 2)`` reference-frame points into the current frame."""
        return geometry.transform_points(self.h, points)

    def inverse(self, points: np.ndarray) -> np.ndarray:
        """Maps ``(N, 2)`` current-frame points back to the reference frame (a replenished
        tracker's reference position); raises ``numpy.linalg.LinAlgError`` if there is none."""
        return geometry.transform_points(np.linalg.inv(self.h), points)

    def move_polygon(self, ref_polygon: np.ndarray) -> np.ndarray:
        """The AC in the current frame: a homography keeps straight edges straight, so the
        vertices alone are moved."""
        return self.apply(ref_polygon)


class DeformableMotion(Motion):
    """The homography plus a smooth residual displacement, as a function of where the homography
    puts a point: ``x -> H(x) + d(H(x))``.  ``d`` is interpolated from the inlier trackers'
    residuals by ``field`` (a callable ``(M, 2) -> (M, 2)``)."""

    def __init__(self, h: np.ndarray, inliers: np.ndarray, field):
        super().__init__(h, inliers)
        self._field = field

    @property
    def deformable(self) -> bool:
        return True

    def apply(self, points: np.ndarray) -> np.ndarray:
        u = geometry.transform_points(self.h, points)
        return u + self._field(u)

    def inverse(self, points: np.ndarray) -> np.ndarray:
        # solve H(x) + d(H(x)) = c for u = H(x) by the fixed point u = c - d(u): the field's slope
        # is small (the residual is bounded and smooth), so a few iterations reach sub-pixel error
        c = np.asarray(points, np.float64).reshape(-1, 2)
        u = c.copy()
        for _ in range(_INVERSE_ITERATIONS):
            u = c - self._field(u)
        return geometry.transform_points(np.linalg.inv(self.h), u)

    def move_polygon(self, ref_polygon: np.ndarray) -> np.ndarray:
        """The AC in the current frame, its edges split so that the outline bends with the
        tissue (more vertices than drawn, at most ``_MAX_VERTICES``)."""
        return self.apply(densify(ref_polygon))


def fit(ref_points: np.ndarray, points: np.ndarray, config,
        previous: Optional[np.ndarray] = None) -> Optional[Motion]:
    """The motion of ``config.motion_model`` from the trackers' reference positions to their
    current ones (``(N, 2)`` each), or None when no homography fits (too few or degenerate
    points).  ``config`` is a :class:`~softtrack.config.TrackerConfig`.  ``previous``: the
    homography of the same reference frame in the frame before, kept as the rigid prior instead
    of RANSAC's when at least as many trackers agree with it (``config.ransac_keep_previous``)."""
    ref = np.asarray(ref_points, np.float32).reshape(-1, 2)
    cur = np.asarray(points, np.float32).reshape(-1, 2)
    h, mask = cv2.findHomography(ref, cur, cv2.RANSAC, config.ransac_threshold)
    if h is None:
        return None
    inliers = mask.reshape(-1).astype(bool)
    if previous is not None and config.ransac_keep_previous:
        h, inliers = better_prior(ref, cur, h, inliers, previous, config.ransac_threshold)
    if config.motion_model == "homography":
        return Motion(h, inliers)
    return _fit_deformable(ref, cur, h, inliers, config)


def better_prior(ref: np.ndarray, cur: np.ndarray, h: np.ndarray, inliers: np.ndarray,
                 previous: np.ndarray, threshold: float):
    """(homography, (N,) bool inliers): ``previous`` and the trackers within ``threshold`` px of
    where it puts them, when they are at least as many as ``h``'s ``inliers``; else ``h`` and
    ``inliers``.  Trackers move little from one frame to the next, so the last frame's motion is
    a hypothesis as good as any that RANSAC draws, and on deforming tissue, where several locally
    rigid subsets are about as large, it keeps the prior from jumping between them."""
    previous = np.asarray(previous, np.float64)
    if previous.shape != (3, 3) or not np.all(np.isfinite(previous)):
        return h, inliers
    with np.errstate(all="ignore"):  # a point sent to infinity is no inlier
        agree = np.linalg.norm(geometry.transform_points(previous, ref) - cur, axis=1) <= threshold
    if agree.sum() >= inliers.sum():
        return previous, agree
    return h, inliers


def _fit_deformable(ref, cur, h0, ransac_inliers, config) -> Motion:
    """The residual field on top of a homography refitted to the trackers that agree with their
    neighbours; the RANSAC homography alone when too few do."""
    scale = np.sqrt(max(_hull_area(ref), 1.0))  # the AC's size, for the bounds below
    max_residual = config.deform_max_residual * scale
    agree = locally_consistent(ref, cur - geometry.transform_points(h0, ref).astype(np.float32),
                               config.ransac_threshold, max_residual)
    if agree.sum() < max(config.min_homography_points, 4):
        return Motion(h0, ransac_inliers)
    # the RANSAC homography may be the motion of a locally rigid part of the AC (the issue's
    # ballooning polygon): as the prior, the least-squares homography of every consistent tracker
    h, _ = cv2.findHomography(ref[agree], cur[agree], 0)
    if h is None or not np.all(np.isfinite(h)):
        h = h0
    base = geometry.transform_points(h, ref)
    residual = cur - base
    keep = agree & (np.linalg.norm(residual, axis=1) <= max_residual)
    if keep.sum() < max(config.min_homography_points, 4):
        return Motion(h0, ransac_inliers)
    p, r = base[keep], residual[keep].astype(np.float64)
    if len(p) > _MAX_CONTROL:  # a smooth field needs no more: every other one costs time
        pick = np.linspace(0, len(p) - 1, _MAX_CONTROL).round().astype(int)
        p, r = p[pick], r[pick]
    if config.motion_model == "mls":
        field = _mls_field(p, r, config.deform_stiffness * scale)
    else:
        field = _tps_field(p, r, scale, config.deform_stiffness)
    if field is None:  # a degenerate spline (trackers on a line): the homography alone
        return Motion(h0, ransac_inliers)
    return DeformableMotion(h, keep, field)


def locally_consistent(ref: np.ndarray, residual: np.ndarray, threshold: float,
                       max_residual: float) -> np.ndarray:
    """(N,) bool: the trackers that agree with at least half of their ``_NEIGHBOURS`` nearest
    neighbours (reference positions) and whose residual is within ``max_residual`` px of zero.
    Tissue moves smoothly: two trackers ``d`` px apart agree when their residuals differ by at
    most ``threshold + _MAX_STRAIN * d`` px.  A tracker that slipped, or sits on an instrument,
    disagrees with its neighbourhood and must not bend the AC; its neighbours each disagree with
    it alone and still vote."""
    n = len(ref)
    if n < 3:
        return np.zeros(n, bool)
    k = min(_NEIGHBOURS, n - 1)
    nearest, dist = nearest_others(ref, k)
    differ = np.linalg.norm(residual[nearest] - residual[:, None, :], axis=2)
    agree = (differ <= threshold + _MAX_STRAIN * dist).mean(axis=1) >= 0.5
    return agree & (np.linalg.norm(residual, axis=1) <= max_residual)


def nearest_others(points: np.ndarray, k: int):
    """((N, k) indices, (N, k) distances) of each point's ``k`` nearest other points, nearest
    first. A k-d tree: the full distance matrix and its partial sort cost 1-2 ms of every tracked
    frame for 230 trackers, the tree a third of that; the same neighbours."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    n = len(pts)
    dist, idx = cKDTree(pts).query(pts, k + 1)
    # each point finds itself, first, unless another lies at the same place: then drop the farthest
    own = idx == np.arange(n)[:, None]
    own[~own.any(axis=1), -1] = True
    return idx[~own].reshape(n, k), dist[~own].reshape(n, k)


def _mls_field(p: np.ndarray, r: np.ndarray, softening: float):
    """Moving least squares with affine local maps (Schaefer et al. 2006) of the displacement
    ``p -> p + r``, as the field ``u -> d(u)``.  Weights ``1 / (|p - u|^2 + softening^2)``: the
    softening keeps one tracker from dictating the map next to it, and since the affine map is
    fitted to the displacements, far from the trackers the field tends to their weighted affine
    motion, not to a runaway extrapolation."""
    c = p.mean(axis=0)  # centred coordinates: the moments below subtract large products
    p = p - c
    q = p + r
    s2 = softening * softening
    # per-tracker products whose weighted sums are the local moments (one small matrix product
    # per evaluation instead of a weighted outer product per point and tracker)
    pp = np.stack([p[:, 0] * p[:, 0], p[:, 0] * p[:, 1], p[:, 1] * p[:, 1]], axis=1)
    pq = np.stack([p[:, 0] * q[:, 0], p[:, 0] * q[:, 1], p[:, 1] * q[:, 0], p[:, 1] * q[:, 1]], axis=1)
    moments = np.hstack([np.ones((len(p), 1)), p, q, pp, pq])

    def field(u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, np.float64).reshape(-1, 2) - c
        w = 1.0 / (geometry.squared_distances(u, p) + s2)  # (M, N)
        m = geometry.matmul(w, moments)
        m = m[:, 1:] / m[:, :1]
        ps, qs = m[:, 0:2], m[:, 2:4]
        axx = m[:, 4] - ps[:, 0] ** 2
        axy = m[:, 5] - ps[:, 0] * ps[:, 1]
        ayy = m[:, 6] - ps[:, 1] ** 2
        bxx = m[:, 7] - ps[:, 0] * qs[:, 0]
        bxy = m[:, 8] - ps[:, 0] * qs[:, 1]
        byx = m[:, 9] - ps[:, 1] * qs[:, 0]
        byy = m[:, 10] - ps[:, 1] * qs[:, 1]
        # a local map from fewer than three spread trackers is ill-posed: pull it towards a
        # translation by a ridge proportional to the spread (negligible where trackers surround u)
        ridge = 1e-3 * (axx + ayy) + 1e-9
        axx, ayy, bxx, byy = axx + ridge, ayy + ridge, bxx + ridge, byy + ridge
        det = axx * ayy - axy * axy
        # the local affine map M = A^-1 B (2x2, row-vector convention: f(u) = (u - p*) M + q*)
        m00 = (ayy * bxx - axy * byx) / det
        m01 = (ayy * bxy - axy * byy) / det
        m10 = (axx * byx - axy * bxx) / det
        m11 = (axx * byy - axy * bxy) / det
        du = u - ps
        fx = du[:, 0] * m00 + du[:, 1] * m10 + qs[:, 0]
        fy = du[:, 0] * m01 + du[:, 1] * m11 + qs[:, 1]
        return np.stack([fx, fy], axis=1) - u

    return field


def _tps_field(p: np.ndarray, r: np.ndarray, scale: float, smoothing: float):
    """A thin-plate spline of the residuals ``r`` at ``p``, regularised: ``smoothing`` (in units
    of the AC's size squared) trades fitting each tracker exactly against bending the field."""
    c = p.mean(axis=0)
    x = (p - c) / scale
    n = len(x)
    k = _tps_kernel(geometry.squared_distances(x, x))
    system = np.zeros((n + 3, n + 3))
    system[:n, :n] = k + smoothing * np.eye(n)
    system[:n, n] = system[n, :n] = 1.0
    system[:n, n + 1:] = x
    system[n + 1:, :n] = x.T
    rhs = np.zeros((n + 3, 2))
    rhs[:n] = r
    # OpenCV's LU, not numpy's: numpy's LAPACK (OpenBLAS) threads took 60-80 ms for this 150x150
    # system on the shared 2-core machine, OpenCV 0.2 ms
    ok, coef = cv2.solve(system, rhs, flags=cv2.DECOMP_LU)
    if not ok:
        return None
    w, a = coef[:n], coef[n:]

    def field(u: np.ndarray) -> np.ndarray:
        y = (np.asarray(u, np.float64).reshape(-1, 2) - c) / scale
        ky = _tps_kernel(geometry.squared_distances(y, x))
        return geometry.matmul(ky, w) + a[0] + geometry.matmul(y, a[1:])

    return field


def _tps_kernel(d2: np.ndarray) -> np.ndarray:
    """U(r) = r^2 log r, from squared distances (0 at r = 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d2 > 0, 0.5 * d2 * np.log(np.maximum(d2, 1e-300)), 0.0)


def _hull_area(points: np.ndarray) -> float:
    if len(points) < 3:
        return 0.0
    return float(cv2.contourArea(cv2.convexHull(points.astype(np.float32))))


def densify(polygon: np.ndarray, max_vertices: int = _MAX_VERTICES) -> np.ndarray:
    """``polygon`` with its edges split evenly (the drawn vertices kept), into at most
    ``max_vertices`` vertices and no finer than ``_MIN_SPACING`` px; unchanged when it already
    has that many."""
    poly = np.asarray(polygon, np.float64).reshape(-1, 2)
    n = len(poly)
    if n >= max_vertices:
        return poly
    edges = np.roll(poly, -1, axis=0) - poly
    lengths = np.linalg.norm(edges, axis=1)
    spacing = max(lengths.sum() / (max_vertices - n), _MIN_SPACING)
    splits = np.maximum(1, np.floor(lengths / spacing).astype(int))
    # vertex k of edge i is poly[i] + edges[i] * k / splits[i]: all edges at once (a loop over
    # the edges cost 0.5 ms of every tracked frame)
    edge = np.repeat(np.arange(n), splits)
    k = np.arange(len(edge)) - np.repeat(np.cumsum(splits) - splits, splits)
    return poly[edge] + edges[edge] * (k / splits[edge])[:, None]


def is_simple(polygon: np.ndarray) -> bool:
    """Whether no two non-adjacent edges of the closed polygon meet (a triangle: whether it has an
    area)."""
    a = np.asarray(polygon, np.float64).reshape(-1, 2)
    if len(a) < 4:
        return len(a) == 3 and geometry.polygon_area(a) > 0
    return not geometry.is_self_intersecting(a)


def is_fold_free(motion: Motion, ref_polygon: np.ndarray, polygon: np.ndarray) -> bool:
    """Whether the AC moved by ``motion`` (``polygon``, from ``ref_polygon``) may be claimed: a
    simple polygon, of the reference's orientation, from a map that folds nowhere over the AC
    (every triangle of a grid over the reference AC keeps its orientation).  A homography that
    ``geometry.is_plausible_quad_warp`` accepts cannot fold; a deformable field can, when the
    trackers' residuals disagree."""
    if not np.all(np.isfinite(polygon)):
        return False
    if not motion.deformable:
        return True
    if geometry.signed_area(polygon) * geometry.signed_area(ref_polygon) <= 0 or not is_simple(polygon):
        return False
    lo, hi = ref_polygon.min(axis=0), ref_polygon.max(axis=0)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], _FOLD_GRID), np.linspace(lo[1], hi[1], _FOLD_GRID))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    moved = motion.apply(grid).reshape(_FOLD_GRID, _FOLD_GRID, 2)
    grid = grid.reshape(_FOLD_GRID, _FOLD_GRID, 2)

    def turns(g):  # orientation of the two triangles of every grid cell
        o, right, down, diag = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]
        t1 = _cross(right - o, down - o)
        t2 = _cross(down - diag, right - diag)
        return np.concatenate([t1.ravel(), t2.ravel()])

    return bool(np.all(turns(moved) * np.sign(turns(grid)) > 0))


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

