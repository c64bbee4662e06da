"""The thesis's metrics as small pure functions.

Jaccard of two polygons
-----------------------
Both polygons are rasterised with ``cv2.fillPoly`` on one grid covering their common bounding box
(clipped to the image when the image size is given), with ``RASTER_CELLS`` cells along the box's
longer side and 8 sub-pixel bits of vertex precision (``shift``).  The grid is chosen per pair, so
the error does not depend on the polygons' size: ``fillPoly`` counts every cell its boundary
touches, which biases both areas outward by about half a cell along the boundary, i.e. an error of
order 1/RASTER_CELLS in the Jaccard (about 0.001; the tests check 1/3 for two unit squares shifted
by half to 0.002).  Rasterising handles the non-convex, even self-intersecting polygons that
Chan-Vese contours and homographies can produce, where an exact convex intersection cannot.

Clipping to the image
---------------------
When ``image_size`` is given both polygons are clipped to the image rectangle before the Jaccard
is taken: the tracker sees only the image, so the part of a ground-truth polygon that lies out of
view (visibility PO/OFV near the border) can neither be confirmed nor refuted, and scoring it would
punish every tracker for the same unobservable area.
"""

from __future__ import annotations

from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import cv2
import numpy as np

#: grid cells along the longer side of the common bounding box (sets the Jaccard's precision)
RASTER_CELLS = 1000
_SHIFT_BITS = 8
THRESHOLDS = (0.3, 0.5, 0.7, 0.8)
RULES = ("strict", "thesis")
#: a tracking phase is "effective" when it lasts at least this many frames (the thesis's choice)
EFFECTIVE_PHASE_FRAMES = 3
#: a recovery counts when the claimed AC has at least this Jaccard with the truth
RECOVERY_JACCARD = 0.5
#: "at least half visible": at least this fraction of the GT polygon lies inside the image
HALF_VISIBLE_FRACTION = 0.5


def _grid(boxes: Sequence[Tuple[float, float, float, float]],
          image_size: Optional[Tuple[int, int]]) -> Optional[Tuple[float, float, float, int, int]]:
    """(x0, y0, cells per unit, width, height) of a raster grid covering the union of ``boxes``
    (x_min, y_min, x_max, y_max), clipped to the image; None when that area is empty."""
    x0 = min(b[0] for b in boxes)
    y0 = min(b[1] for b in boxes)
    x1 = max(b[2] for b in boxes)
    y1 = max(b[3] for b in boxes)
    if image_size is not None:
        x0, y0 = max(x0, 0.0), max(y0, 0.0)
        x1, y1 = min(x1, float(image_size[0])), min(y1, float(image_size[1]))
    extent = max(x1 - x0, y1 - y0)
    if x1 <= x0 or y1 <= y0 or extent <= 0:
        return None
    scale = RASTER_CELLS / extent
    width = max(1, int(np.ceil((x1 - x0) * scale)))
    height = max(1, int(np.ceil((y1 - y0) * scale)))
    return x0, y0, scale, width, height


def _box(polygon: np.ndarray) -> Tuple[float, float, float, float]:
    return (float(polygon[:, 0].min()), float(polygon[:, 1].min()),
            float(polygon[:, 0].max()), float(polygon[:, 1].max()))


def _raster(polygon: np.ndarray, grid) -> np.ndarray:
    """Boolean mask of ``polygon`` on ``grid``; cell (i, j) covers [x0 + j/s, x0 + (j+1)/s)."""
    x0, y0, scale, width, height = grid
    mask = np.zeros((height, width), np.uint8)
    # cell centres sit at integer raster coordinates, hence the -0.5
    cells = (polygon - (x0, y0)) * scale - 0.5
    fixed = np.round(cells * (1 << _SHIFT_BITS)).astype(np.int64)
    # fillPoly needs int32; far-away vertices are clamped (the polygon's in-grid part is kept
    # exactly only while the clamp is far outside the grid, which 2**20 cells guarantees)
    limit = (1 << 20) << _SHIFT_BITS
    fixed = np.clip(fixed, -limit, limit).astype(np.int32)
    cv2.fillPoly(mask, [fixed.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=_SHIFT_BITS)
    return mask.astype(bool)


def jaccard(a: np.ndarray, b: np.ndarray, image_size: Optional[Tuple[int, int]] = None) -> float:
    """Intersection over union of two polygons ((N, 2) arrays of x, y), in [0, 1].

    With ``image_size`` = (width, height) both are clipped to the image first (module docstring).
    A polygon with fewer than 3 points has no area: the Jaccard is then 0.  Two polygons with no
    area at all (both entirely out of the image) also give 0.
    """
    a = np.asarray(a, np.float64).reshape(-1, 2)
    b = np.asarray(b, np.float64).reshape(-1, 2)
    if len(a) < 3 or len(b) < 3:
        return 0.0
    box_a, box_b = _box(a), _box(b)
    if (box_a[2] <= box_b[0] or box_b[2] <= box_a[0] or box_a[3] <= box_b[1]
            or box_b[3] <= box_a[1]):
        return 0.0  # disjoint bounding boxes
    grid = _grid([box_a, box_b], image_size)
    if grid is None:
        return 0.0
    mask_a, mask_b = _raster(a, grid), _raster(b, grid)
    union = np.count_nonzero(mask_a | mask_b)
    if union == 0:
        return 0.0
    return float(np.count_nonzero(mask_a & mask_b) / union)


def inside_fraction(polygon: np.ndarray, image_size: Tuple[int, int]) -> float:
    """Fraction of the polygon's area that lies inside the image (width, height)."""
    polygon = np.asarray(polygon, np.float64).reshape(-1, 2)
    if len(polygon) < 3:
        return 0.0
    x_min, y_min, x_max, y_max = _box(polygon)
    if x_min >= 0 and y_min >= 0 and x_max <= image_size[0] and y_max <= image_size[1]:
        return 1.0  # the whole polygon is in view: no need to rasterise
    grid = _grid([_box(polygon)], None)
    if grid is None:
        return 0.0
    x0, y0, scale, width, height = grid
    mask = _raster(polygon, grid)
    total = np.count_nonzero(mask)
    if total == 0:
        return 0.0
    # the same cells, restricted to those whose centre lies inside the image
    xs = x0 + (np.arange(width) + 0.5) / scale
    ys = y0 + (np.arange(height) + 0.5) / scale
    inside_x = (xs >= 0) & (xs < image_size[0])
    inside_y = (ys >= 0) & (ys < image_size[1])
    inside = np.count_nonzero(mask & inside_y[:, None] & inside_x[None, :])
    return float(inside / total)


# ---------------------------------------------------------------------------------------------
# Confusion tables

def frame_outcome(present: bool, claimed: bool, jaccard_value: Optional[float], threshold: float,
                  rule: str) -> Dict[str, int]:
    """The counts one frame adds to the confusion table at ``threshold`` under ``rule``.

    strict: present & claimed & J >= t -> TP; present & claimed & J < t -> FP and FN;
            present & not claimed -> FN; absent & claimed -> FP; absent & not claimed -> TN.
    thesis: the same, except present & claimed & J < t -> "ignored" (neither TP, FP nor FN;
            the thesis's tables 6-31 drop these frames; counting them keeps them visible).
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}")
    if present and claimed:
        if jaccard_value is not None and jaccard_value >= threshold:
            return {"TP": 1}
        return {"FP": 1, "FN": 1} if rule == "strict" else {"ignored": 1}
    if present:
        return {"FN": 1}
    if claimed:
        return {"FP": 1}
    return {"TN": 1}


def confusion(frames: Iterable[Tuple[bool, bool, Optional[float]]], threshold: float,
              rule: str) -> Dict[str, int]:
    """TP, FP, FN, TN and ignored over (present, claimed, jaccard) per frame."""
    counts = {"TP": 0, "FP": 0, "FN": 0, "TN": 0, "ignored": 0}
    for present, claimed, value in frames:
        for key, n in frame_outcome(present, claimed, value, threshold, rule).items():
            counts[key] += n
    return counts


def detection_scores(counts: Dict[str, int]) -> Dict[str, Optional[float]]:
    """Precision, recall, accuracy and F1 of a confusion table (None where undefined).

    P = TP/(TP+FP), R = TP/(TP+FN), accuracy = (TP+TN)/(TP+FP+FN+TN) (the "ignored" frames are
    not counted), F1 = 2TP/(2TP+FP+FN), which is the harmonic mean of P and R and is 0 (not
    undefined) when TP = 0 but FP + FN > 0.
    """
    tp, fp, fn, tn = counts["TP"], counts["FP"], counts["FN"], counts["TN"]

    def ratio(num, den):
        return None if den == 0 else num / den

    return {"precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn),
            "accuracy": ratio(tp + tn, tp + fp + fn + tn), "f1": ratio(2 * tp, 2 * tp + fp + fn)}


# ---------------------------------------------------------------------------------------------
# Statistics, phases, recovery

def summary_stats(values: Iterable[float]) -> Dict[str, Optional[float]]:
    """n, mean, std (population), min, max, median and p99 of ``values`` (None when empty)."""
    array = np.asarray([float(v) for v in values], np.float64)
    if array.size == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None, "median": None,
                "p99": None}
    return {"n": int(array.size), "mean": float(array.mean()), "std": float(array.std()),
            "min": float(array.min()), "max": float(array.max()),
            "median": float(np.median(array)), "p99": float(np.percentile(array, 99))}


def runs_of(phases: Sequence[str], phase: str = "tracking") -> List[Tuple[int, int]]:
    """(start index, length) of every run of consecutive entries equal to ``phase``."""
    runs = []
    start = None
    for index, value in enumerate(list(phases) + [None]):
        if value == phase and start is None:
            start = index
        elif value != phase and start is not None:
            runs.append((start, index - start))
            start = None
    return runs


def recovery_events(frames: Sequence[int], hidden: Sequence[bool], half_visible: Sequence[bool],
                    recovered: Sequence[bool]) -> List[Dict[str, Optional[int]]]:
    """Recovery after total occlusion or out-of-view, from per-frame flags (frames in order).

    An event starts at the first half-visible frame after one or more hidden (TO/OFV) frames.  It
    ends at the first frame from there on whose claimed AC has Jaccard >= RECOVERY_JACCARD
    (``recovered``): ``frames`` = that frame number minus the start frame (0 = recovered at once).
    If the AC is hidden again, or the sequence ends, first, the event is not recovered
    (``frames`` None) and ``window`` says how many frames the tracker had.
    """
    events = []
    lost = False
    event = None
    for frame, is_hidden, is_half, is_recovered in zip(frames, hidden, half_visible, recovered):
        if event is not None:
            if is_recovered:
                event.update(recovered_at=frame, frames=frame - event["visible_again"])
                events.append(event)
                event = None
            elif is_hidden:
                event["window"] = frame - event["visible_again"]
                events.append(event)
                event = None
        if is_hidden:
            lost = True
        elif lost and is_half and event is None:
            lost = False
            event = {"visible_again": frame, "recovered_at": None, "frames": None, "window": None}
            if is_recovered:
                event.update(recovered_at=frame, frames=0)
                events.append(event)
                event = None
    if event is not None:
        event["window"] = frames[-1] - event["visible_again"] + 1
        events.append(event)
    return events
