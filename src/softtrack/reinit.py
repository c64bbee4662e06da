"""Re-initialization: finding the active constraint (AC) again from the model buffer (thesis 4.6).

Steps: features of the whole current frame; brute-force matching of every template, all matches
accumulated; DBSCAN on the matched frame points; the largest cluster; then either

* ``chan_vese`` (the thesis): duplicate points removed, convex hull as the initial mask,
  morphological Chan-Vese on the HSV hue channel, opening, erosion, and the reliability index =
  Jaccard(mask after opening, mask after erosion); the final contour is the new AC; or
* ``homography`` (softtrack's realtime default): the template with the most RANSAC inliers among
  the cluster's matches maps its own AC polygon into the frame; the reliability index is that
  template's inlier fraction.  The AC keeps the shape the surgeon drew. In realtime
  (``refind_align_tight``) it is claimed only when it passes the block check below, there or where
  aligning the template's appearance patch from that homography puts it (:func:`place_checked`).

When no template's homography holds (tissue that deformed and moved while the AC was unseen: a
tight threshold refuses the matches, and on a small AC the DBSCAN cluster keeps few of them), the
realtime preset tries :func:`refind_deformed` (``refind_deformable``): a looser similarity of each
template's matches, refined by aligning the template's appearance patch with the frame
(Lucas-Kanade), a deformable motion (``softtrack.motion_model``) of those alignments moving the AC,
and a claim only when the AC so found looks as in the template, block by block: that share of
matching blocks is the reliability index, gated as every other.

Everything here is a pure function of its inputs (thread-safe given its own detector), so the
tracker can run it in a background worker.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

from softtrack import appearance, geometry, motion_model
from softtrack.config import TrackerConfig
from softtrack.features import FeatureSet, norm_type, shi_tomasi_corners
from softtrack.instruments import instrument_masks
from softtrack.model_buffer import Patch, Template
from softtrack.preprocess import Processed


@dataclass
class TemplateMatches:
    template: Template
    template_points: np.ndarray  #: (M, 2) in the template's frame
    frame_points: np.ndarray  #: (M, 2) in the current frame
    frame_indices: np.ndarray  #: (M,) index of the matched frame feature
    #: (M,) Lowe's ratio of each match (nearest / second nearest distance; 0 with one neighbour)
    ratios: Optional[np.ndarray] = None

    def within(self, ratio: float) -> Optional["TemplateMatches"]:
        """The matches whose ratio is at most ``ratio`` (None when none is; all of them when
        their ratios were not kept)."""
        if self.ratios is None:
            return self
        keep = self.ratios <= ratio
        if not keep.any():
            return None
        return TemplateMatches(self.template, self.template_points[keep], self.frame_points[keep],
                               self.frame_indices[keep], self.ratios[keep])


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
    #: how the AC was placed: "homography" (one homography at reinit_ransac_threshold),
    #: "deformed" (refind_deformed) or "chan_vese"; "" when none was
    method: str = ""

    @property
    def accepted(self) -> bool:
        return self.polygon is not None


def match_templates(templates: Sequence[Template], frame: FeatureSet, config: TrackerConfig,
                    ratio: Optional[float] = None) -> List[TemplateMatches]:
    """Brute-force k-NN matching of each template against the frame, with Lowe's ratio test at
    ``ratio`` (default ``config.match_ratio``)."""
    ratio = config.match_ratio if ratio is None else ratio
    out = []
    if len(frame) < 2:
        return out
    matcher = cv2.BFMatcher(norm_type(config))
    for t in templates:
        if t.n_features == 0:
            continue
        knn = matcher.knnMatch(t.features.descriptors, frame.descriptors, k=2)
        q, r, rs = [], [], []
        for pair in knn:
            if len(pair) == 2 and pair[0].distance <= ratio * pair[1].distance:
                q.append(pair[0].queryIdx)
                r.append(pair[0].trainIdx)
                rs.append(pair[0].distance / pair[1].distance if pair[1].distance > 0 else 0.0)
            elif len(pair) == 1:
                q.append(pair[0].queryIdx)
                r.append(pair[0].trainIdx)
                rs.append(0.0)
        if q:
            q, r = np.array(q), np.array(r)
            out.append(TemplateMatches(t, t.features.points[q], frame.points[r], r, np.array(rs)))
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


#: the cells of neighbour_pairs' grid that may hold a point's neighbours, besides its own
_NEIGHBOUR_CELLS = ((0, 1), (1, -1), (1, 0), (1, 1))  # the other four are these from the far side


def neighbour_pairs(points: np.ndarray, eps: float) -> Tuple[np.ndarray, np.ndarray]:
    """Every ordered pair (i, j), i == j included, of ``points`` ((N, 2)) at most ``eps`` apart,
    as two index arrays. The points are binned in cells ``eps`` wide, and only pairs in the same or
    adjacent cells are measured. tools/bench_dbscan.py (22 Dec 2026, host reference 3.1 ms): 938
    matches like those of a re-initialization in `softtrack bench` (800 around the AC, the rest
    anywhere) 8.1 ms for the whole dbscan, scikit-learn's 5.2 ms; 2000 points spread over the frame
    2.1 ms, scikit-learn's 6.0 ms. The two ways tried before, measuring all pairs in float32
    blocks and a sweep over the points sorted by x, took 16 and 32 ms for the pairs of the 938
    (throwaway timings on a slower host)."""
    # cells a hair wider than eps: two points eps apart are then never two cells apart by rounding
    cell = np.floor(points / (max(eps, 0.0) * (1.0 + 1e-6) + 1e-9)).astype(np.int64)
    cell -= cell.min(axis=0)
    width = int(cell[:, 1].max()) + 3  # a key's row stride: the neighbour offsets never wrap
    key = cell[:, 0] * width + cell[:, 1] + 1
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    rows, cols = [], []
    for dx, dy in ((0, 0),) + _NEIGHBOUR_CELLS:
        target = sorted_key + dx * width + dy
        lo = np.searchsorted(sorted_key, target, "left")
        counts = np.searchsorted(sorted_key, target, "right") - lo
        i = np.repeat(np.arange(len(order)), counts)
        j = np.arange(len(i)) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(lo, counts)
        a, b = order[i], order[j]
        d = points[a] - points[b]
        near = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= eps * eps
        a, b = a[near], b[near]
        rows += [a] if (dx, dy) == (0, 0) else [a, b]  # the far side's pairs are these reversed
        cols += [b] if (dx, dy) == (0, 0) else [b, a]
    return np.concatenate(rows), np.concatenate(cols)


def dbscan(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN (Ester et al. 1996) cluster labels of ``points`` ((N, 2)), -1 for noise: the labels
    scikit-learn's ``DBSCAN(eps, min_samples)`` gives (a neighbourhood is within ``eps``
    inclusive and counts the point itself; a point with at least ``min_samples`` is a core
    point; a border point joins the first cluster found; clusters are numbered in the order of
    their first point).

    In numpy, not scikit-learn: importing scikit-learn in the realtime worker's thread is 1-2 s of
    Python that holds the interpreter lock, and it made the tracker's frames 1-13 of a track take
    25-157 ms instead of 11-19 (`softtrack bench`'s sequence, 22 Dec 2026)."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    n = len(pts)
    labels = np.full(n, -1, np.int64)
    if n == 0:
        return labels
    rows, cols = neighbour_pairs(pts, eps)
    core = np.bincount(rows, minlength=n) >= min_samples
    # the core points' clusters: each takes the smallest index linked to it, with pointer jumping,
    # until none changes; a cluster is then labelled by its first point, as it is found first
    linked = core[rows] & core[cols]
    a, b = rows[linked], cols[linked]
    root = np.arange(n)
    while True:
        lower = root.copy()
        np.minimum.at(lower, a, root[b])
        lower = lower[lower]
        if np.array_equal(lower, root):
            break
        root = lower
    # a border point joins the cluster found first (the smallest root) among its core neighbours
    border = ~core[rows] & core[cols]
    joined = np.full(n, n)
    np.minimum.at(joined, rows[border], root[cols[border]])
    first = np.where(core, root, joined)
    member = first < n
    labels[member] = np.unique(first[member], return_inverse=True)[1]
    return labels


def largest_cluster(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """Boolean mask of the points in DBSCAN's largest cluster (all False when there is none)."""
    if len(points) < min_samples:
        return np.zeros(len(points), bool)
    labels = dbscan(points, eps, min_samples)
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
                   ) -> Tuple[Optional[np.ndarray], float, str, Optional[Template], Optional[np.ndarray]]:
    """The polygon of the best template among the cluster's matches, mapped into the frame by its
    RANSAC homography; its inlier fraction; "ok" or why not; that template; the homography.

    The best template has the most inliers, unless one fewer re-finds from the surgeon's drawing
    has at least ``fewer_hops_inlier_share`` of that count: its polygon carries fewer re-finds'
    errors (the surgeon's own, none)."""
    candidates = []  # (hops, inliers, polygon, inlier fraction, template, homography)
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
                           n_in / float(sel.sum()), m.template, h))
    if not candidates:
        return None, 0.0, reason, None, None
    most = max(c[1] for c in candidates)
    close = [c for c in candidates if c[1] >= config.fewer_hops_inlier_share * most]
    _, _, poly, fraction, template, h = min(close, key=lambda c: (c[0], -c[1]))
    return poly, fraction, "ok", template, h


#: the appearance alignment follows at most this many corners of a template's patch, taken at
#: least _ALIGN_SPACING px apart
_ALIGN_CORNERS = 150
_ALIGN_SPACING = 4
#: forward-backward error (px) above which a corner's alignment is not trusted
_ALIGN_FB = 1.0
#: alignment passes: each starts from the affine map of the previous pass's alignments
_ALIGN_PASSES = 2
@dataclass
class Aligned:
    """An AC placed by aligning its appearance patch with a frame (:func:`align_from`)."""
    polygon: np.ndarray  #: the AC in the frame (processed px)
    score: float  #: share of its blocks that look as in the patch: the reliability index
    aligned: int  #: the patch corners the motion was fitted to
    #: the normalized cross-correlation of all its pixels compared with the patch
    #: (softtrack.appearance.Agreement.ncc)
    ncc: float = 0.0


@dataclass
class DeformedFind:
    """The AC re-found on deformed tissue by one template (:func:`refind_deformed`)."""
    polygon: np.ndarray  #: the AC in the current frame (processed px)
    score: float  #: share of its blocks that look as in the template: the reliability index
    aligned: int  #: the patch corners the motion was fitted to
    template: Template


def refind_deformed(template: Template, template_points: np.ndarray, frame_points: np.ndarray,
                    frame: Processed, config: TrackerConfig, instruments: Optional[np.ndarray] = None
                    ) -> Tuple[Optional[DeformedFind], str]:
    """The AC of ``template`` in ``frame`` from the template's matches (``template_points`` ->
    ``frame_points``), on tissue that may have deformed since; (None, why) when not found.

    1. A RANSAC similarity of the matches, at ``refind_ransac_fraction`` of the AC's size: loose
       enough for a deformed AC, and two matches per hypothesis, so few matches suffice.
    2. The template's appearance patch aligned with the frame warped back by it: Lucas-Kanade of
       the patch's corners (forward-backward checked), twice, the second pass from the affine map
       of the first's alignments.
    3. ``refind_motion_model`` (softtrack.motion_model) fitted to the alignments moves the AC; it
       must not fold.
    4. The frame warped back into the template by that motion must match the patch (block NCC >=
       ``refind_block_ncc``) in ``refind_min_blocks`` of the AC's blocks seen, with at least
       ``scene_min_visible`` of the AC in the frame."""
    patch = template.patch
    if patch is None:
        return None, "no appearance patch"
    if len(template_points) < config.refind_min_inliers:
        return None, "too few matches"
    size = float(np.sqrt(max(geometry.polygon_area(template.polygon), 1.0)))
    m, inl = cv2.estimateAffinePartial2D(np.asarray(template_points, np.float32),
                                         np.asarray(frame_points, np.float32), method=cv2.RANSAC,
                                         ransacReprojThreshold=config.refind_ransac_fraction * size,
                                         maxIters=2000, confidence=0.995)
    if m is None or int(inl.sum()) < config.refind_min_inliers:
        return None, "no similarity"
    h = np.vstack([m, [0.0, 0.0, 1.0]])
    if not geometry.is_plausible_quad_warp(h, template.polygon, config.max_area_change):
        return None, "implausible similarity"
    aligned, why = align_from(patch, template.polygon, h, frame, config, instruments)
    if aligned is None:
        return None, why
    return DeformedFind(aligned.polygon, aligned.score, aligned.aligned, template), "ok"


def align_from(patch: Optional[Patch], polygon: np.ndarray, h: np.ndarray, frame: Processed,
               config: TrackerConfig, instruments: Optional[np.ndarray] = None
               ) -> Tuple[Optional[Aligned], str]:
    """Steps 2-4 of :func:`refind_deformed` from ``h`` (the patch's frame -> ``frame``, a first
    guess: a similarity of the matches, the tight path's homography or the scene's motion) for
    the AC ``polygon`` of ``patch``'s frame: the patch
    aligned with the frame, ``refind_motion_model`` fitted to the alignments, and the AC so moved
    scored by its appearance (``instruments``: the frame's instrument pixels, not compared);
    (None, why) when it cannot be placed or too little of it can be compared."""
    if patch is None:
        return None, "no appearance patch"
    ref_polygon = np.asarray(polygon, np.float64)
    size = float(np.sqrt(max(geometry.polygon_area(ref_polygon), 1.0)))
    ref_poly = patch.to_patch(ref_polygon)
    inside = geometry.polygon_mask(ref_poly, patch.gray.shape)
    if patch.exclude is not None:  # the template's own instruments are no part of its AC's look
        inside = inside & cv2.bitwise_not(patch.exclude)
    corners = shi_tomasi_corners(patch.gray, _ALIGN_CORNERS, _ALIGN_SPACING, inside)
    need = max(config.min_homography_points, config.refind_min_inliers)
    if len(corners) < need:
        return None, "too little texture in the template"
    ref = cur = None
    for k in range(_ALIGN_PASSES):
        # corners aligned onto an instrument are kept: dropping those on the instrument mask (its
        # wide margin) took test_reinit_deformed's re-found AC from Jaccard 0.91 to 0.80
        aligned = align_patch(patch, corners, frame.gray, h, config)
        if aligned is None or len(aligned[0]) < need:
            return None, "appearance alignment failed"
        ref, cur = aligned
        if k + 1 < _ALIGN_PASSES:
            # an affine, not a homography: on a small AC the alignments' homography is ill-posed
            # (RANSAC's 4-point samples from a 50 px AC gave ones with the line at infinity beside it)
            a_next, _ = cv2.estimateAffine2D(ref, cur, method=cv2.RANSAC,
                                             ransacReprojThreshold=config.refind_ransac_fraction * size)
            h_next = None if a_next is None else np.vstack([a_next, [0.0, 0.0, 1.0]])
            if h_next is None or not geometry.is_plausible_quad_warp(h_next, ref_polygon,
                                                                     config.max_area_change):
                break
            h = h_next
    motion = motion_model.fit(ref, cur, config.replace(motion_model=config.refind_motion_model))
    if motion is None:
        return None, "no motion fits the alignment"
    moved = motion.move_polygon(ref_polygon)
    # a deformable motion is judged by what it does to the AC (is_fold_free: the same orientation,
    # simple, no fold anywhere over it) and by its area; its homography prior alone may be one
    # that is_plausible_quad_warp refuses, for the reason above
    if not (motion_model.is_fold_free(motion, ref_polygon, moved) and (
            geometry.is_plausible_quad_warp(motion.h, ref_polygon, config.max_area_change)
            if not motion.deformable else _area_within(moved, ref_polygon, config.max_area_change))):
        return None, "the fitted motion folds or changes the AC's size implausibly"
    found = appearance.agreement(patch, ref_poly, motion, frame.gray, config.refind_block,
                                 config.refind_block_ncc, instruments)
    why = too_little_seen(found, config)
    if why:
        return None, why
    return Aligned(moved, found.score, int(motion.inliers.sum()), found.ncc), "ok"


def too_little_seen(found: appearance.Agreement, config: TrackerConfig) -> str:
    """Why an appearance check cannot vouch for the AC ("" when it can): less than
    ``scene_min_visible`` of it in view, or fewer blocks compared than ``track_check_min_tiles``
    and than ``refind_min_compared`` of those in view (the others covered)."""
    if found.visible < config.scene_min_visible:
        return f"only {found.visible:.2f} of the AC in view"
    if found.tiles < max(config.track_check_min_tiles, config.refind_min_compared * found.possible):
        return f"only {found.tiles} of the AC's {found.possible} blocks uncovered to compare"
    return ""


def claim_share(config: TrackerConfig) -> float:
    """The share of an AC's blocks that must match for a re-find checked by appearance to be
    claimed."""
    return max(config.refind_min_blocks, config.reliability_accept)


def place_checked(patch: Optional[Patch], polygon: np.ndarray, h: np.ndarray, frame: Processed,
                  config: TrackerConfig, instruments: Optional[np.ndarray] = None
                  ) -> Tuple[Optional[Aligned], str]:
    """The AC ``polygon`` of ``patch``'s frame placed in ``frame`` by ``h`` when it looks there as
    in the patch (:func:`claim_share` of its blocks; ``instruments`` left out), else by
    :func:`align_from` when that one passes the same check; (None, why) when neither does.

    The homography first: on the simulator's smooth texture (exp3, light smoke) the alignment
    moved a re-found AC that the homography had placed at Jaccard 0.92-0.99 to 0.68-0.73 with
    every block still matching; on real tissue deformed since (real1-4) the homography's AC
    fails the check and the alignment places it."""
    if patch is None:
        return None, "no appearance patch"
    ref_polygon = np.asarray(polygon, np.float64)
    claim = claim_share(config)
    rigid = appearance.agreement(patch, patch.to_patch(ref_polygon), motion_model.Motion(h, None), frame.gray,
                                 config.refind_block, config.refind_block_ncc, instruments)
    if not too_little_seen(rigid, config) and rigid.score >= claim:
        return Aligned(geometry.transform_points(h, ref_polygon), rigid.score, 0, rigid.ncc), "ok"
    aligned, why = align_from(patch, ref_polygon, h, frame, config, instruments)
    if aligned is None:
        return None, why
    if aligned.score < claim:
        return None, f"{aligned.score:.2f} of the blocks match (need {claim:.2f})"
    return aligned, "ok"


def _area_within(polygon: np.ndarray, reference: np.ndarray, factor: float) -> bool:
    a, b = geometry.polygon_area(polygon), geometry.polygon_area(reference)
    return a > 0 and b > 0 and 1.0 / factor <= a / b <= factor


def align_patch(patch, corners: np.ndarray, gray: np.ndarray, h: np.ndarray, config: TrackerConfig
                ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Lucas-Kanade of ``corners`` (patch px) from the template's patch into ``gray`` warped back
    by ``h`` (template frame -> current frame); (template-frame points, current-frame points) of
    the corners that pass the forward-backward check inside the frame, or None."""
    ph, pw = patch.gray.shape
    to_frame = h @ np.array([[1.0, 0.0, patch.origin[0]], [0.0, 1.0, patch.origin[1]], [0.0, 0.0, 1.0]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    warped = cv2.warpPerspective(gray, to_frame, (pw, ph), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    seen = cv2.warpPerspective(np.full(gray.shape, 255, np.uint8), to_frame, (pw, ph), flags=flags,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    lk = dict(winSize=(config.lk_window, config.lk_window), maxLevel=config.lk_levels - 1,
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.lk_max_iterations, 0.01))
    start = corners.reshape(-1, 1, 2).astype(np.float32)
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(patch.gray, warped, start, start.copy(),
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(warped, patch.gray, nxt, start.copy(),
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    nxt = nxt.reshape(-1, 2)
    fb = np.linalg.norm(back.reshape(-1, 2) - corners, axis=1)
    ok = (st.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < _ALIGN_FB)
    xi = np.clip(np.round(nxt[:, 0]).astype(int), 0, pw - 1)
    yi = np.clip(np.round(nxt[:, 1]).astype(int), 0, ph - 1)
    ok &= (nxt[:, 0] >= 0) & (nxt[:, 1] >= 0) & (nxt[:, 0] <= pw - 1) & (nxt[:, 1] <= ph - 1)
    ok &= seen[yi, xi] > 0
    if not ok.any():
        return None
    ref = corners[ok].astype(np.float64) + patch.origin
    cur = geometry.transform_points(to_frame, nxt[ok])
    return ref, cur


def _by_deformation(matches: List[TemplateMatches], frame: Processed, config: TrackerConfig,
                    instruments: Optional[np.ndarray] = None) -> Tuple[Optional[DeformedFind], str]:
    """The first :func:`refind_deformed` find that may be claimed, trying the templates fewest
    re-finds from the drawing first (their polygons carry fewer re-finds' errors), then those
    with the most matches (all of them: the DBSCAN cluster of a small AC keeps few); (None, why
    the last one failed) when none may be claimed. One template's alignment and check cost
    15-100 ms here (real1/real2, load 10-17), so the search stops at the first claim rather than
    scoring every template."""
    reason = "no template with an appearance patch"
    claim = claim_share(config)
    matches = [m for m in matches if m.template.patch is not None]
    for m in sorted(matches, key=lambda m: (m.template.hops, -len(m.frame_points))):
        found, why = refind_deformed(m.template, m.template_points, m.frame_points, frame, config, instruments)
        if found is None:
            reason = why
        elif found.score < claim:
            reason = f"deformed re-find: {found.score:.2f} of the blocks match (need {claim:.2f})"
        else:
            return found, "ok"
    return None, reason


def reinitialize(frame: Processed, frame_features: FeatureSet, templates: Sequence[Template],
                 ac_area: float, config: TrackerConfig) -> ReinitOutcome:
    """Looks for the AC in ``frame`` (pre-processed, with ``frame_features`` detected on its
    enhanced edges) using ``templates``; ``ac_area`` is the AC's last known area (processed px²)."""
    deformable = config.reinit_method == "homography" and config.refind_deformable
    # one matching pass: the deformed re-find's looser ratio test keeps a superset of the matches
    loose = match_templates(templates, frame_features, config,
                            max(config.match_ratio, config.refind_match_ratio) if deformable else None)
    matches = [m for m in (lm.within(config.match_ratio) for lm in loose) if m is not None]
    loose = [m for m in (lm.within(config.refind_match_ratio) for lm in loose) if m is not None]
    if not matches and not (deformable and loose):
        return ReinitOutcome(None, 0.0, "no matches")
    pts = (np.vstack([m.frame_points for m in matches]).astype(np.float64) if matches
           else np.zeros((0, 2)))
    eps, min_samples = dbscan_parameters(frame.size, ac_area, len(templates), config)
    in_cluster = largest_cluster(pts, eps, min_samples)
    if not in_cluster.any() and not deformable:
        return ReinitOutcome(None, 0.0, f"no DBSCAN cluster ({len(pts)} matches, eps {eps:.1f}, "
                                        f"min points {min_samples})")
    cluster = np.unique(pts[in_cluster], axis=0)
    shape = frame.gray.shape

    if config.reinit_method == "homography":
        poly, reliability, reason, source, h = (_by_homography(matches, in_cluster, config) if in_cluster.any()
                                                else (None, 0.0, "no DBSCAN cluster", None, None))
        method = "homography"
        # the frame's instruments (the mask that covers trackers), left out of the appearance
        # checks: an instrument over the AC is not the AC looking different
        instruments = (instrument_masks(frame.color, config, np.sqrt(max(ac_area, 1.0)))[0]
                       if deformable and config.instrument_masking else None)
        if poly is not None and deformable and config.refind_align_tight and source.patch is not None:
            # the homography's AC is checked as a deformed re-find's, and placed by aligning when
            # it fails there: a tight homography of a few matches on deforming tissue placed ACs
            # at Jaccard 0.5-0.8
            found, why = place_checked(source.patch, source.polygon, h, frame, config, instruments)
            if found is None:
                poly, reason = None, f"the homography's AC does not look as its template: {why}"
            elif found.aligned:
                poly, reliability, method = found.polygon, found.score, "homography, aligned"
        if poly is None and deformable:
            # no one homography at the tight threshold: the tissue may have deformed meanwhile
            found, why = _by_deformation(loose, frame, config, instruments)
            if found is not None:
                poly, reliability, source, method = found.polygon, found.score, found.template, "deformed"
            else:
                reason = f"{reason}; {why}"
        if poly is None:
            return ReinitOutcome(None, 0.0, reason, cluster_points=cluster)
        mask = geometry.polygon_mask(poly, shape)
        hops = source.hops + 1
    else:
        method = "chan_vese"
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
                         tracker_features=inside, mask=mask, cluster_points=cluster, hops=hops,
                         method=method)
