"""One tracked AC, and the per-frame step that both modes share.

A :class:`Track` is the AC between two (re-)initializations: its trackers in the reference frame
(where the AC was defined or re-found) and in the current one, the polygon, the last motion.
:func:`advance` moves it into the next frame as a pipeline of small stages:

    follow the trackers (pyramidal Lucas-Kanade, forward-backward check)
    -> set aside the trackers an instrument covers (occluded, not lost) and those that left the view
    -> on the drawing's own track, correct the trackers' drift by their look in the drawing's
       frame, this frame warped into it by the last motion
    -> enough trackers left?
    -> fit the motion (softtrack.motion_model) and move the polygon; where an instrument hides
       the AC and no tracker is left, the AC keeps the shape it had (the occlusion prior)
    -> checks: a plausible warp, no fold, the AC still in view, trackers not piled on one side
       (and, with track_min_blocks, that the AC still looks as in the frame its track started in)
    -> bring back the trackers no instrument covers any more; replenish a thinned set, and early in
       a track give trackers to the tissue of the AC that has none

It never changes the track it is given: it returns the next one, or None and the reason. The
thesis mode and the realtime mode both track with it (softtrack.tracker).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import cv2
import numpy as np

from softtrack import appearance, geometry, motion_model
from softtrack.config import TrackerConfig
from softtrack.features import shi_tomasi_corners
from softtrack.instruments import (covered_trackers, dragged_trackers, grow, instrument_mask, on_mask, tissue_mask,
                                  window_reach)
from softtrack.model_buffer import Patch, crop_patch
from softtrack.preprocess import Processed

#: a frame's instrument mask, made once per frame by the caller: ``instruments(p)`` the wide one no
#: tracker starts in, ``instruments(p, covering=True)`` the narrower one that covers trackers
InstrumentsOf = Callable[..., np.ndarray]

_lineages = itertools.count()


@dataclass
class Track:
    """The state of one tracking phase: trackers and the reference frame of the motion."""
    ref_points: np.ndarray  #: (N, 2) float32, trackers in the reference frame
    ref_polygon: np.ndarray  #: AC in the reference frame
    points: np.ndarray  #: (N, 2) float32, trackers in the current frame
    n_started: int  #: trackers at the last (re)start; live / n_started = tracker reliability
    ref_anchor: np.ndarray  #: mean of the started trackers in the reference frame
    polygon: np.ndarray  #: AC in the current frame
    reliability: float
    h: Optional[np.ndarray] = None  #: homography reference frame -> current frame
    hops: int = 0  #: re-finds between the surgeon's drawing and this AC
    #: (M, 2) float32, occluded trackers (an instrument covers them) in the reference frame: they
    #: neither vote on the motion nor count as lost, and come back where the motion puts them
    hidden_ref: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.float32))
    #: the same for every frame of one track (advance() returns copies): which track a kept frame
    #: of healthy tracking belongs to
    lineage: int = dataclasses.field(default_factory=lambda: next(_lineages))
    #: the reference frame's processed gray image around the AC (None: made without the frame):
    #: what the appearance check compares the AC with
    ref_patch: Optional[Patch] = None
    #: the reference frame's whole processed gray image (None: made without the frame): where an
    #: occluded tracker coming back is looked for (uncover)
    ref_gray: Optional[np.ndarray] = None
    frames: int = 0  #: frames tracked since the track started
    #: the last appearance check's result (None before one); failed checks in a row
    appearance: Optional[appearance.Agreement] = None
    failed_checks: int = 0
    #: (K, 2) float32, the anchors of the occlusion prior and of fill_empty: nodes of a grid over
    #: the reference AC (place_anchors; None until the first step, or when both are off), and
    #: where the last fitted motion put them (the reference places at the track's start)
    anchors_ref: Optional[np.ndarray] = None
    anchors: Optional[np.ndarray] = None
    #: the motion fitted in the last step (reference frame -> current frame; None before one):
    #: what re-anchoring maps a corrected outline back with (softtrack.reanchor)
    motion: Optional[motion_model.Motion] = None


def start_track(points: np.ndarray, polygon: np.ndarray, reliability: float, max_trackers: int,
                hops: int = 0, gray: Optional[np.ndarray] = None, window: int = 21,
                instruments: Optional[np.ndarray] = None) -> Track:
    """A new track of at most ``max_trackers`` of ``points`` around ``polygon`` (its reference
    frame is the current one, whose processed ``gray`` image the appearance check compares with,
    without the pixels of its ``instruments`` mask; ``window``: the Lucas-Kanade window, the
    patch's margin)."""
    pts = np.asarray(points, np.float32).reshape(-1, 2)
    if len(pts) > max_trackers:
        pts = pts[:max_trackers]
    patch = None if gray is None else crop_patch(gray, np.asarray(polygon, np.float64), window, instruments)
    return Track(ref_points=pts.copy(), ref_polygon=polygon.copy(), points=pts.copy(), n_started=len(pts),
                 ref_anchor=pts.mean(axis=0), polygon=polygon.copy(), reliability=reliability, hops=hops,
                 ref_patch=patch, ref_gray=gray)


def surround_points(p: Processed, polygon: np.ndarray, config: TrackerConfig,
                    instruments: Optional[np.ndarray], n: int) -> np.ndarray:
    """Up to ``n`` corners on the tissue around ``polygon``: an annulus ``surround_width`` of its
    size wide, at least twice ``instrument_margin`` from the instruments (``instruments``: this
    frame's wide mask, made here when None; none with instrument masking off)."""
    empty = np.zeros((0, 2), np.float32)
    if n <= 0:
        return empty
    poly = np.asarray(polygon, np.float64).reshape(-1, 2)
    width = config.surround_width * np.sqrt(max(geometry.polygon_area(poly), 1.0))
    h, w = p.gray.shape
    # the ring's box only: a distance transform of the whole frame, or a dilation by a disc as wide
    # as the ring, cost 2-100 ms on a large AC
    x0, y0 = np.maximum(np.floor(poly.min(axis=0) - width - 1), 0).astype(int)
    x1, y1 = np.minimum(np.ceil(poly.max(axis=0) + width + 2), (w, h)).astype(int)
    if x1 <= x0 or y1 <= y0:
        return empty
    inside = geometry.polygon_mask(poly - (x0, y0), (y1 - y0, x1 - x0))
    ring_box = cv2.bitwise_and(grow(inside, width), cv2.bitwise_not(inside))
    if config.instrument_masking:
        if instruments is None:
            instruments = instrument_mask(p.color, config)
        # support, not the AC itself: the ring keeps twice the seeding margin from the instruments
        # (its outer part reaches where the loosely drawn masks of davinci_stereo/tools still
        # hold instrument and the colour rule has missed it)
        margin = config.instrument_margin * float(np.hypot(w, h))
        m = int(np.ceil(margin)) + 1  # instruments just outside the ring's box reach into it too
        gx0, gy0, gx1, gy1 = max(x0 - m, 0), max(y0 - m, 0), min(x1 + m, w), min(y1 + m, h)
        near = grow(instruments[gy0:gy1, gx0:gx1], margin)[y0 - gy0:y1 - gy0, x0 - gx0:x1 - gx0]
        ring_box = cv2.bitwise_and(ring_box, cv2.bitwise_not(near))
    ring = np.zeros((h, w), np.uint8)
    ring[y0:y1, x0:x1] = ring_box
    return corner_points(p.gray, ring, n)


def corner_points(gray: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    """Shi-Tomasi corners inside ``mask``: trackers where edge features are scarce."""
    return shi_tomasi_corners(gray, n, 5, mask)


def lk_params(config: TrackerConfig) -> Tuple[dict, dict]:
    """The Lucas-Kanade parameters of the forward pass and of the backward (confirming) pass."""
    forward = dict(winSize=(config.lk_window, config.lk_window), maxLevel=config.lk_levels - 1,
                   criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.lk_max_iterations, 0.01))
    backward = dict(winSize=(config.lk_window, config.lk_window), maxLevel=min(1, config.lk_levels - 1),
                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03))
    return forward, backward


def reacquire_params(config: TrackerConfig) -> dict:
    """The Lucas-Kanade parameters of reacquire: from a guess a few px off, against a frame far
    from the reference one, so a shallow pyramid and more iterations than frame-to-frame."""
    return dict(winSize=(config.lk_window, config.lk_window), maxLevel=min(1, config.lk_levels - 1),
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))


# ------------------------------------------------------------------------------------ stages
def follow_points(prev_gray: np.ndarray, gray: np.ndarray, points: np.ndarray, lk: dict, lk_back: dict,
                  fb_threshold: float) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 2) positions of ``points`` in ``gray`` and whether each was followed: pyramidal LK, and
    when ``fb_threshold`` > 0 a backward pass that must land within it of where the point was."""
    prev_pts = points.reshape(-1, 1, 2)
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, prev_pts, None, **lk)
    alive = status.reshape(-1) == 1
    if fb_threshold > 0 and alive.any():
        # the backward pass starts where the point was: it only has to confirm, not to search,
        # so a shallow pyramid does (a third of the forward pass's cost)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, nxt, prev_pts.copy(), **lk_back)
        fb = np.linalg.norm(back.reshape(-1, 2) - prev_pts.reshape(-1, 2), axis=1)
        alive &= (st2.reshape(-1) == 1) & (fb < fb_threshold)
    return nxt.reshape(-1, 2), alive


def set_aside_covered(tr: Track, nxt: np.ndarray, alive: np.ndarray, covered: np.ndarray):
    """Moves the ``covered`` trackers (an instrument is over them) to ``tr.hidden_ref``, by their
    reference positions; returns ``nxt`` and ``alive`` of the others."""
    if not covered.any():
        return nxt, alive
    tr.hidden_ref = np.vstack([tr.hidden_ref, tr.ref_points[covered]])
    seen = ~covered
    tr.points, tr.ref_points, nxt, alive = tr.points[seen], tr.ref_points[seen], nxt[seen], alive[seen]
    if alive.any():  # the pile-up test restarts from the trackers still seen
        tr.ref_anchor = tr.ref_points[alive].mean(axis=0)
    return nxt, alive


def in_view(points: np.ndarray, size: Tuple[int, int], margin: float = 0.0) -> np.ndarray:
    """(N,) bool: the points (finite) at least ``margin`` px inside a ``size`` = (w, h) image."""
    w, hgt = size
    with np.errstate(invalid="ignore"):
        return (np.isfinite(points).all(axis=1) & (points[:, 0] >= margin) & (points[:, 1] >= margin)
                & (points[:, 0] <= w - 1 - margin) & (points[:, 1] <= hgt - 1 - margin))


def drop_exits(tr: Track, nxt: np.ndarray, alive: np.ndarray, size: Tuple[int, int], margin: float) -> np.ndarray:
    """``alive`` without the trackers that left the view (near the border and gone, or moved
    outside); they are no longer counted as started, so leaving is not losing."""
    near = ~in_view(tr.points, size, margin)
    outside = ~in_view(nxt, size)
    exited = (near & ~alive) | outside
    alive = alive & ~outside
    if exited.any():
        tr.n_started = max(int(alive.sum()), tr.n_started - int(exited.sum()))
        if alive.any():  # the pile-up test restarts from the trackers still in view
            tr.ref_anchor = tr.ref_points[alive].mean(axis=0)
    return alive


#: the spacing (processed px) of the nodes where correct_drift evaluates the last motion; between
#: them the map is interpolated bilinearly. The field is smooth over an AC; a first version, which
#: warped the reference frame instead and so inverted the motion at every 8th pixel, spent 9 ms of
#: a frame on that alone (real1, 640x512)
_DRIFT_GRID = 16


def drift_params(config: TrackerConfig) -> Tuple[dict, dict]:
    """The Lucas-Kanade parameters of correct_drift's search and of its backward (confirming)
    pass. The search starts about a frame's motion off (the warp is the last frame's motion): two
    pyramid levels. The backward pass starts where the tracker is in the reference frame, so a
    right match is already there: no pyramid and a few iterations confirm it."""
    search = dict(winSize=(config.lk_window, config.lk_window), maxLevel=min(1, config.lk_levels - 1),
                  flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01))
    confirm = dict(search, maxLevel=0, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03))
    return search, confirm


def drift_corrected(tr: Track, config: TrackerConfig) -> bool:
    """Whether ``tr``'s drift is corrected (correct_drift): the drawing's own track (no re-find
    behind it) with ``drift_max_shift`` > 0. A re-found track is not: with it real4's re-found AC,
    leaving the view, was claimed at J 0.68 (docs/results.md, "Drift correction")."""
    return config.drift_max_shift > 0 and tr.hops == 0


def correct_drift(tr: Track, gray: np.ndarray, config: TrackerConfig,
                  covering: Optional[np.ndarray] = None) -> int:
    """Moves each live tracker to where its tissue is by its look in the track's reference frame;
    returns how many moved. Frame-to-frame Lucas-Kanade adds a little error every frame, and a
    tracker that comes back from under an instrument starts where the motion puts it, off by
    the motion's error there; a tracker's reference place does not drift.

    The current frame (``gray``) is warped into the reference frame's coordinates by the last
    fitted motion (``tr.motion``, reference frame -> the frame before), so that the tissue around
    each tracker looks there as in the reference frame, deformation and all: Lucas-Kanade's
    translation-only window then matches it without the bias it has across a deformation (on
    real1 a window from the reference frame, unwarped, converged 0.2-0.55 px off, started at the
    truth). Each tracker is looked for from its reference place moved by its last move,
    confirmed by a backward pass within ``config.drift_fb_threshold`` px, and moved at most
    ``config.drift_max_shift`` px (processed frame). Nothing when the track has no motion yet,
    no reference image, or the motion cannot be inverted."""
    motion = tr.motion
    if motion is None or tr.ref_gray is None or len(tr.points) < 3:
        return 0
    win = config.lk_window
    h, w = tr.ref_gray.shape[:2]
    x0, y0 = np.maximum(np.floor(tr.ref_points.min(axis=0) - win - 2), 0).astype(int)
    x1, y1 = np.minimum(np.ceil(tr.ref_points.max(axis=0) + win + 3), (w, h)).astype(int)
    if x1 - x0 < 2 * win or y1 - y0 < 2 * win:
        return 0
    nx = int(np.ceil((x1 - 1 - x0) / _DRIFT_GRID)) + 1
    ny = int(np.ceil((y1 - 1 - y0) / _DRIFT_GRID)) + 1
    gx, gy = np.meshgrid(x0 + _DRIFT_GRID * np.arange(nx), y0 + _DRIFT_GRID * np.arange(ny))
    with np.errstate(all="ignore"):
        nodes = motion.apply(np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float64))
        # each tracker's move since the last frame, taken back by the rigid prior alone (the
        # deformable inverse, a fixed-point iteration, cost 1.8 ms for 240 trackers): LK's pyramid
        # absorbs the little the field changes a frame's move
        try:
            back_h = np.linalg.inv(motion.h)
        except np.linalg.LinAlgError:
            return 0
        guess = tr.ref_points + (geometry.transform_points(back_h, tr.points)
                                 - geometry.transform_points(back_h, motion.apply(tr.ref_points)))
    if not (np.all(np.isfinite(nodes)) and np.all(np.isfinite(guess))):
        return 0
    # the map of every pixel of the reference crop into this frame: pixel i of the crop is at
    # node coordinate i / _DRIFT_GRID
    u, v = np.meshgrid(np.arange(x1 - x0, dtype=np.float32) / _DRIFT_GRID,
                       np.arange(y1 - y0, dtype=np.float32) / _DRIFT_GRID)
    mapping = cv2.remap(nodes.reshape(ny, nx, 2).astype(np.float32), u, v, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    seen = cv2.remap(gray, mapping, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    reference = np.ascontiguousarray(tr.ref_gray[y0:y1, x0:x1])
    offset = np.array([x0, y0], np.float32)
    start = (tr.ref_points - offset).astype(np.float32).reshape(-1, 1, 2)
    lk, lk_back = drift_params(config)
    found, status, _ = cv2.calcOpticalFlowPyrLK(reference, seen, start, (guess - offset).astype(np.float32)
                                                .reshape(-1, 1, 2), **lk)
    back, status_back, _ = cv2.calcOpticalFlowPyrLK(seen, reference, found, start.copy(), **lk_back)
    with np.errstate(all="ignore"):
        moved = motion.apply(found.reshape(-1, 2).astype(np.float64) + offset).astype(np.float32)
        ok = ((status.reshape(-1) == 1) & (status_back.reshape(-1) == 1)
              & (np.linalg.norm(back.reshape(-1, 2) - start.reshape(-1, 2), axis=1) < config.drift_fb_threshold)
              & np.isfinite(moved).all(axis=1)
              & (np.linalg.norm(moved - tr.points, axis=1) <= config.drift_max_shift)
              # a window reaching past the frame's edge sees the warp's replicated border, which
              # matches itself both ways: real4's AC leaving the view was dragged to J 0.68
              & in_view(tr.points, (gray.shape[1], gray.shape[0]), win))
    if covering is not None and ok.any():
        # never onto an instrument: the step set aside the trackers it covers before this
        # correction, so a tracker moved onto it would stay live there
        ok[ok] = ~on_mask(covering, moved[ok])
    if ok.any():
        tr.points = np.where(ok[:, None], moved, tr.points).astype(np.float32)
    return int(ok.sum())


def too_few_trackers(tr: Track, config: TrackerConfig) -> bool:
    """Tracking failure by count: too few live trackers for a motion, too small a share of the
    started ones alive (the occluded ones not counted against it), or most of the AC covered."""
    live = len(tr.points)
    return (live < max(config.min_trackers, config.min_homography_points)
            or live < config.min_live_fraction * (tr.n_started - len(tr.hidden_ref))
            or live < config.min_visible_fraction * tr.n_started)


def anchor_grid(polygon: np.ndarray, across: int) -> np.ndarray:
    """(K, 2) float32: the nodes of an ``across`` x ``across`` grid over ``polygon``'s bounding
    box (cell centres) that lie inside it."""
    poly = np.asarray(polygon, np.float64).reshape(-1, 2)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    t = (np.arange(across) + 0.5) / across
    gx, gy = np.meshgrid(lo[0] + t * (hi[0] - lo[0]), lo[1] + t * (hi[1] - lo[1]))
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
    contour = poly.astype(np.float32).reshape(-1, 1, 2)
    inside = [cv2.pointPolygonTest(contour, (float(x), float(y)), False) >= 0 for x, y in nodes]
    return nodes[np.array(inside, bool)].astype(np.float32)


def place_anchors(tr: Track, across: int) -> None:
    """Gives ``tr`` its anchors (anchor_grid of its reference AC), in the reference frame: where
    the track starts."""
    tr.anchors_ref = anchor_grid(tr.ref_polygon, across)
    tr.anchors = tr.anchors_ref.copy()


def ac_size(tr: Track) -> float:
    """The size of ``tr``'s current AC: the square root of its area (px)."""
    return float(np.sqrt(max(geometry.polygon_area(tr.polygon), 1.0)))


def far_from_trackers(points: np.ndarray, trackers: np.ndarray, radius: float) -> np.ndarray:
    """(N,) bool: which of ``points`` have none of ``trackers`` within ``radius`` px."""
    if len(trackers) == 0:
        return np.ones(len(points), bool)
    return geometry.squared_distances(points, trackers).min(axis=1) > radius * radius


def hidden_anchors(tr: Track, before: np.ndarray, after: np.ndarray, covering: Optional[np.ndarray],
                   config: TrackerConfig) -> Tuple[np.ndarray, np.ndarray]:
    """The occlusion prior: (reference, current) positions of the anchors (``tr.anchors_ref``)
    that the instruments (``covering``, this frame's mask) hide and that no live tracker is near
    (within ``occlusion_prior_radius`` of the AC's size; ``before``: the live trackers in the frame
    before, ``after``: in this one). No tracker sees the tissue there, and a motion fitted to the
    trackers at the instrument's edge alone spreads their local deformation over it: on real3 the
    AC shrank to 0.7 of its area under the irrigator while it was claimed (J 0.87 -> 0.63). There
    the AC keeps the shape it had in the frame before (``tr.anchors``) and moves with the similarity
    that takes the live trackers from ``before`` to ``after``. Both (0, 2) when nothing is hidden,
    the prior is off, or no similarity fits."""
    none = np.zeros((0, 2), np.float32)
    if covering is None or config.occlusion_prior_radius <= 0 or tr.anchors_ref is None \
            or len(tr.anchors_ref) == 0 or len(after) < 3:
        return none, none
    last = tr.anchors
    hidden = on_mask(covering, last) & far_from_trackers(last, before, config.occlusion_prior_radius * ac_size(tr))
    if not hidden.any():
        return none, none
    similarity, _ = cv2.estimateAffinePartial2D(before.reshape(-1, 1, 2), after.reshape(-1, 1, 2),
                                                method=cv2.RANSAC,
                                                ransacReprojThreshold=config.ransac_threshold)
    if similarity is None or not np.all(np.isfinite(similarity)):
        return none, none
    moved = last[hidden] @ similarity[:, :2].T + similarity[:, 2]
    return tr.anchors_ref[hidden], moved.astype(np.float32)


def fit_and_move(tr: Track, config: TrackerConfig,
                 anchors: Optional[Tuple[np.ndarray, np.ndarray]] = None):
    """(motion, polygon): the motion from the reference trackers to the current ones (with the
    occlusion prior's ``anchors``, (reference, current), as more of them) and the AC it moves;
    (None, reason) when there is none, its homography is implausible or the AC folds."""
    ref, cur = tr.ref_points, tr.points
    if anchors is not None and len(anchors[0]):
        ref, cur = np.vstack([ref, anchors[0]]), np.vstack([cur, anchors[1]])
    motion = motion_model.fit(ref, cur, config, previous=tr.h)
    if motion is None:
        return None, "no motion fits the trackers"
    horizon = config.track_horizon_distance
    if not geometry.is_plausible_quad_warp(motion.h, tr.ref_polygon, config.max_area_change,
                                           allow_horizon_in_view=horizon > 0, min_horizon_distance=horizon):
        return None, "implausible warp"
    polygon = motion.move_polygon(tr.ref_polygon)
    if not motion_model.is_fold_free(motion, tr.ref_polygon, polygon):
        return None, "the AC folds"  # a folded or self-intersecting AC is never claimed
    return motion, polygon


def resized_too_fast(before: Optional[np.ndarray], polygon: np.ndarray, factor: float) -> bool:
    """Whether ``polygon``'s area is more than ``factor`` times larger or smaller than that of
    ``before`` (the AC in the frame before; None, or ``factor`` 0: never). A fit that does so moved
    the AC by more than the tissue can move in one frame."""
    if not factor or before is None or len(before) < 3:
        return False
    a0, a1 = geometry.polygon_area(np.asarray(before, np.float64)), geometry.polygon_area(polygon)
    if not a0 > 0:
        return False
    return not (1.0 / factor <= a1 / a0 <= factor)


def left_the_view(polygon: np.ndarray, size: Tuple[int, int], min_in_view: float) -> bool:
    """Whether less than ``min_in_view`` of ``polygon``'s area lies inside a ``size`` = (w, h)
    frame; one wholly outside it, or without area, always has."""
    share = geometry.in_view_fraction(polygon, size)
    return share < min_in_view or share == 0.0


def piled_up(tr: Track, motion, polygon: np.ndarray, size: Tuple[int, int], config: TrackerConfig) -> bool:
    """Trackers piled on one side: their mean has left where the started trackers' mean went."""
    w, hgt = size
    anchor = motion.apply(tr.ref_anchor[None])[0]
    delta = config.delta_area_factor * np.sqrt(geometry.polygon_area(polygon)) + \
        config.delta_frame_factor * np.hypot(w, hgt)
    return bool(np.linalg.norm(tr.points.mean(axis=0) - anchor) > delta)


def looks_as_found(tr: Track, motion, p: Processed, instruments: Optional[np.ndarray],
                   config: TrackerConfig) -> bool:
    """The appearance stage: every ``track_check_interval`` frames, the share of the AC's blocks
    that look, warped back by ``motion``, as in the track's reference frame (instrument pixels
    left out; softtrack.appearance), kept in ``tr.appearance``. False once it has been below
    ``track_min_blocks`` in ``track_check_patience`` checks in a row (fewer than
    ``track_check_min_tiles`` blocks compared: no verdict)."""
    if config.track_min_blocks <= 0 or tr.ref_patch is None or tr.frames % config.track_check_interval:
        return True
    found = appearance.agreement(tr.ref_patch, tr.ref_patch.to_patch(tr.ref_polygon), motion, p.gray,
                                 config.refind_block, config.refind_block_ncc, instruments)
    tr.appearance = found
    if found.tiles < config.track_check_min_tiles:
        return True
    tr.failed_checks = tr.failed_checks + 1 if found.score < config.track_min_blocks else 0
    return tr.failed_checks < config.track_check_patience


def uncover(tr: Track, to_current, instruments: np.ndarray, size: Tuple[int, int], margin: float,
            gray: Optional[np.ndarray] = None, lk: Optional[dict] = None, fb_threshold: float = 0.0) -> None:
    """Brings back the occluded trackers the instruments no longer cover, where the motion of
    the seen ones (``to_current``: reference frame -> this frame) puts them, as a replenished
    tracker. With ``fb_threshold`` > 0 each is then looked for by its look in the track's
    reference frame (reacquire, into this frame's ``gray`` with the LK parameters ``lk``) and kept
    where it is found. Those the motion puts outside the view have left it (no longer started)."""
    pos = to_current(tr.hidden_ref).astype(np.float32)
    back = in_view(pos, size, margin) & ~on_mask(instruments, pos)
    if back.any() and fb_threshold > 0 and gray is not None and tr.ref_gray is not None:
        pos[back] = reacquire(tr.ref_gray, gray, tr.hidden_ref[back], pos[back], lk, fb_threshold)
    gone = ~in_view(pos, size)
    if back.any():
        tr.points = np.vstack([tr.points, pos[back]])
        tr.ref_points = np.vstack([tr.ref_points, tr.hidden_ref[back]])
        tr.ref_anchor = tr.ref_points.mean(axis=0)
    tr.n_started -= int((gone & ~back).sum())
    tr.hidden_ref = tr.hidden_ref[~back & ~gone]


def reacquire(ref_gray: np.ndarray, gray: np.ndarray, ref_points: np.ndarray, guess: np.ndarray,
              lk: dict, fb_threshold: float) -> np.ndarray:
    """(N, 2) float32: where the tissue at ``ref_points`` of ``ref_gray`` (the track's reference
    frame) is in ``gray``, by Lucas-Kanade from ``guess``; ``guess`` itself for a point whose
    backward pass does not land within ``fb_threshold`` px of where it started. A motion model
    places a tracker that was occluded only as well as it knows the tissue that no tracker saw:
    on real1, just after the irrigator left it (frame 110, tools/tracker_errors.py), the live
    trackers were 3.08 px from their tissue (median; p90 9.07) with those coming back placed by the
    rigid prior, 0.88 px (p90 3.70) with them found again."""
    start = np.asarray(ref_points, np.float32).reshape(-1, 1, 2)
    found = np.asarray(guess, np.float32).reshape(-1, 1, 2).copy()  # LK writes into it
    found, status, _ = cv2.calcOpticalFlowPyrLK(ref_gray, gray, start, found, **lk)
    back, status_back, _ = cv2.calcOpticalFlowPyrLK(gray, ref_gray, found, start.copy(), **lk)
    ok = (status.reshape(-1) == 1) & (status_back.reshape(-1) == 1) & \
        (np.linalg.norm(back.reshape(-1, 2) - start.reshape(-1, 2), axis=1) < fb_threshold)
    return np.where(ok[:, None], found.reshape(-1, 2), np.asarray(guess, np.float32).reshape(-1, 2))


def replenish(tr: Track, p: Processed, motion, config: TrackerConfig,
              instruments: Optional[np.ndarray]) -> None:
    """Adds corner trackers inside the current AC (off the instruments); their reference positions
    by the inverse of the fitted motion."""
    mask = geometry.polygon_mask(tr.polygon, p.gray.shape) & tissue_mask(p.color, config, instruments)
    for x, y in tr.points.astype(int):  # keep new corners away from existing trackers
        cv2.circle(mask, (int(x), int(y)), 5, 0, -1)
    # occluded trackers keep their places: they come back when the instrument has gone
    want = max(0, min(config.max_trackers, tr.n_started) - len(tr.points) - len(tr.hidden_ref))
    if want < 4:
        return
    if add_trackers(tr, corner_points(p.gray, mask, want), motion):
        tr.n_started = len(tr.points) + len(tr.hidden_ref)


def add_trackers(tr: Track, corners: np.ndarray, motion) -> int:
    """Adds ``corners`` (current frame) to ``tr``'s live trackers, their reference places by the
    inverse of ``motion``; returns how many (0: none given, or the motion has no inverse)."""
    if len(corners) == 0:
        return 0
    try:
        ref = motion.inverse(corners).astype(np.float32)
    except np.linalg.LinAlgError:
        return 0
    tr.points = np.vstack([tr.points, corners])
    tr.ref_points = np.vstack([tr.ref_points, ref])
    tr.ref_anchor = tr.ref_points.mean(axis=0)
    return len(corners)


def fill_empty(tr: Track, p: Processed, motion, config: TrackerConfig, instruments: Optional[np.ndarray],
               covering: Optional[np.ndarray]) -> None:
    """Adds corner trackers (at most 3 an anchor) around the anchors (``tr.anchors``: where
    ``motion``, this frame's, puts them) that are in view, not on ``covering`` (this frame's covering instrument
    mask) and have no live tracker within ``fill_empty_radius`` of the AC's size: tissue of the AC
    that no tracker follows (the part an instrument has just left, in an AC re-found beside it).
    Only in the first ``fill_empty_frames`` frames of a track: a new tracker's reference place comes
    from the motion of its frame and keeps that motion's error, small right after the AC was drawn
    or re-found, not after tens of frames of drift. New trackers start off ``instruments`` (the
    wide mask) and count as started."""
    if (config.fill_empty_radius <= 0 or tr.frames > config.fill_empty_frames or not len(tr.points)
            or tr.anchors_ref is None or len(tr.anchors_ref) == 0):
        return
    here = tr.anchors
    radius = config.fill_empty_radius * ac_size(tr)
    empty = far_from_trackers(here, tr.points, radius) & in_view(here, p.size, config.lk_window / 2.0)
    if covering is not None:
        empty &= ~on_mask(covering, here)
    if not empty.any():
        return
    around = np.zeros(p.gray.shape, np.uint8)
    for x, y in here[empty]:
        cv2.circle(around, (int(round(x)), int(round(y))), int(round(radius)), 255, -1)
    mask = around & geometry.polygon_mask(tr.polygon, p.gray.shape) & tissue_mask(p.color, config, instruments)
    tr.n_started += add_trackers(tr, corner_points(p.gray, mask, 3 * int(empty.sum())), motion)


# ------------------------------------------------------------------------------------ the step
def advance(track: Track, prev: Processed, p: Processed, config: TrackerConfig, lk: dict, lk_back: dict,
            instruments: Optional[InstrumentsOf] = None) -> Tuple[Optional[Track], str]:
    """One frame of tracking, ``prev`` -> ``p``: (the next track, "") or (None, why it failed).
    ``instruments`` gives a frame's instrument masks (None: instrument masking is off)."""
    tr = dataclasses.replace(track)  # arrays are replaced below, never written into
    if tr.anchors_ref is None and (config.occlusion_prior_radius > 0 or config.fill_empty_radius > 0):
        place_anchors(tr, config.occlusion_prior_grid)
    nxt, alive = follow_points(prev.gray, p.gray, tr.points, lk, lk_back, config.lk_fb_threshold)
    here = covering = None
    if instruments is not None:
        here = instruments(p)
        # lost near an instrument now or in the frame before: LK lost it to the instrument
        near = cv2.bitwise_or(here, instruments(prev))
        covering = instruments(p, covering=True)
        reach = window_reach(near, config.lk_window)
        covered = covered_trackers(covering, reach, tr.points, nxt, alive)
        covered |= dragged_trackers(reach, tr.points, nxt, alive & ~covered, config.instrument_jump_threshold,
                                    config.min_homography_points)
        nxt, alive = set_aside_covered(tr, nxt, alive, covered)
    if config.exits_are_not_losses:
        alive = drop_exits(tr, nxt, alive, p.size, config.lk_window / 2.0)
    before = tr.points[alive]
    tr.points, tr.ref_points = nxt[alive], tr.ref_points[alive]
    if drift_corrected(tr, config) and tr.frames % config.drift_every == 0:
        correct_drift(tr, p.gray, config, covering)
    if too_few_trackers(tr, config):
        return None, "too few trackers"
    motion, polygon = fit_and_move(tr, config, hidden_anchors(tr, before, tr.points, covering, config))
    if motion is None:
        return None, polygon
    if resized_too_fast(track.polygon, polygon, config.frame_area_change):
        return None, "the AC changed size too fast"
    if left_the_view(polygon, p.size, config.min_in_view):
        return None, "the AC has left the view"
    if piled_up(tr, motion, polygon, p.size, config):
        return None, "trackers piled on one side"
    tr.frames += 1
    if not looks_as_found(tr, motion, p, covering, config):
        return None, f"the AC no longer looks as where it was found ({tr.appearance.score:.2f} of its blocks)"
    live = len(tr.points)
    tr.polygon, tr.h, tr.motion = polygon, motion.h, motion
    if tr.anchors_ref is not None and len(tr.anchors_ref):
        tr.anchors = motion.apply(tr.anchors_ref).astype(np.float32)  # the prior's next "last"
    if len(tr.hidden_ref):
        # placed by the rigid prior (a deformable field extrapolates badly where no tracker was),
        # then looked for by their look in the reference frame
        uncover(tr, lambda q: geometry.transform_points(motion.h, q), here, p.size, config.lk_window / 2.0,
                p.gray, reacquire_params(config), config.uncover_fb_threshold)
    if config.replenish_fraction > 0 and live < config.replenish_fraction * tr.n_started:
        replenish(tr, p, motion, config, here)
    fill_empty(tr, p, motion, config, here, covering)
    return tr, ""
