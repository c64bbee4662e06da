"""The one place for softtrack's tracker parameters and their defaults.

The defaults are the ``realtime`` preset.  Every one is the thesis's value (its chapter 4) except
those in ``THESIS_OVERRIDES``, whose comments say why softtrack departs from the thesis.  The
command line, the ROS nodes (as private parameters of the same names) and the benchmarks all read
this dataclass; nothing else holds a default.

Two presets exist:

* ``realtime`` (the default): re-initialization runs in a background worker so that no frame waits
  for it, and re-initialization places the polygon by a RANSAC homography of the best matching
  template (more exact than a Chan-Vese contour) with the faster AKAZE features.
* ``thesis``: the thesis's pipeline as published: synchronous re-initialization, KAZE everywhere,
  convex hull + morphological Chan-Vese contour as the new active constraint.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any, Dict, Mapping

MODES = ("realtime", "thesis")

#: Where the realtime preset (the dataclass defaults) departs from the thesis, the thesis's value.
THESIS_OVERRIDES: Dict[str, Any] = {
    "detector": "kaze",
    "feature_image": "edges",
    "reinit_method": "chan_vese",
    "lk_fb_threshold": 0.0,
    "ransac_threshold": 25.0,
    "replenish_fraction": 0.0,
    "lk_window": 31,
    "max_trackers": 10000,
    "scene_recovery": False,
    "exits_are_not_losses": False,
    "reacquire_max_area_change": 0.0,
    "max_refind_hops": 0,
    "motion_model": "homography",
    "occlusion_prior_radius": 0.0,
    "fill_empty_radius": 0.0,
    "instrument_masking": False,
    "refind_deformable": False,
    "track_min_blocks": 0.0,
    "refind_align_tight": False,
    "reanchor_interval": 0,
    "surround_width": 0.0,
    "track_horizon_distance": 0.0,
    "refind_hold_covered": 1.0,
    "ransac_keep_previous": False,
    "instrument_jump_threshold": 0.0,
    "drift_max_shift": 0.0,
    "frame_area_change": 0.0,
    "instrument_ac_margin": 0.0,
    "min_in_view": 0.5,
}
DETECTORS = ("kaze", "akaze")
REINIT_METHODS = ("homography", "chan_vese")
MOTION_MODELS = ("homography", "mls", "tps")  # softtrack.motion_model.MOTION_MODELS


@dataclass
class TrackerConfig:
    # --- which pipeline ----------------------------------------------------------------------
    #: "realtime": re-initialization in a background worker; "thesis": synchronous, as published.
    mode: str = "realtime"
    #: how much the realtime worker lowers its thread's priority (Linux nice, 0-19): template
    #: extraction and re-initialization then take the CPU the frames leave, not the frames' share.
    worker_nice: int = 10
    #: feature detector/descriptor for trackers, templates and re-initialization.
    detector: str = "akaze"
    #: how re-initialization turns the matched cluster into a polygon.
    reinit_method: str = "homography"

    # --- 1. pre-processing ----------------------------------------------------------------------
    scale: float = 0.5  #: resize factor of the input frame
    #: what CLAHE, gamma and the Gaussian are applied to: "color" (CLAHE on Lab's L, gamma and blur
    #: on the three channels, then gray: the thesis, and the default), "lightness" (Lab's L only) or
    #: "gray" (the gray image). The one-channel variants save the Lab -> BGR conversion and two
    #: thirds of the gamma and blur (~2 ms a frame at 640x360 on one core; `softtrack bench`
    #: median 12.4-13.9 ms with "lightness", 14.8-16.7 with "color", 23 Dec). On the tuning
    #: scenes real1/real2 (tools/loss_reasons.py --fps 25, 6-10 paced runs each, 23 Dec)
    #: "lightness" gave mean J 0.671 / 0.613, "color" 0.671 / 0.603, "gray" 0.683 / 0.603, each
    #: within the spread of runs of one variant on real1 (0.57-0.77); and with "lightness" the AC
    #: of test_instruments' real clip grows by 35 % on the frame the irrigator leaves and stays at
    #: J 0.70 (claimed), and holding the occlusion prior one frame longer, which cures that, made a
    #: wrong template re-find on the simulator's exp4 (J 0.62, 125 frames). Kept "color"
    #: (docs/results.md, "The enhancement on one channel"). Rechecked on 25 Dec with the code
    #: of then (loss_reasons --fps 25, two runs): "lightness" real1 0.830/0.828 against
    #: 0.853-0.857 (claimed where the instrument covers under half 94.3/93.5 % against
    #: 95.5-96.3: under the 95 % target), real2 0.861/0.864 against 0.873, exp4 0.883 against
    #: 0.913; real3/real4 the same. Kept "color" ("The enhancement on one channel, again")
    enhance_on: str = "color"
    clahe_clip_limit: float = 3.0  #: CLAHE on the L channel of Lab, or on the gray image
    clahe_tiles: int = 8  #: CLAHE tile grid (tiles x tiles)
    gamma: float = 0.5  #: gamma correction, out = in ** gamma (brightens dark tissue)
    gaussian_ksize: int = 5  #: Gaussian blur kernel, pixels
    #: Canny hysteresis thresholds as fractions of the frame's largest gradient magnitude (the
    #: normalisation of MATLAB's edge(..., 'canny', [low high]), which the thesis used).
    canny_high: float = 0.0783
    canny_low: float = 0.0313

    # --- 2. features --------------------------------------------------------------------------
    #: what features are detected and described on: "edges", the enhanced edges (thesis), or
    #: "gray", the equalized gray image: on simulated and real tissue it gives 3-5x more correct
    #: matches under blur and zoom, which is what re-initialization lives on.
    feature_image: str = "gray"
    kaze_threshold: float = 1e-4
    kaze_octaves: int = 3
    kaze_octave_layers: int = 3
    akaze_threshold: float = 1e-4  # not in the thesis: AKAZE's counterpart of the KAZE threshold
    #: at most this many trackers are started (strongest first); bounds LK time (thesis: no bound).
    max_trackers: int = 150
    #: features kept per template and per frame for matching (strongest first); bounds matching time.
    max_template_features: int = 400
    max_frame_features: int = 3000

    # --- 3. Lucas-Kanade and homography -------------------------------------------------------
    #: LK window, lk_window x lk_window (thesis: 31; 21 follows local deformation as well or better
    #: on the simulator's scenes and costs half as much)
    lk_window: int = 21
    lk_levels: int = 4  #: pyramid levels (OpenCV maxLevel = levels - 1)
    lk_max_iterations: int = 30
    #: forward-backward error (px) above which a tracker dies (thesis: none, 0 = off).
    lk_fb_threshold: float = 2.0
    #: RANSAC reprojection threshold of the frame-to-frame homography, px of the processed frame
    #: (thesis: 25; so loose that trackers on a passing instrument pull the AC along).
    ransac_threshold: float = 6.0
    #: tracking: the previous frame's homography competes with RANSAC's as the motion's rigid prior,
    #: and is kept when at least as many trackers agree with it (thesis: RANSAC's alone). RANSAC is
    #: a random search that stops once it is confident enough, and on deforming tissue several
    #: locally rigid subsets are about as large: on real1 (tools/loss_reasons.py --fps 25, frame
    #: 210, 25 Dec 2026) the trackers moved 0.2 px from the frame before, 94 of 138 agreed with
    #: that frame's homography, RANSAC returned a projective one that 73 did and that put the AC
    #: at 3x its area, and the deformable fit on that prior claimed it at 1.3x, J 0.90 -> 0.67
    #: (test_motion_model.py replays those trackers). Where the jump did not happen it changes
    #: little (same tool, two runs each, off -> on, with reanchor_min_gain 0.05): real1
    #: 0.872/0.865 -> 0.864/0.859, real2 0.873 -> 0.873, held-out real3 0.853 -> 0.853, real4
    #: 0.856 -> 0.855/0.856; kept for the wrong claim it prevents
    ransac_keep_previous: bool = True
    #: when live trackers fall below this fraction of those started, new ones are detected inside
    #: the AC while tracking still holds (thesis: never, 0 = off); their positions in the reference
    #: frame come from the inverse homography, so the AC does not drift.
    replenish_fraction: float = 0.9
    # --- instruments (softtrack.instruments) ------------------------------------------------
    #: an instrument mask of every frame (thesis: none): no tracker starts on it (initial,
    #: replenished, re-claimed, scene corners), and trackers it covers are occluded, not lost
    #: (no vote on the motion, not counted against min_live_fraction). It replaces a rule of HSV
    #: saturation >= 0.15 for tissue, which on davinci_stereo/tools 0021-0036 (left and right, at
    #: scale 0.5) found 0.46 of the drawn instrument pixels at precision 0.90; this mask finds 0.74
    #: at 0.52 (tools/bench_instrument_mask.py; the drawn masks are loose: precision is a lower bound)
    instrument_masking: bool = True
    #: instrument candidates: Lab a* (OpenCV's 8-bit scale minus 128) below this. This and the three
    #: below: on tools 0005-0020 (both views) the grid point of tools/bench_instrument_mask.py --tune
    #: with the largest recall at precision >= 0.60 (0.91 at 0.61)
    instrument_max_redness: float = 8.0
    #: the candidates' opening, a disc of this share of the frame's diagonal: removes specular
    #: highlights and grey speckle of shadowed tissue
    instrument_opening: float = 0.02
    #: the smallest candidate region kept, a share of the frame's area
    instrument_min_area: float = 0.015
    #: the regions grown by this share of the frame's diagonal: rims, blurred edges, shadows;
    #: tools 0005-0020, whose masks are drawn with a band of tissue around each instrument
    instrument_margin: float = 0.055
    #: a tracker LK still follows is occluded only on the instruments grown by this share of the
    #: frame's diagonal (one lost near the wider margin is occluded too), and the AC's
    #: occluded_fraction is measured on them. On the 42 % irrigator test (davinci_stereo/clip,
    #: test_instruments) 0.0275 let trackers on the irrigator's transparent tip drag the AC (J 0.83
    #: against the clip without it), 0.04 kept J >= 0.96. On real1 (seed 0, one run each) the wide
    #: margin here gave mean J while visible 0.49 and the AC claimed in 63 % of the in-view frames
    #: with the instrument under half of it; 0.04: 0.76 and 90 %; no masking: 0.65 and 86 %
    instrument_cover_margin: float = 0.04
    #: a tracker LK followed that an instrument was within an LK window of (in this frame or the
    #: last) is occluded, not followed, when its move from the last frame departs by more than this
    #: many px from the frame-to-frame homography of the trackers seen (RANSAC at this threshold):
    #: the instrument's edge dragged its window (softtrack.instruments.dragged_trackers; 0 = off;
    #: thesis: no instrument masking). Tissue deforms little from one frame to the next; the
    #: tracker's move since the reference frame may depart from one homography by much more. Chosen
    #: with tools/tracker_errors.py and tools/loss_reasons.py --fps 25 (25 Dec 2026; docs/results.md,
    #: "Trackers dragged by the instrument's edge"): on real4, used to find the failure, trackers 35-48
    #: px off their tissue voted on the motion under the irrigator (at most 9 px with 2); the
    #: trackers set aside were 4.4-4.7 px off (median) on real1, real3 and real4. Mean J while
    #: visible (two runs each, identical) tuning real1 0.880 -> 0.875, real2 0.883 (unchanged),
    #: held-out real3 0.859 -> 0.870, real4 0.868 -> 0.887; simulator exp2 0.918 -> 0.920, exp3
    #: 0.763 -> 0.773, exp5 0.907 -> 0.908, exp1 0.974 (unchanged), exp4 0.934 -> 0.927 (one run);
    #: no frame claimed below J 0.7. 3 px: real4 0.861.
    instrument_jump_threshold: float = 2.0
    #: both margins above are at most this share of the AC's size (sqrt of the drawn AC's area;
    #: 0 = no cap): a share of the frame can be most of a small AC, and an instrument at its edge
    #: then leaves it too few trackers (real2-4: AC 47 px, margins 16/23 px at 320x256). Not the
    #: default: the scenes do not agree (17 Dec, seed 0, 300 frames, --fps 25, load 5-9; repeated
    #: runs of one setting differ by up to 0.14 of mean J). Mean J while visible / F1@0.8 strict,
    #: none -> 0.4: tuning real1 0.57-0.69 / 0.40-0.47 -> 0.59 / 0.36, real2 0.41 / 0.21 -> 0.70 /
    #: 0.77; held out real3 0.59-0.65 / 0.52-0.60 -> 0.79 / 0.72, real4 0.42-0.53 / 0.33-0.66 ->
    #: 0.69 / 0.60 (recovery after the blackout 9-25 -> 1 frames); simulator exp1-5 mean 0.866 /
    #: 0.881 -> 0.871 / 0.832 (exp4 F1@0.8 0.80 -> 0.66). 0.25: real4 and exp5 worse, real3's
    #: F1@0.8 0.52-0.60 -> 0.29-0.30. A capped margin also seeds more trackers on what the colour
    #: rule misses of an instrument (tools frame 0012).
    #: 25 Dec 2026 (fifth session), with the code of that day: 0.25 chosen, with min_in_view 0.6
    #: (below), on the real-texture scenes (tools/loss_reasons.py --fps 25, seed 0, one run each;
    #: docs/results.md, "Small ACs keep trackers next to the instrument"): mean J while visible
    #: tuning real1 0.897 -> 0.896, real2 0.887 -> 0.892; held-out real3 0.881 -> 0.881, real4
    #: 0.895 -> 0.912; simulator exp1-5 0.986/0.919/0.756/0.920/0.905 -> 0.984/0.962/0.803/0.933/
    #: 0.914; no frame claimed below J 0.7. Alone (min_in_view 0.5) it claimed real4's frame 230,
    #: leaving the view, at J 0.699 in two runs of two; 0.4: real2 and real4 frame 230 at 0.56 / 0.68.
    #: (real4 was looked at to choose min_in_view: not strictly held out for that one)
    instrument_ac_margin: float = 0.25
    min_homography_points: int = 8
    #: trackers that leave the image are out of view, not lost: they do not count towards the
    #: failure fraction (thesis: they do, so an AC sliding out of view fails at 20 % outside)
    exits_are_not_losses: bool = True
    #: how the AC moves with its trackers (softtrack.motion_model): "homography" (one RANSAC
    #: homography: the thesis), or that homography as the rigid prior plus a smooth residual
    #: displacement field so that the polygon's vertices follow the tissue's local motion: "mls"
    #: (moving least squares, affine) or "tps" (regularised thin-plate spline). Chosen on real
    #: frames under known non-rigid warps (tools/eval_motion_model.py: surgt_stereo left 0000 and
    #: davinci_stereo clip 0000, 3 warps each, 120 frames, realtime, 17 Dec): mean Jaccard
    #: homography 0.851 (lost the AC once), mls 0.940, tps 0.968, best-homography bounds
    #: 0.928-0.948; held out (surgt right 0009, davinci clip 0120): 0.880 / 0.943 / 0.970.
    #: On the real-texture benchmark (softtrack.sim.realwarp, seed 0) tps against homography:
    #: real1 0.769 / 0.725, real2 0.582 / 0.550 (there the instrument and blackout dominate).
    motion_model: str = "tps"
    #: the tracking step refuses a motion whose homography sends a line within this many AC sizes
    #: (square root of the reference AC's area) of an AC vertex to infinity: a strongly projective
    #: warp. 0: refused whenever that line passes between the image origin and the AC (the check
    #: before 24 Dec 2026, kept by the thesis mode), which depends on where the AC is in the image:
    #: on real1 the refused warps' lines were 1.9-6.0 AC sizes from the AC's centre, orientation
    #: kept, area 0.7-1.9x, and each refusal lost the AC for 3-5 frames. Chosen on the real-texture
    #: tuning scenes (tools/loss_reasons.py --fps 25, seed 0, 300 frames, 24 Dec 2026), 0 -> 1:
    #: real1 mean J while visible 0.81-0.84 (four runs) -> 0.861 / 0.865 / 0.863, AC claimed where
    #: the instrument covers under half of it 91-95 % -> 96.7 / 97.2 / 96.7 %; real2 unchanged
    #: (0.872, 98.3 %, three runs); no frame claimed below J 0.7 in any run. 2 refused warps the
    #: origin rule followed: real2 0.862-0.866, the simulator's exp2 0.935-0.939 -> 0.920 / 0.922
    #: (1: 0.938 / 0.939). Held out, two runs: real3 unchanged (0.848), real4 0.848 -> 0.861 / 0.855.
    track_horizon_distance: float = 1.0
    #: the tracking step refuses an AC whose area is more than this factor larger or smaller than
    #: in the frame before (0 = off; thesis: no such check). Tissue does not halve in 40 ms: the
    #: truth's largest change from one frame to the next is 1.22 over the simulator's scenes (exp4)
    #: and 1.17 over the real-texture ones (real1's zoom); on real2, leaving the view, one fit with
    #: every tracker followed shrank the AC to 0.56 of the truth in one frame and was claimed at
    #: J 0.56 (25 Dec 2026, fifth session; docs/results.md, "An AC that halves in one frame").
    #: Assumes about 25 frames a second: at much lower rates real motion may trip it.
    frame_area_change: float = 1.5
    #: deformable models: a tracker whose residual from the homography exceeds this fraction of
    #: the AC's size (square root of its trackers' hull area) does not vote on the field (tuning
    #: scenes, an earlier version of the outlier filter: 0.15 0.960, 0.25 0.964, 0.4 0.965)
    deform_max_residual: float = 0.25
    #: deformable models: the field's smoothing, "mls": the weights' softening length as a
    #: fraction of the AC's size; "tps": the spline's regularisation (AC size units squared).
    #: Tuning scenes, tps: 0.03 0.968, 0.1 0.964 (earlier version: 0.3 0.956, 1.0 0.942).
    deform_stiffness: float = 0.03
    #: the occlusion prior (softtrack.track.hidden_anchors; thesis: none): where an instrument
    #: covers the AC and no live tracker is within this share of the AC's size, the nodes of an
    #: occlusion_prior_grid x occlusion_prior_grid grid over the AC keep the shape it had there in
    #: the frame before, moved by the live trackers' similarity, and join the motion fit (0 = off).
    #: Chosen on the real-texture scenes (softtrack.sim.realwarp, seed 0, 300 frames;
    #: tools/loss_reasons.py --fps 25, 22 Dec 2026; docs/results.md, "The occlusion prior"): frames
    #: claimed below J 0.7 over real1-4, per run, 104 and 154 without it, 40-59 in four runs of
    #: 0.15 (0.25: 73 and 67; 0.08: 51 and 81); mean J while visible 0.624 -> 0.669 (held-out real3
    #: 0.72/0.70 -> 0.79-0.81, real4 unchanged at 0.59). The simulator's exp2 0.92/0.91 -> 0.92-0.93,
    #: exp5 0.883 -> 0.878. Anchoring also where the AC is out of view, or wherever no tracker is
    #: near, cost exp5 0.03 of J and exp2 up to 48 frames below 0.7.
    occlusion_prior_radius: float = 0.15
    occlusion_prior_grid: int = 6
    #: an occluded tracker coming back from under an instrument is placed by the rigid prior and,
    #: when this is > 0, then looked for by its look in the track's reference frame
    #: (softtrack.track.reacquire: LK from that frame's image, from the prior's guess) and kept
    #: where it is found when the backward pass lands within this many px of where it started (0:
    #: the prior's guess alone, as the thesis would, had it instrument masking). Measured, not
    #: adopted (tools/tracker_errors.py and tools/loss_reasons.py --fps 25, 25 Dec 2026;
    #: docs/results.md, "Trackers back from under the instrument"): 1.0 put real1's trackers back
    #: at frame 110 at 0.88 px from their tissue (median; 3.08 by the prior alone), but mean J
    #: while visible went 0.880 -> 0.874 on real1 (the re-anchoring, which had redrawn the outline
    #: onto the prior's error, no longer did), real2 0.883 -> 0.885, held-out real3 0.859 -> 0.862,
    #: real4 0.868 -> 0.869; no frame claimed below J 0.7 either way.
    uncover_fb_threshold: float = 0.0
    #: drift correction (softtrack.track.correct_drift; thesis: none): on frames of the drawing's
    #: own track each live tracker is looked for by its look in the drawing's frame, this
    #: frame warped into it by the last motion, and moved there when a backward pass confirms it
    #: within drift_fb_threshold px and the move is at most drift_max_shift px (processed frame;
    #: 0 = off). That track is then not re-anchored (its outline is the drawn one). Frame-to-frame
    #: LK drifts, and trackers back from under an instrument start where the motion puts them: on
    #: real1 3 px from their tissue (median) for the rest of the track (tools/tracker_errors.py),
    #: 0.37-0.65 px with the correction (frames 120-170). Chosen on the real-texture scenes
    #: (tools/loss_reasons.py --fps 25, one run each, 25 Dec 2026): mean J while visible, 0 -> 12
    #: corrected on every frame, real1 0.869 -> 0.896,
    #: real2 0.883 -> 0.889, held-out real3 0.870 -> 0.876, real4 0.887 -> 0.902; before the
    #: blackout (the drawing's track) 0.905 / 0.901 / 0.893 / 0.902 -> 0.930 / 0.911 / 0.902 /
    #: 0.926 against best-homography bounds there of 0.921 / 0.923 / 0.910 / 0.922; no frame
    #: claimed below J 0.7. Simulator exp2 / exp3 0.920 / 0.746 -> 0.918 / 0.750. On re-found
    #: tracks too (their re-find frame as the reference) real4's AC, leaving the view, was claimed
    #: at J 0.68 in both runs (0.80 without), so re-found tracks are not corrected; the cause is
    #: not established (docs/results.md, "Drift correction"). 12 px and 1 px are the first values
    #: tried, not tuned. drift_every: the correction runs on every drift_every-th frame of the
    #: track (it costs about 7 ms a frame at 640x512). Every frame / every 2nd / every 3rd, one
    #: run each (same command and day): real1-4 mean J 0.896/0.889/0.876/0.902, 0.888/0.890/
    #: 0.873/0.894, 0.893/0.885/0.879/0.891; before the blackout 0.930/0.911/0.902/0.926, 0.925/
    #: 0.910/0.900/0.928, 0.929/0.905/0.905/0.924: within the runs' spread. `softtrack track` on
    #: real1, frames 0-180 (the drawing's track), ms median 30.4 every frame, 22.2 every 3rd, 22.2
    #: without the correction.
    drift_max_shift: float = 12.0
    drift_fb_threshold: float = 1.0
    drift_every: int = 3
    #: tissue of the AC without trackers (softtrack.track.fill_empty; thesis: never filled): in
    #: the first fill_empty_frames frames of a track, where an anchor of that grid is seen (in view,
    #: no instrument over it) and no live tracker is within this share of the AC's size, new corner
    #: trackers start around it (0 = off). An AC re-found beside an instrument has none where the
    #: instrument was, and drifts there once it has gone (real2 frames 112-134: J 0.88 -> 0.61,
    #: fully visible). Chosen on the real-texture scenes (tools/loss_reasons.py --fps 25, 22 Dec
    #: 2026; docs/results.md, "Trackers for the tissue"), with the occlusion prior at 0.15: frames
    #: claimed below J 0.7 over real1-4 a run 40-59 -> 17, 32, 4 and 4 (four runs each); mean J
    #: while visible 0.669 -> 0.699; simulator exp2 0.92-0.93 -> 0.89-0.93, exp3 without its
    #: wrong mode in two runs, exp5 0.878 -> 0.891. Filling at any age
    #: of a track pinned new trackers to the drift: real1 held at J 0.68-0.70 for 70 frames
    #: (25-87 frames below 0.7 in three runs of four); 0.25 put trackers on the irrigator's edge
    #: (real3 128-129 frames below 0.7); 25 frames: real4 66 and 100.
    fill_empty_radius: float = 0.15
    fill_empty_frames: int = 50
    #: trackers on the tissue around the AC (softtrack.track.surround_points; thesis: none): with
    #: every track, up to surround_trackers corners start in an annulus surround_width of the AC's
    #: size wide around it (off the instruments) and are tracked and vote on its motion like its
    #: own (0 = off). Tissue is continuous: where an instrument covers the AC's own trackers, those
    #: around it still follow the motion of the covered part's neighbourhood on every side, and
    #: the outline lies between trackers instead of beyond them. Chosen on the real-texture scenes
    #: (softtrack.sim.realwarp, seed 0, 300 frames; tools/loss_reasons.py --fps 25, 24 Dec 2026;
    #: docs/results.md, "Trackers around the AC"), with min_visible_fraction 0.25: mean J while
    #: visible (unclaimed frames 0) real1 0.743 -> 0.830/0.834, real2 0.616 -> 0.873 (twice),
    #: held-out real3 0.840 -> 0.842/0.843, real4 0.684 -> 0.853 (twice; with the ring's clearance
    #: from the instruments below, once: 0.845/0.876/0.842/0.852); AC claimed where the
    #: instrument covers under half of it 84/74/95/74 % -> 92/97/97/95 %; frames claimed below
    #: J 0.7 19/0/0/0 -> 0/2/0/0. Width 0.25: real1 0.649, 122 frames below 0.7; 0.5 (half, as many
    #: or twice the AC's own count): real1 0.745-0.856, real2 0.679-0.867, real4 0.642-0.860, the
    #: widest spread; 1.0: real4 0.79. Simulator exp1-5
    #: 0.972/0.931/0.751/0.861/- -> 0.983/0.913/0.772/0.861/0.908 (final code: 0.983/0.934/0.793/
    #: 0.885/0.905). At 1280x720 (softtrack bench) the AC has 150 trackers of its own; with the 80
    #: more the median frame took 17.1-18.2 ms against 16.4-18.5 without, the same day. A ring
    #: corner keeps twice instrument_margin from the instruments (surround_points)
    surround_width: float = 0.75
    surround_trackers: int = 80
    #: re-anchoring (softtrack.reanchor; thesis: never): every reanchor_interval frames of a
    #: track (0 = never), when instruments cover at most reanchor_max_covered of the AC, the
    #: realtime worker aligns the surgeon's template with the tracked AC. The track's outline is
    #: redrawn onto the aligned AC (its trackers kept) when at least reanchor_min_score of the
    #: aligned AC's blocks match the template, it overlaps the tracked AC by at least
    #: reanchor_min_overlap (Jaccard) and the correlation of all its pixels with the template
    #: beats the tracked AC's by reanchor_min_gain: the drift that tracking under an instrument
    #: leaves, or a wrong re-find, is corrected once the instrument has gone. The tracked AC's
    #: look: the track's own motion on the surgeon's track, else a thin-plate spline of its
    #: outline. Chosen on the real-texture scenes (tools/loss_reasons.py --fps 25, three runs
    #: each, 24 Dec 2026; docs/results.md, "Re-anchoring"). Mean J while visible, frames below
    #: J 0.7 a run, without -> with: tuning real1 0.769-0.780, 4/4/4 -> 0.747-0.766, 6/4/4;
    #: real2 0.607-0.616 -> 0.620-0.627; held-out real3 0.827-0.835 -> 0.835-0.842 (share of the
    #: visible frames claimed at J >= 0.8 0.897 -> 0.929), real4 0.663-0.667 -> 0.679-0.683 (none
    #: below 0.7 on real2-4 either way); simulator exp1-5 (one run) 0.972 / 0.921 / 0.769 /
    #: 0.861 / 0.912 against 0.972 / 0.932-0.941 / 0.732-0.755 / 0.865 / 0.885-0.891 (two).
    #: Without the correlation test (both ACs pass the block check at J 0.83 and 0.92) better
    #: tracked outlines were replaced: real3 4 frames below J 0.7 a run, real1 24 in two runs
    #: of three. An overlap of 0.5 refused the correction of a wrong scene recovery on real4
    #: (J 0.48 for 65 frames; a rerun with template re-finds off) at 0.50; 0.3 corrected it to
    #: J 0.93. reanchor_min_gain 0.05 -> 0.02 on 25 Dec 2026 (tools/loss_reasons.py --fps 25, two
    #: runs each, with ransac_keep_previous and scene_surgeon_check): held-out real3 redrew its
    #: drifted AC at J 0.83-0.87 where the template's correlation was 0.987 against the tracked
    #: AC's 0.959 (refused at 0.05); mean J while visible real1 0.874/0.875 -> 0.871/0.875, real2
    #: 0.878 -> 0.878, held-out real3 0.856 -> 0.859, real4 0.850/0.847 -> 0.868/0.868, no frame
    #: claimed below J 0.7; simulator exp2-5 0.912/0.749/0.934/0.906, within the runs' spread.
    #: 0.005 lowered real3 to 0.842 (better outlines replaced). Without ransac_keep_previous, 0.02
    #: led real1 into a frame claimed at J 0.67 (the RANSAC jump that parameter fixes)
    reanchor_interval: int = 10
    reanchor_max_covered: float = 0.1
    reanchor_min_score: float = 0.9
    reanchor_min_overlap: float = 0.3
    reanchor_min_gain: float = 0.02
    #: an AC re-found (a re-initialization or a scene recovery) while instruments cover more than
    #: refind_hold_covered of it is placed from its visible part alone, and is not claimed until
    #: its first re-anchoring (asked on the first frame the instruments leave it uncovered) has
    #: come back: on exp3 such an AC, re-found a third covered, was 1.46x too large and claimed
    #: at J 0.68 until the re-anchoring redrew it. 1 = never held (the thesis; and whenever
    #: re-anchoring is off: then nothing would check it). Chosen for safety, checked on the
    #: real-texture scenes (tools/loss_reasons.py --fps 25, 25 Dec 2026, two runs each; 1 -> 0.1):
    #: claimed where the instrument covers under half real1 95.1/95.5 -> 96.3/95.5 %, real2
    #: 97.9 -> 98.3, held-out real3 98.4/98.0 -> 98.0/98.0, real4 98.8/96.9 -> 98.0/96.1 (the
    #: target, 95 %, met in every run), no frame below J 0.7 either way; on exp3 it withholds
    #: right ACs too (claimed 78.8/77.7 -> 76.4/74.7 %, mean J 0.771/0.765 -> 0.750/0.733)
    refind_hold_covered: float = 0.1

    # --- 4. failure detection -----------------------------------------------------------------
    #: tracking fails when the AC, warped back by the fitted motion into the frame its track
    #: started in, no longer looks as it did there: fewer than this share of its uncovered blocks
    #: (refind_block px, NCC >= refind_block_ncc) match, in track_check_patience checks in a row
    #: (0 = off). Instrument pixels (of both frames) are left out; with fewer than
    #: track_check_min_tiles blocks left there is no verdict (a re-find's check needs as many).
    #: Off: on the real-texture scenes (seed 0, 300 frames, 25 fps, two runs, 21 Dec; measured
    #: while place_checked still aligned every re-find) 0.7 with patience 2 cut the frames claimed
    #: below J 0.7 on held-out real3 from 78 and 0 to 1 and 0, real4 from 0 and 20 to 2 and 0, but
    #: real1's fine texture decorrelates under its deformation and its mean J while visible went
    #: from 0.51-0.63 to 0.34-0.56 (docs/results.md, 21 Dec)
    track_min_blocks: float = 0.0
    #: the appearance check runs every this many frames of a track (1 = every frame)
    track_check_interval: int = 1
    track_check_patience: int = 1
    track_check_min_tiles: int = 4
    #: tracking fails when live trackers fall below this fraction of those initialized
    min_live_fraction: float = 0.8
    #: tracking fails when the trackers still seen (not covered by an instrument: occluded ones do
    #: not count against min_live_fraction) are fewer than this share of those started: the few
    #: left at the uncovered edge then decide the whole AC's motion. On simulator exp2 (the
    #: instrument grasps and drags the AC; 120 frames, 25 fps) the AC's Jaccard fell from 0.94 to
    #: 0.72 while they went from 33 % to 20 %, the AC re-found from that frame stayed valid at
    #: 0.62-0.72 to the end, and soak_short.test's mean Jaccard of valid constraints fell to 0.52;
    #: with 0.35 the claimed ACs' Jaccard was 0.895-1.0 in three runs (F1@0.8 0.91-0.97, against
    #: 0.25 without it). On the real-texture tuning scenes it is a wash (mean Jaccard while visible,
    #: --fps 0: real1 0.70 -> 0.55, real2 0.42 -> 0.58; 0.25 gave 0.51 / 0.54): what fails there is
    #: the re-find after tracking ends. Rechecked 22 Dec 2026 (docs/results.md, "Under the
    #: instrument"; tools/loss_reasons.py --fps 25, two runs): 0.2 kept real1's AC where an
    #: instrument covered 44 % of it (J 0.36-0.39 -> 0.56-0.66), but on held-out real4 it tracked
    #: on and drifted below J 0.7 (frames below 0.7: 21/21 -> 36/15), and soak_short.test's
    #: valid constraints fell from J 0.92/0.87 to 0.75/0.74: kept at 0.35 then. With the trackers
    #: around the AC (surround_width 0.75; 24 Dec 2026, tools/loss_reasons.py --fps 25, one run
    #: each, with a ring of twice the AC's own trackers) the covered part has support on every
    #: side, and 0.25 keeps the AC where 0.35 lost it: real4 0.784 -> 0.871 (claimed where the
    #: instrument covers under half of it 86 -> 96 %), real1-3 within 0.003; 0.2 the same but
    #: real1 0.832 against 0.853. No effect without instrument masking
    #: (min_live_fraction already asks for more).
    min_visible_fraction: float = 0.25
    #: tracking fails when less than this share of the AC's area is in the view: the part outside
    #: is only extrapolated from the trackers in view, and none of it gives constraint points. The
    #: trackers around the AC (surround_width) outlast its own at the border: on real2 (frames
    #: 228-232, the AC leaving the view) they kept it claimed at J 0.63 with 31 % of it in view,
    #: 0.47 at 10 % and on frame 232, wholly outside. Frames claimed below J 0.7
    #: (tools/loss_reasons.py --fps 25, 24 Dec 2026, one run each) real2 2 / 1 / 0 with 0.05 /
    #: 0.35 / 0.5, mean J while visible 0.876 / 0.871 / 0.869; real1, real4 and simulator exp5
    #: (out of view twice) within the runs' spread. Without the ring the AC's own trackers, leaving,
    #: failed min_trackers first. 25 Dec 2026 (fifth session): 0.5 -> 0.6 (thesis mode: 0.5, as
    #: before). Leaving the view fast, the outline lags the truth, so its own in-view share reads
    #: high: real4 frame 230 at 0.51 against the truth's 0.36 (J 0.70), real2 0.54 against 0.31.
    #: tools/loss_reasons.py --fps 25, one run each: alone, real1-4 0.893/0.887/0.880/0.895 (no
    #: change); with instrument_ac_margin 0.25 it keeps that margin's gains and no frame is claimed
    #: below J 0.7 (see there)
    min_in_view: float = 0.6
    #: tracking fails when the live trackers' centroid lies farther than
    #: delta = delta_area_factor * sqrt(AC area) + delta_frame_factor * frame diagonal
    #: from the AC centroid (both measured in the processed frame).
    delta_area_factor: float = 0.5
    delta_frame_factor: float = 0.02
    #: fewer live trackers than this is always a failure (a homography needs points)
    min_trackers: int = 8

    # --- visibility (softtrack.visibility; not in the thesis, both presets) ---------------------
    #: no AC is claimed on a frame without usable tissue texture (near black, blown out, dense
    #: smoke), and nothing is tracked into it or learnt from it: the tracker takes it as a
    #: black-out. The processed frame is judged in visibility_blocks_across blocks across its
    #: width (8 px at 640, 4 px at 320: the same detail at any resolution); a block is
    #: usable with a mean luminance >= visibility_dark, its darkest channel's mean below
    #: visibility_saturated (not white) and detail (block means less their 5x5 mean) spanning
    #: >= visibility_min_contrast grey levels over 3x3 blocks. Chosen on ../shared/data at 640 px
    #: wide (surgt_stereo, 21 frames of davinci_stereo/clip, the 32 of davinci_stereo/tools with
    #: the white irrigator over 38-53 % of the AC, 11 of cholec_clip; tools/visibility_thresholds.py):
    #: real frames had >= 0.64 of their blocks usable (cholec's black border; the others >= 0.97)
    #: and >= 0.98 of the AC's; darkened to 10 % <= 0.07 of the frame's; blown out (x6 + 40)
    #: <= 0.29; behind 95 % haze <= 0.23; behind 70 % haze >= 0.52 and >= 0.64 of the AC's. On the
    #: simulator it fires only where the AC is totally hidden by exp3's dense smoke, never in the
    #: light smoke of exp3 or exp5. Judged at 320 wide (the ROS pipeline; --width 320) the same
    #: conditions fire or not alike.
    visibility_check: bool = True
    visibility_blocks_across: int = 80
    visibility_dark: float = 16.0
    visibility_saturated: float = 250.0
    visibility_min_contrast: float = 4.0
    #: a usable block's mean colour has at least this HSV saturation: 95 % haze applied at full
    #: resolution left up to 0.52 of the blocks with detail (its own wisps), 0.16 with colour too
    visibility_min_saturation: float = 0.05
    #: a frame is usable when at least this share of its blocks, and of the AC's, is
    visibility_min_fraction: float = 0.3

    # --- 5. model buffer ----------------------------------------------------------------------
    buffer_most_features: int = 3
    buffer_strongest_response: int = 3
    buffer_best_reinit: int = 3
    buffer_latest: int = 3
    response_top_n: int = 40  #: mean response of a template's strongest N features
    #: a tracking frame may enter the "most features" group at >= 85 % live trackers, the
    #: "strongest response" group at >= 75 %, the "latest" group at >= 65 %.
    buffer_features_live: float = 0.85
    buffer_response_live: float = 0.75
    buffer_latest_live: float = 0.65
    #: a tracking frame is offered to the buffer every this many frames (feature extraction costs)
    buffer_interval: int = 10

    # --- 6. re-initialization -----------------------------------------------------------------
    match_ratio: float = 0.8  #: Lowe ratio test on the two nearest descriptors (1 = off)
    #: DBSCAN min points and radius at the reference frame size 640x360 and the reference AC area
    #: below; scaled with frame diagonal (radius) and AC area (min points).
    dbscan_min_samples: int = 35
    dbscan_eps: float = 25.0
    dbscan_reference_diagonal: float = 734.4  # sqrt(640**2 + 360**2)
    dbscan_reference_area: float = 15000.0  # px^2 at 640x360 (a typical AC of the thesis)
    dbscan_min_samples_floor: int = 8
    chan_vese_lambda1: float = 8.0
    chan_vese_lambda2: float = 0.4
    #: the thesis does not state it; on tissue whose hue varies little, more iterations let
    #: the strong inside weight (lambda1) shrink the region to nothing
    chan_vese_iterations: int = 10
    chan_vese_smoothing: int = 1
    #: margin (fraction of hull size) around the convex hull in which Chan-Vese may grow
    chan_vese_margin: float = 0.25
    opening_radius: int = 3  #: px of the processed frame
    erosion_radius: int = 2
    reliability_accept: float = 0.6  #: a re-initialization below this is rejected
    reliability_green: float = 0.85  #: overlay: green at or above, red below accept, else yellow
    #: while the AC is lost, follow the whole scene and re-claim the AC where the scene motion puts
    #: it once it looks as before (softtrack.scene_motion; thesis: no such path)
    scene_recovery: bool = True
    scene_points: int = 300  #: corners of the whole frame followed
    #: LK window of the scene's corners. Smaller than lk_window: these corners only have to give one
    #: homography of the whole view (RANSAC drops the few that slip), not follow local deformation,
    #: and LK's time per corner grows with the window's area. 11 instead of 21 took the tracker's
    #: median in `reinit` frames of exp5 from 13-19 to 9-12 ms (`make bench-pipeline`) with the
    #: suite's Jaccard and the re-claims after black-outs (`softtrack bench`) unchanged; lk_window
    #: 15 for the AC's trackers instead lost 0.01 on exp5 (docs/performance.md, tenth round).
    scene_lk_window: int = 11
    scene_min_points: int = 20
    #: frames the whole view may be gone (instrument at the lens, smoke) before the scene is given up
    scene_max_gap: int = 250
    scene_min_visible: float = 0.5  #: the predicted AC must be at least half inside the frame
    #: appearance check of the predicted AC: blocks of this size (processed px) whose NCC with the
    #: last good frame is at least scene_block_ncc; at least scene_min_matched of them
    scene_block: int = 16
    #: realtime: a re-claim by the scene's motion passes the same check as a re-find
    #: (refind_align_tight: place_checked with the last good frame's patch, the scene's homography
    #: the first guess), on top of the scene_block test. Chosen with refind_align_tight (its
    #: figures): without it (the tight path checked alone, two runs) held-out real4 kept its
    #: 42 frames claimed below J 0.7 and F1@0.8 0.34-0.35
    scene_align: bool = True
    scene_block_ncc: float = 0.7
    scene_min_matched: float = 0.5
    #: realtime: when the scene's one homography puts the AC where it does not look as before
    #: (scene_min_matched fails) after the AC was out of sight (a black-out, out of view: the
    #: tissue may have deformed meanwhile), it is aligned there anyway
    #: (softtrack.reinit.place_checked) on every scene_deformed_every-th frame the scene is
    #: followed since the AC was lost, the first included (0: never), if instruments cover at most
    #: scene_deformed_max_covered of it, and claimed only if at least scene_deformed_min_score
    #: of its blocks match (stricter than a re-find's refind_min_blocks). Chosen on the tuning
    #: scenes real1/real2 (tools/loss_reasons.py --fps 25, 22 Dec 2026; docs/results.md,
    #: "Re-claiming tissue that deformed while unseen"): aligning every lost frame claimed 76-103
    #: frames below J 0.7 a run (0-4 without): ACs 51-62 % under an instrument or with 0.71-0.80
    #: of their blocks matching were at J 0.50-0.75; after losses under an instrument too, it
    #: re-claimed ACs that had drifted there before the loss (real1 44-106 frames). As adopted,
    #: real1 0-4 frames in 5 of 6 runs, real2 0. Held-out real3 is re-claimed on the first frame
    #: after its black-out instead of 19 frames later (mean J 0.776 -> 0.825-0.830, three runs),
    #: real4 unchanged. Every third frame then bounded the cost: one alignment is 7-24 ms at
    #: 640x512. 3 -> 1 (25 Dec 2026, tools/loss_reasons.py --fps 25, two runs each): the AC back in
    #: view after leaving it is claimed one frame after it is half in view, not three (real2
    #: 0.878/0.878 -> 0.883/0.883, real1 0.875/0.878 -> 0.876/0.876, held-out real3 0.859 and real4
    #: 0.868 unchanged; no frame claimed below J 0.7); simulator exp2 0.912 -> 0.916, exp5 0.904 ->
    #: 0.913, exp1/3/4 unchanged (one run). The alignments run only on frames without a claimed
    #: AC: softtrack bench's median and p99 did not move (11.8/17.3 and 11.3/14.6 ms); on real1
    #: (1280x1024, softtrack track, one run each) its frames without a claimed AC took median 17.8
    #: -> 21.7 ms, max 60 -> 68 ms (the background re-initialization shares the 2 cores then).
    scene_deformed_every: int = 1
    #: realtime: when the lost AC had itself been re-found (so that claiming it where the scene's
    #: motion and its own look put it would exceed max_refind_hops), the scene is still followed,
    #: but only as a first guess for the surgeon's template: aligned there (place_checked, on the
    #: frames scene_deformed_every picks) and claimed, one re-find from the drawing, when at least
    #: scene_deformed_min_score of its blocks match. Without it such an AC waits for a whole-frame
    #: re-initialization, whose attempts run back to back while the AC is out of view and take
    #: 150-280 ms each at 640x512: on real1 the AC back in view was claimed 7-10 frames after it was
    #: half in it. Aligned on the first frame the scene's guess is plausible (half in view) and on
    #: every scene_deformed_every-th after. Measured on the real-texture scenes
    #: (tools/loss_reasons.py --fps 25, two runs each, 25 Dec 2026, off -> on): mean J while visible
    #: real1 0.860/0.862 -> 0.874/0.875, real2 0.873/0.870 -> 0.878/0.878, held-out real3 0.853 ->
    #: 0.856 (both back-in-view re-claims 1-2 frames sooner, at J 0.905 against 0.84-0.88), real4
    #: 0.856 -> 0.850/0.847 (its guess's blocks matched 0.77, and the template re-find came a frame
    #: later); no frame claimed below J 0.7; simulator exp2/3/5 0.915/0.909, 0.765/0.741,
    #: 0.908/0.892 -> 0.907/0.917, 0.738/0.736, 0.896/0.899
    scene_surgeon_check: bool = True
    scene_deformed_max_covered: float = 0.5
    scene_deformed_min_score: float = 0.9
    reinit_ransac_threshold: float = 4.0  #: homography re-initialization, px
    min_reinit_inliers: int = 12  #: homography re-initialization: inliers of the best template
    #: homography re-initialization: a template fewer re-finds away from the surgeon's drawing is
    #: preferred to the one with the most inliers when it has at least this share of their count
    #: (1 = the most inliers wins). Its polygon carries fewer re-finds' errors; on the suite (three
    #: runs each) 0.7 against 1 raised exp2's mean Jaccard from 0.887-0.923 to 0.917-0.934 and
    #: exp3's from 0.920-0.929 to 0.915-0.948, the other scenes unchanged.
    fewer_hops_inlier_share: float = 0.7
    #: homography re-initialization: the new polygon's area must be within this factor of the
    #: template polygon's area
    max_area_change: float = 3.0
    # --- re-finding on deformed tissue (softtrack.reinit.refind_deformed) -----------------------
    #: realtime: when no template's homography holds at reinit_ransac_threshold, a looser re-find:
    #: per template, a similarity of its matches, refined by Lucas-Kanade of its appearance patch,
    #: the AC moved by a deformable fit of that, claimed only if it looks as in the template
    #: (thesis: no such path). On the real-texture scenes real1/real2 (seed 0) the tight path
    #: re-found nothing in the 2 s after the blackout; with this, the buffer of the frame before
    #: it re-found the AC in 11/11 and 13/13 frames sampled after it (mean J 0.90 / 0.89)
    refind_deformable: bool = True
    #: the similarity's RANSAC threshold, as a share of the template AC's size (sqrt of its area);
    #: real1/real2: 0.1 lost a find, 0.25 found the same at a lower minimum J (0.67 against 0.69)
    refind_ransac_fraction: float = 0.15
    #: the Lowe ratio of the matches it starts from (match_ratio for the tight homography). On
    #: real2's small AC (28 template features) 0.8 left too few: 3 of 15 frames after the blackout
    #: re-found, 0.9 14 of 15; 1.0 no better on real1/real2
    refind_match_ratio: float = 0.9
    #: matches the similarity must explain (a similarity needs 2); real2: 8 lost a find, 4 gained none
    refind_min_inliers: int = 6
    #: how the aligned appearance moves the AC (softtrack.motion_model: "homography", "mls", "tps").
    #: real1: "homography" re-found 5 of 11 frames (its rigid AC fails the block check), "mls" and
    #: "tps" 11 (mean J 0.900 / 0.903); test_reinit_deformed's scene J 0.974 / 0.969 / 0.895
    refind_motion_model: str = "mls"
    #: the reliability index of such a re-find: the share of the AC's blocks (the template's
    #: pixels, refind_block px) whose NCC with the current frame, warped back by the fitted motion,
    #: is >= refind_block_ncc; claimed when >= max(refind_min_blocks, reliability_accept). The AC
    #: placed where it is not (300 random placements on real2's frames and on other footage, SurgT
    #: and davinci tools) scored at most 0.40; the true AC 0.63-1.0 on real1 (its fine texture
    #: decorrelates most under the deformation), 0.94-1.0 on real2; 0.8 lost 4 of real1's 11 finds
    refind_block: int = 12
    #: a re-find's appearance check must compare at least this share of the AC's blocks in view
    #: (those no instrument covers); with fewer the re-find is not claimed. On real1 (frame 39,
    #: an instrument over 44 % of the AC) a tight homography 1.9x the AC's size, fitted to the
    #: matches of its uncovered side, passed the check on 8 of its 68 blocks (0.88 matched; all
    #: 68 compared: 0.38) and stayed valid at J 0.48-0.57 for 100 frames. With 0.3 (and the
    #: instruments left out by the mask that covers trackers, not the wider seeding one) it is
    #: refused (22 blocks compared, 0.64), and over real1-4 and exp2/3/5 (25 fps, 21 Dec) the
    #: frames claimed below J 0.7 were 101 and 72 in two runs, against 83, 92 and 277 without
    #: (docs/results.md)
    refind_min_compared: float = 0.3
    #: realtime: a re-find by the tight homography is claimed only when it passes the deformed
    #: re-find's block check (refind_min_blocks; the frame's instruments left out): where its
    #: homography puts it, else where aligning the template's patch from that homography puts it
    #: (softtrack.reinit.place_checked; thesis: its homography's AC is claimed as it is). With it
    #: and scene_align, on the real-texture scenes (seed 0, 300 frames, 25 fps, two runs each, 21
    #: Dec, docs/results.md) the frames claimed below J 0.7 over real1-4 and exp2/3/5 fell from
    #: 218-313 to 83-92 a run, F1@0.8 strict held-out real4 0.35 -> 0.68-0.69, tuning real2 0.49 ->
    #: 0.72-0.81; costs: real1's mean J while visible 0.58-0.64 -> 0.40-0.52 (true re-finds refused),
    #: exp2's F1@0.8 0.86 -> 0.78; held-out real3 0.70-0.71 -> 0.53-0.69
    refind_align_tight: bool = True
    refind_block_ncc: float = 0.7
    refind_min_blocks: float = 0.7
    #: realtime: an AC found again (re-initialization, scene recovery) is refused when its area is
    #: not within this factor of the area the surgeon drew it with (0 = no check). The template
    #: bound above compares with a template's polygon: in the hour-long soak a wrong homography
    #: 2.7-2.9x the size passed it, was tracked as valid and fed the buffer templates of its size,
    #: and a bound on the last tracked area let re-found ACs grow step by step. The simulator's
    #: scenes keep the AC within 0.5-1.6x of the drawn area (exp5); a camera that zooms in or out
    #: further than the bound needs the AC drawn again to re-find it (tracking follows any zoom).
    reacquire_max_area_change: float = 2.2
    #: realtime: how many re-finds (re-initializations, scene recoveries) a claimed AC may be away
    #: from the surgeon's drawing (0 = no bound). Every re-find adds its own error, and its AC's
    #: templates carried that error into the buffer for the next re-find: over ~1000 re-finds in
    #: the hour-long soak the AC drifted off the tissue it was drawn on. With a bound, templates
    #: enter the buffer only from ACs fewer hops away than the bound, and a scene recovery that
    #: would exceed it is not made (template re-initialization then re-finds the AC from them).
    #: 1: every re-found AC comes from templates of the surgeon's own track. Chosen on the tuning
    #: scene real1 (tools/loss_reasons.py --fps 25, 23 Dec): with 2, 4 of 55 template re-finds in
    #: 12 runs were claimed at J 0.57-0.70, all from templates of an AC found again before (2 hops;
    #: reliabilities 0.76-0.90, as the right ones' 0.72-1.00), mean J 0.673 and 56 frames claimed
    #: below J 0.7 a run (18 runs); with 1, none of 47 re-finds in 14 runs on the real and simulated
    #: scenes, real1 0.667-0.756 (mean 0.71, 32 such frames a run, 5 runs), real2 0.624 against
    #: 0.603; held out real3 0.835 / real4 0.668 against 0.830 / 0.670; simulator within 0.01.
    max_refind_hops: int = 1
    #: realtime: the most frames of the tracking thread's log one step of the worker's catch-up
    #: (following a re-found AC from the frame it was found in to the newest) may skip. It follows
    #: every frame while it is fewer than 8 behind, as at 25 Hz, and strides once further behind: the
    #: worker shares the cores with the tracking thread, and under 2x overload (the tracking thread
    #: logging ~70 frames a second) following each frame never reached the newest one; the log's
    #: oldest frames then dropped out, the catch-up jumped the gap, and 1.5-6 s later the AC came out
    #: at 0.00-28x the drawn area (docs/performance.md, ninth round). 1 = every frame.
    catchup_max_stride: int = 4

    def __post_init__(self) -> None:
        self.validate()

    def refind_allowed(self, hops: int) -> bool:
        """Whether an AC ``hops`` re-finds from the surgeon's drawing may be claimed
        (``max_refind_hops``; the buffer and the tracker both ask this)."""
        return self.max_refind_hops <= 0 or hops <= self.max_refind_hops

    # ------------------------------------------------------------------------------------------
    @classmethod
    def preset(cls, mode: str, **overrides: Any) -> "TrackerConfig":
        """The configuration of a named mode (``realtime`` or ``thesis``), with overrides."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
        values: Dict[str, Any] = {"mode": mode}
        if mode == "thesis":
            values.update(THESIS_OVERRIDES)
        values.update(overrides)
        return cls(**values)

    def replace(self, **changes: Any) -> "TrackerConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "TrackerConfig":
        """Builds a config from a mapping (e.g. ROS private parameters); unknown keys are an error.

        A ``mode`` key selects the preset first; the other keys override it.
        """
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"unknown tracker parameter(s): {', '.join(unknown)}")
        typed = {k: _coerce(known[k].type, k, v) for k, v in values.items()}
        mode = typed.pop("mode", "realtime")
        return cls.preset(mode, **typed)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {', '.join(DETECTORS)}, not {self.detector!r}")
        if not 0 <= self.worker_nice <= 19:
            raise ValueError(f"worker_nice must be in [0, 19], not {self.worker_nice}")
        if self.enhance_on not in ("color", "lightness", "gray"):
            raise ValueError(f"enhance_on must be color, lightness or gray, not {self.enhance_on!r}")
        if self.feature_image not in ("edges", "gray"):
            raise ValueError(f"feature_image must be edges or gray, not {self.feature_image!r}")
        if self.reinit_method not in REINIT_METHODS:
            raise ValueError(
                f"reinit_method must be one of {', '.join(REINIT_METHODS)}, not {self.reinit_method!r}")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(
                f"motion_model must be one of {', '.join(MOTION_MODELS)}, not {self.motion_model!r}")
        if not self.deform_max_residual > 0 or not self.deform_stiffness > 0:
            raise ValueError("deform_max_residual and deform_stiffness must be > 0")
        if not 0.05 <= self.scale <= 1.0:
            raise ValueError(f"scale must be in [0.05, 1], not {self.scale}")
        for name in ("gaussian_ksize", "lk_window", "scene_lk_window"):
            if getattr(self, name) % 2 == 0:
                raise ValueError(f"{name} must be odd, not {getattr(self, name)}")
        if not 0.0 < self.canny_low <= self.canny_high <= 1.0:
            raise ValueError("need 0 < canny_low <= canny_high <= 1")
        if not 0.0 < self.reliability_accept <= self.reliability_green <= 1.0:
            raise ValueError("need 0 < reliability_accept <= reliability_green <= 1")
        if self.reacquire_max_area_change != 0 and not self.reacquire_max_area_change >= 1.0:
            raise ValueError(f"reacquire_max_area_change must be 0 (off) or >= 1, not "
                             f"{self.reacquire_max_area_change}")
        if not 0.0 < self.fewer_hops_inlier_share <= 1.0:
            raise ValueError(f"fewer_hops_inlier_share must be in (0, 1], not {self.fewer_hops_inlier_share}")
        if self.visibility_blocks_across < 8 or not 0.0 <= self.visibility_min_fraction <= 1.0:
            raise ValueError("visibility_blocks_across must be >= 8 and visibility_min_fraction in [0, 1]")
        if self.refind_motion_model not in MOTION_MODELS:
            raise ValueError(f"refind_motion_model must be one of {', '.join(MOTION_MODELS)}, not "
                             f"{self.refind_motion_model!r}")
        if not (self.refind_ransac_fraction > 0 and self.refind_min_inliers >= 2 and self.refind_block >= 4
                and 0 < self.refind_block_ncc <= 1 and 0 < self.refind_min_blocks <= 1
                and 0 <= self.refind_min_compared <= 1):
            raise ValueError("need refind_ransac_fraction > 0, refind_min_inliers >= 2, refind_block >= 4, "
                             "refind_block_ncc and refind_min_blocks in (0, 1], refind_min_compared in [0, 1]")
        if not (0 <= self.track_min_blocks <= 1 and self.track_check_interval >= 1
                and self.track_check_patience >= 1 and self.track_check_min_tiles >= 1):
            raise ValueError("need track_min_blocks in [0, 1], track_check_interval, track_check_patience "
                             "and track_check_min_tiles >= 1")
        if self.catchup_max_stride < 1:
            raise ValueError(f"catchup_max_stride must be 1 (every frame) or more, not {self.catchup_max_stride}")
        if not all(0 <= getattr(self, k) < 1 for k in ("instrument_opening", "instrument_min_area",
                                                         "instrument_margin", "instrument_cover_margin",
                                                         "instrument_ac_margin")):
            raise ValueError("instrument_opening, instrument_min_area, instrument_margin, "
                             "instrument_cover_margin and instrument_ac_margin must be in [0, 1)")
        if not (self.fill_empty_radius >= 0 and self.fill_empty_frames >= 0):
            raise ValueError("need fill_empty_radius >= 0 and fill_empty_frames >= 0, not "
                             f"{self.fill_empty_radius} and {self.fill_empty_frames}")
        if not (self.reanchor_interval >= 0 and 0 <= self.reanchor_max_covered <= 1
                and 0 <= self.reanchor_min_score <= 1 and 0 <= self.reanchor_min_overlap <= 1
                and -1 <= self.reanchor_min_gain <= 2 and 0 <= self.refind_hold_covered <= 1):
            raise ValueError("need reanchor_interval >= 0, reanchor_max_covered, reanchor_min_score and "
                             "reanchor_min_overlap in [0, 1], reanchor_min_gain in [-1, 2], "
                             "refind_hold_covered in [0, 1]")
        if self.frame_area_change != 0 and not self.frame_area_change > 1.0:
            raise ValueError(f"frame_area_change must be 0 (off) or > 1, not {self.frame_area_change}")
        if self.track_horizon_distance < 0:
            raise ValueError(f"track_horizon_distance must be >= 0, not {self.track_horizon_distance}")
        if not (self.surround_width >= 0 and self.surround_trackers >= 0):
            raise ValueError("need surround_width >= 0 and surround_trackers >= 0, not "
                             f"{self.surround_width} and {self.surround_trackers}")
        if not self.instrument_jump_threshold >= 0:
            raise ValueError(f"instrument_jump_threshold must be >= 0, not {self.instrument_jump_threshold}")
        if not (self.drift_max_shift >= 0 and self.drift_fb_threshold > 0 and self.drift_every >= 1):
            raise ValueError("need drift_max_shift >= 0, drift_fb_threshold > 0 and drift_every >= 1, not "
                             f"{self.drift_max_shift}, {self.drift_fb_threshold} and {self.drift_every}")
        if not self.uncover_fb_threshold >= 0:
            raise ValueError(f"uncover_fb_threshold must be >= 0, not {self.uncover_fb_threshold}")
        if not (self.occlusion_prior_radius >= 0 and self.occlusion_prior_grid >= 2):
            raise ValueError("need occlusion_prior_radius >= 0 and occlusion_prior_grid >= 2, not "
                             f"{self.occlusion_prior_radius} and {self.occlusion_prior_grid}")
        if not (self.scene_deformed_every >= 0 and 0 <= self.scene_deformed_max_covered <= 1
                and 0 <= self.scene_deformed_min_score <= 1):
            raise ValueError("need scene_deformed_every >= 0 and scene_deformed_max_covered, "
                             "scene_deformed_min_score in [0, 1]")
        if not 0.0 <= self.min_in_view <= 1.0:
            raise ValueError(f"min_in_view must be in [0, 1], not {self.min_in_view}")
        if not 0.0 <= self.min_visible_fraction <= 1.0:
            raise ValueError(f"min_visible_fraction must be in [0, 1], not {self.min_visible_fraction}")
        if self.max_refind_hops < 0:
            raise ValueError(f"max_refind_hops must be 0 (no bound) or more, not {self.max_refind_hops}")
        if self.lk_levels < 1 or self.max_trackers < 3 or self.buffer_interval < 1:
            raise ValueError("lk_levels >= 1, max_trackers >= 3 and buffer_interval >= 1 are required")


def _coerce(type_name: Any, key: str, value: Any) -> Any:
    """ROS parameters arrive as int where a float is meant (``scale: 1``); accept that, no more."""
    kind = {"float": float, "int": int, "str": str, "bool": bool}.get(str(type_name), None)
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"tracker parameter {key} must be true or false, not {value!r}")
        return value
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind is not None and not isinstance(value, kind) or isinstance(value, bool):
        raise ValueError(f"tracker parameter {key} must be a {type_name}, not {value!r}")
    return value
