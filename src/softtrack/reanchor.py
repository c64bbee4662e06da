"""Re-anchoring: the tracked AC's outline redrawn where the surgeon's template aligns with it.

Tracking moves the AC from frame to frame, so its error accumulates: while an instrument covers
part of it, the few trackers at the uncovered edge decide the motion of all of it, and once the
instrument has gone the AC keeps the drift (on real1 the fully visible AC stayed at Jaccard
0.60-0.70 for 70 frames after the instrument left). The surgeon's template does not drift: it is
the tissue as drawn. So, every few frames of tracking, when the AC is (almost) uncovered, its
appearance patch is aligned with the current frame from where tracking says the AC is
(softtrack.reinit.align_from: Lucas-Kanade of the patch's corners, a deformable fit, the block
check), and when the aligned AC looks as the template, overlaps the tracked AC and looks more as
the template than the tracked AC does, the track's reference outline becomes the one that the
track's own motion takes onto the aligned AC. The trackers and the motion stay as they were: only
the outline they carry is corrected, and the next frames move the corrected one.

:func:`reanchor` is a pure function; the realtime worker runs it (softtrack.reinit_worker) and
the tracker adopts its result in a later frame of the same track (softtrack.tracker). Not in the
thesis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import cv2
import numpy as np

from softtrack import appearance, geometry, motion_model
from softtrack.config import TrackerConfig
from softtrack.model_buffer import Template
from softtrack.preprocess import Processed
from softtrack.reinit import align_from

#: points on each outline for the first guess's correspondence
_OUTLINE_SAMPLES = 64


@dataclass
class Reanchored:
    """Where the template aligned, and the reference outline that puts the AC there."""
    ref_polygon: np.ndarray  #: the track's new reference outline (its reference frame's px)
    polygon: np.ndarray  #: the aligned AC, in the frame it was aligned in (processed px)
    score: float  #: share of its blocks that look as in the template


def resample_outline(polygon: np.ndarray, n: int = _OUTLINE_SAMPLES) -> np.ndarray:
    """(n, 2): ``n`` points evenly spaced along the closed outline, from its first vertex on."""
    poly = np.asarray(polygon, np.float64).reshape(-1, 2)
    closed = np.vstack([poly, poly[:1]])
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    t = np.linspace(0.0, along[-1], n, endpoint=False)
    return np.stack([np.interp(t, along, closed[:, 0]), np.interp(t, along, closed[:, 1])], axis=1)


def outline_correspondence(source: np.ndarray, target: np.ndarray
                           ) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Corresponding points of outlines ``source`` and ``target``, both resampled evenly from
    their first vertices (``target`` reversed, its first vertex kept, when the two turn opposite
    ways), and the least-squares homography between them; None when none fits.

    The first vertices correspond: every AC of a track descends from the drawn polygon (split
    edges keep the drawn vertices first, motions and homographies move vertices in order). A
    search over cyclic shifts instead picked, on the issue's pentagon, a correspondence turned by
    one vertex (a near-symmetric outline fits itself turned about as well), a first guess 70
    degrees off from which the alignment found nothing."""
    a = resample_outline(source)
    b = resample_outline(target)
    if geometry.signed_area(a) * geometry.signed_area(b) < 0:
        b = np.vstack([b[:1], b[:0:-1]])
    h, _ = cv2.findHomography(a.astype(np.float32), b.astype(np.float32), 0)
    if h is None or not np.all(np.isfinite(h)):
        return None
    return a, b, h


def reanchor(template: Template, polygon: np.ndarray, motion, frame: Processed, config: TrackerConfig,
             instruments: Optional[np.ndarray] = None, from_template_frame: bool = False
             ) -> Tuple[Optional[Reanchored], str]:
    """The template's AC aligned with ``frame`` from where the tracked AC ``polygon`` is (moved
    there from its reference frame by ``motion``, a softtrack.motion_model.Motion), and the
    reference outline that ``motion`` takes onto it; (None, why) when the template has no patch,
    the alignment fails or less than ``reanchor_min_score`` of its blocks look as the template
    (``instruments``: the frame's pixels not compared), or it overlaps the tracked AC by less
    than ``reanchor_min_overlap`` (the alignment went elsewhere: not a correction of this AC), or
    it looks no more as the template than the tracked AC (by ``reanchor_min_gain``). The tracked
    AC's look is that of ``motion`` itself when its reference frame is the template's
    (``from_template_frame``: the surgeon's own track), else that of a thin-plate spline taking
    the template's outline onto the tracked one (blind to deformation inside the outline, so it
    looks worse than the tracked AC is: redrawn more readily)."""
    if template is None or template.patch is None:
        return None, "no template patch"
    outlines = outline_correspondence(template.polygon, polygon)
    if outlines is None:
        return None, "no first guess"
    aligned, why = align_from(template.patch, template.polygon, outlines[2], frame, config, instruments)
    if aligned is None:
        return None, why
    if aligned.score < config.reanchor_min_score:
        return None, f"{aligned.score:.2f} of the blocks match (need {config.reanchor_min_score:.2f})"
    overlap = geometry.polygon_jaccard(aligned.polygon, polygon)
    if overlap < config.reanchor_min_overlap:
        return None, f"overlaps the tracked AC by {overlap:.2f} (need {config.reanchor_min_overlap:.2f})"
    # does the aligned AC look more as the template than the tracked one? The block score cannot
    # tell (both pass it at Jaccard 0.83 and 0.92 on real3); the correlation of all their pixels
    # is finer
    as_tracked = motion if from_template_frame else motion_model.fit(outlines[0], outlines[1],
                                                                     config.replace(motion_model="tps"))
    if as_tracked is not None:
        tracked = appearance.agreement(template.patch, template.patch.to_patch(template.polygon), as_tracked,
                                       frame.gray, config.refind_block, config.refind_block_ncc, instruments)
        if aligned.ncc < tracked.ncc + config.reanchor_min_gain:
            return None, (f"looks no more as the template than the tracked AC (correlation {aligned.ncc:.3f} "
                          f"against {tracked.ncc:.3f})")
    try:
        ref = np.asarray(motion.inverse(aligned.polygon), np.float64)
    except np.linalg.LinAlgError:
        return None, "the track's motion has no inverse"
    if not np.all(np.isfinite(ref)):
        return None, "the track's motion has no inverse"
    return Reanchored(ref, aligned.polygon, aligned.score), "ok"
