"""Re-initialization: finding the active constraint (AC) again from the model buffer (thesis 4.6).

Steps: features of the whole current frame; brute-force matching of every template, all matches
accumulated; DBSCAN on the matched frame points; the largest cluster; then either

* ``chan_vese`` (the thesis): duplicate points removed, convex hull as the initial mask,
  morphological Chan-Vese on the HSV hue channel, opening, erosion, and the reliability index =
  Jaccard(mask after opening, mask after erosion); the final contour is the new AC; or
* ``homography`` (softtrack's realtime default): the template with the most RANSAC inliers among
  the cluster's matches maps its own AC polygon into the frame; the reliability index is that
  template's inlier fraction.  The AC keeps the shape the surgeon drew.

Everything here is a pure function of its inputs (thread-safe given its own detector), so the
tracker can run it in a background worker.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

from softtrack import geometry
from softtrack.config import TrackerConfig
from softtrack.features import FeatureSet, norm_type
from softtrack.model_buffer import Template
from softtrack.preprocess import Processed


@dataclass
class TemplateMatches:
    template: Template
    template_points: np.ndarray  #: (M, 2) in the template's frame
    frame_points: np.ndarray  #: (M, 2) in the current frame
    frame_indices: np.ndarray  #: (M,) index of the matched frame feature


@dataclass
class ReinitOutcome:
    polygon: Optional[np.ndarray]  #: new AC in processed pixels, None when not found / rejected
    reliability: float  #: the reliability index (0 when nothing was found)
    reason: str  #: "ok" or why it failed, for logs and tests
    tracker_points: Optional[np.ndarray] = None  #: frame features inside the new AC (processed px)
    tracker_features: Optional[FeatureSet] = None
    mask: Optional[np.ndarray] = None  #: final AC mask (processed frame)
    cluster_points: Optional[np.ndarray] = None
    template: Optional[Template] = None  #: the buffer template made from an accepted outcome
    ms: float = 0.0  #: wall time of the whole re-initialization (detection to hand-over)
    frame: int = -1  #: the frame it was computed on
    #: re-finds between the surgeon's drawing and this AC: one more than the template(s) it came from
    hops: int = 0

    @property
    def accepted(self) -> bool:
        return self.polygon is not None


def match_templates(templates: Sequence[Template], frame: FeatureSet, config: TrackerConfig
                    ) -> List[TemplateMatches]:
    """Brute-force k-NN matching of each template against the frame, with Lowe's ratio test."""
    out = []
    if len(frame) < 2:
        return out
    matcher = cv2.BFMatcher(norm_type(config))
    for t in templates:
        if t.n_features == 0:
            continue
        knn = matcher.knnMatch(t.features.descriptors, frame.descriptors, k=2)
        q, r = [], []
        for pair in knn:
            if len(pair) == 2 and pair[0].distance <= config.match_ratio * pair[1].distance:
                q.append(pair[0].queryIdx)
                r.append(pair[0].trainIdx)
            elif len(pair) == 1:
                q.append(pair[0].queryIdx)
                r.append(pair[0].trainIdx)
        if q:
            q, r = np.array(q), np.array(r)
            out.append(TemplateMatches(t, t.features.points[q], frame.points[r], r))
    return out


def dbscan_parameters(frame_size: Tuple[int, int], ac_area: float, n_templates: int,
                      config: TrackerConfig) -> Tuple[float, int]:
    """DBSCAN radius and min points, scaled from the thesis's values at 640x360.

    The radius grows with the frame diagonal and with the AC's linear size; the minimum number of
    points grows with the AC's area and with the number of templates that contribute matches (the
    thesis's 35 points assume a full buffer of 13).
    """
    w, h = frame_size
    diag = float(np.hypot(w, h))
    size_ratio = max(ac_area, 1.0) / config.dbscan_reference_area
    eps = config.dbscan_eps * diag / config.dbscan_reference_diagonal * float(
        np.clip(np.sqrt(size_ratio), 0.5, 2.0))
    fill = max(1, n_templates) / 13.0
    min_samples = int(round(config.dbscan_min_samples * float(np.clip(size_ratio, 0.25, 2.0)) * fill))
    return eps, max(config.dbscan_min_samples_floor, min_samples)


def largest_cluster(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """Boolean mask of the points in DBSCAN's largest cluster (all False when there is none)."""
    if len(points) < min_samples:
        return np.zeros(len(points), bool)
    from sklearn.cluster import DBSCAN  # scikit-learn takes ~1-2 s to import: paid on first use, not at node start

    labels = DBSCAN(eps=eps, min_samples=min_samples).fit_predict(points)
    valid = labels[labels >= 0]
    if len(valid) == 0:
        return np.zeros(len(points), bool)
    return labels == np.bincount(valid).argmax()


def hue_channel(color: np.ndarray) -> np.ndarray:
    """HSV hue in [0, 1], rotated by half a turn so that red tissue (hue near 0 and near 1) does
    not straddle the wrap-around: otherwise one organ splits into two opposite hue classes."""
    hue = cv2.cvtColor(color, cv2.COLOR_BGR2HSV_FULL)[:, :, 0].astype(np.float32)
    return ((hue + 128.0) % 256.0) / 255.0


def disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def chan_vese_mask(hue: np.ndarray, init_mask: np.ndarray, config: TrackerConfig) -> np.ndarray:
    """Morphological Chan-Vese on ``hue`` from ``init_mask``, run on the mask's neighbourhood only."""
    from skimage.segmentation import morphological_chan_vese  # import cost paid on first use

    ys, xs = np.nonzero(init_mask)
    h, w = hue.shape
    mx = int((xs.max() - xs.min() + 1) * config.chan_vese_margin) + 2
    my = int((ys.max() - ys.min() + 1) * config.chan_vese_margin) + 2
    x0, x1 = max(0, xs.min() - mx), min(w, xs.max() + mx + 1)
    y0, y1 = max(0, ys.min() - my), min(h, ys.max() + my + 1)
    level = morphological_chan_vese(
        hue[y0:y1, x0:x1], config.chan_vese_iterations, init_level_set=(init_mask[y0:y1, x0:x1] > 0),
        smoothing=config.chan_vese_smoothing, lambda1=config.chan_vese_lambda1,
        lambda2=config.chan_vese_lambda2)
    out = np.zeros_like(init_mask)
    out[y0:y1, x0:x1] = level.astype(np.uint8) * 255
    return out


def keep_largest_component(mask: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats((mask > 0).astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return np.where(labels == best, 255, 0).astype(np.uint8)


def refine_and_score(mask: np.ndarray, config: TrackerConfig) -> Tuple[np.ndarray, float]:
    """Opening, largest component, erosion; reliability = Jaccard(opened, eroded)."""
    opened = keep_largest_component(cv2.morphologyEx(mask, cv2.MORPH_OPEN, disk(config.opening_radius)))
    eroded = cv2.erode(opened, disk(config.erosion_radius))
    if not eroded.any():
        return eroded, 0.0
    return eroded, geometry.mask_jaccard(opened, eroded)


def features_inside(frame: FeatureSet, polygon: np.ndarray, shape: Tuple[int, int]) -> FeatureSet:
    """The frame features whose point lies inside ``polygon``."""
    if len(frame) == 0:
        return frame
    mask = geometry.polygon_mask(polygon, shape)
    xi = np.clip(np.round(frame.points[:, 0]).astype(int), 0, shape[1] - 1)
    yi = np.clip(np.round(frame.points[:, 1]).astype(int), 0, shape[0] - 1)
    keep = mask[yi, xi] > 0
    desc = None if frame.descriptors is None else frame.descriptors[keep]
    return FeatureSet(frame.points[keep], frame.responses[keep], desc)


def _by_homography(matches: List[TemplateMatches], in_cluster: np.ndarray, config: TrackerConfig
                   ) -> Tuple[Optional[np.ndarray], float, str, Optional[Template]]:
    """The polygon of the best template among the cluster's matches, mapped into the frame by its
    RANSAC homography; its inlier fraction; "ok" or why not; that template.

    The best template has the most inliers, unless one fewer re-finds from the surgeon's drawing
    has at least ``fewer_hops_inlier_share`` of that count: its polygon carries fewer re-finds'
    errors (the surgeon's own, none)."""
    candidates = []  # (hops, inliers, polygon, inlier fraction, template)
    reason = "no template had enough matches in the cluster"
    offset = 0
    for m in matches:
        sel = in_cluster[offset:offset + len(m.frame_points)]
        offset += len(m.frame_points)
        if sel.sum() < max(4, config.min_reinit_inliers):
            continue
        src, dst = m.template_points[sel], m.frame_points[sel]
        h, inl = cv2.findHomography(src, dst, cv2.RANSAC, config.reinit_ransac_threshold)
        if h is None:
            continue
        n_in = int(inl.sum())
        if n_in < config.min_reinit_inliers:
            continue
        if not geometry.is_plausible_quad_warp(h, m.template.polygon, config.max_area_change):
            reason = "implausible homography"
            continue
        candidates.append((m.template.hops, n_in, geometry.transform_points(h, m.template.polygon),
                           n_in / float(sel.sum()), m.template))
    if not candidates:
        return None, 0.0, reason, None
    most = max(c[1] for c in candidates)
    close = [c for c in candidates if c[1] >= config.fewer_hops_inlier_share * most]
    _, _, poly, fraction, template = min(close, key=lambda c: (c[0], -c[1]))
    return poly, fraction, "ok", template


def reinitialize(frame: Processed, frame_features: FeatureSet, templates: Sequence[Template],
                 ac_area: float, config: TrackerConfig) -> ReinitOutcome:
    """Looks for the AC in ``frame`` (pre-processed, with ``frame_features`` detected on its
    enhanced edges) using ``templates``; ``ac_area`` is the AC's last known area (processed px²)."""
    matches = match_templates(templates, frame_features, config)
    if not matches:
        return ReinitOutcome(None, 0.0, "no matches")
    pts = np.vstack([m.frame_points for m in matches]).astype(np.float64)
    eps, min_samples = dbscan_parameters(frame.size, ac_area, len(templates), config)
    in_cluster = largest_cluster(pts, eps, min_samples)
    if not in_cluster.any():
        return ReinitOutcome(None, 0.0, f"no DBSCAN cluster ({len(pts)} matches, eps {eps:.1f}, "
                                        f"min points {min_samples})")
    cluster = np.unique(pts[in_cluster], axis=0)
    shape = frame.gray.shape

    if config.reinit_method == "homography":
        poly, reliability, reason, source = _by_homography(matches, in_cluster, config)
        if poly is None:
            return ReinitOutcome(None, 0.0, reason, cluster_points=cluster)
        mask = geometry.polygon_mask(poly, shape)
        hops = source.hops + 1
    else:
        # the hull pools every template's matches in the cluster: as far as the farthest of them
        offsets = np.cumsum([0] + [len(m.frame_points) for m in matches])
        hops = 1 + max(m.template.hops for m, a, b in zip(matches, offsets[:-1], offsets[1:])
                       if in_cluster[a:b].any())
        if len(cluster) < 3:
            return ReinitOutcome(None, 0.0, "cluster too small for a hull", cluster_points=cluster)
        hull = cv2.convexHull(cluster.astype(np.float32)).reshape(-1, 2)
        hull_mask = geometry.polygon_mask(hull, shape)
        if not hull_mask.any():
            return ReinitOutcome(None, 0.0, "degenerate hull", cluster_points=cluster)
        segmented = chan_vese_mask(hue_channel(frame.color), hull_mask, config)
        mask, reliability = refine_and_score(segmented, config)
        poly = geometry.largest_contour(mask)
        if poly is None:
            return ReinitOutcome(None, 0.0, "Chan-Vese left no region", cluster_points=cluster)

    if reliability < config.reliability_accept:
        return ReinitOutcome(None, reliability, f"reliability {reliability:.2f} below "
                             f"{config.reliability_accept}", mask=mask, cluster_points=cluster)
    inside = features_inside(frame_features, poly, shape)
    if len(inside) < config.min_trackers:
        return ReinitOutcome(None, reliability, f"only {len(inside)} features inside the new AC",
                             mask=mask, cluster_points=cluster)
    return ReinitOutcome(poly, reliability, "ok", tracker_points=inside.points,
                         tracker_features=inside, mask=mask, cluster_points=cluster, hops=hops)
