#!/usr/bin/env python3
"""Which AC motion model (``motion_model``) follows real tissue under a known non-rigid warp.

Each scene is one real frame from ../shared/data seen through a smooth pan/rotation/zoom
(``softtrack.synthetic.Motion``) and, on top of it, a smooth time-varying displacement field
around the AC: breathing-like radial bumps and a grasp-and-drag.  The warp is known exactly, so the
truth of every frame is the drawn polygon, resampled to <= 2 px spacing, mapped by the forward map.
The tracker runs in realtime mode on every scene with each model; printed per scene and model:
mean Jaccard over all frames (a frame with no claimed AC scores 0), the share of frames claimed,
and the scene's best-homography bound (per frame, the least-squares homography from the resampled
drawn polygon to its true positions; the mean Jaccard of the polygon it gives).  Then the model's
own cost per frame (fit + move polygon + fold check, 150 trackers, at the processing scale).

    .venv/bin/python tools/eval_motion_model.py                  # tuning scenes
    .venv/bin/python tools/eval_motion_model.py --held-out       # the other source frames
    .venv/bin/python tools/eval_motion_model.py --param deform_stiffness=0.2 --models mls

A benchmark: it asserts nothing.  Its functions make the scenes of test/python/test_motion_model.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from softtrack import geometry, motion_model  # noqa: E402
from softtrack.config import TrackerConfig  # noqa: E402
from softtrack.synthetic import Motion, data_dir, default_polygon  # noqa: E402

#: (name, image under ../shared/data): tuning sources, then held-out ones
TUNING_SOURCES = (("surgt0", "surgt_stereo/left/0000.png"), ("davinci0", "davinci_stereo/clip/left/0000.jpg"))
HELD_OUT_SOURCES = (("surgt9r", "surgt_stereo/right/0009.png"), ("davinci120", "davinci_stereo/clip/left/0120.jpg"))


#: the most the scenes' tissue is compressed locally (area ratio): no scene folds or tears it
MIN_AREA_RATIO = 0.35
#: the displacement field is computed on a grid of this step (px) and interpolated for rendering
_STEP = 4


@dataclass
class Bump:
    """A Gaussian bump of displacement centred at ``centre`` (output px, radius ``sigma``):
    ``push`` (dx, dy) breathes in and out along its direction with period ``period`` frames;
    ``drag`` (dx, dy) is a grasp-and-drag that ramps in over ``period`` frames and back out."""
    centre: Tuple[float, float]
    sigma: float
    push: Tuple[float, float] = (0.0, 0.0)
    drag: Tuple[float, float] = (0.0, 0.0)
    period: float = 60.0
    phase: float = 0.0

    def displacement(self, x: np.ndarray, t: int) -> np.ndarray:
        d = x - np.asarray(self.centre)
        g = np.exp(-(d ** 2).sum(-1) / (2 * self.sigma ** 2))[..., None]
        breathe = np.sin(2 * np.pi * t / self.period + self.phase) - np.sin(self.phase)  # 0 at t=0
        ramp = 0.5 * (1 - np.cos(2 * np.pi * t / (2 * self.period)))
        return (breathe * np.asarray(self.push) + ramp * np.asarray(self.drag)) * g

    def scaled(self, factor: float) -> "Bump":
        return dataclasses.replace(self, push=tuple(factor * np.asarray(self.push)),
                                   drag=tuple(factor * np.asarray(self.drag)))


@dataclass
class WarpScene:
    frames: List[np.ndarray]
    truth: List[np.ndarray]  #: true (dense) AC polygon per frame, input pixels
    polygon: np.ndarray  #: the AC as drawn on frame 0
    drawn_dense: np.ndarray  #: the drawn polygon resampled to <= 2 px


def scene_bumps(polygon: np.ndarray, strength: float, seed: int) -> List[Bump]:
    """Bumps placed on and around the AC (its size sets their radius) for a scene of ``strength``
    (1 = about as strong as the issue's benchmark asks: best-homography bound <= 0.93)."""
    rng = np.random.default_rng(seed)
    c = polygon.mean(axis=0)
    r = np.sqrt(geometry.polygon_area(polygon) / np.pi)
    bumps = []
    # each bump's slope stays near 0.2 * strength (amplitude / radius), so that the map never
    # folds and the AC's outline bends rather than tears
    for k in range(3):  # breathing bumps on the AC's rim, bulging it out and in
        ang = rng.uniform(0, 2 * np.pi)
        outward = np.array([np.cos(ang), np.sin(ang)])
        centre = c + r * rng.uniform(0.7, 1.0) * outward
        sigma = r * rng.uniform(0.4, 0.6)
        bumps.append(Bump(tuple(centre), sigma=sigma, push=tuple(strength * 0.15 * sigma * outward),
                          period=rng.uniform(40, 80), phase=rng.uniform(0, 2 * np.pi)))
    ang = rng.uniform(0, 2 * np.pi)
    grasp = c + 0.6 * r * np.array([np.cos(ang), np.sin(ang)])
    direction = rng.normal(size=2)
    sigma = 0.7 * r
    drag = strength * 0.35 * sigma * direction / np.linalg.norm(direction)
    bumps.append(Bump(tuple(grasp), sigma=sigma, drag=tuple(drag), period=rng.uniform(50, 90)))
    # tissue stretches and compresses, it does not tear or fold: bumps that would compress it
    # locally more than 1 / MIN_AREA_RATIO are scaled down until they do not
    while min_area_ratio(bumps, c, 2.5 * r) < MIN_AREA_RATIO:
        bumps = [bb.scaled(0.9) for bb in bumps]
    return bumps


def min_area_ratio(bumps: Sequence[Bump], centre: np.ndarray, radius: float,
                   frames: Sequence[int] = range(0, 200, 4)) -> float:
    """The smallest local area ratio (Jacobian determinant of x -> x - D_t(x)) within ``radius`` of
    ``centre`` over ``frames``: below 1 the tissue is compressed, at 0 or below it folds."""
    step = 4.0
    ax = np.arange(-radius, radius + step, step)
    gx, gy = np.meshgrid(centre[0] + ax, centre[1] + ax)
    g = np.stack([gx, gy], axis=-1)
    worst = np.inf
    for t in frames:
        d = field(bumps, g, t)
        dxx, dxy = np.gradient(d[..., 0], step, axis=1), np.gradient(d[..., 0], step, axis=0)
        dyx, dyy = np.gradient(d[..., 1], step, axis=1), np.gradient(d[..., 1], step, axis=0)
        worst = min(worst, float(((1 - dxx) * (1 - dyy) - dxy * dyx).min()))
    return worst


def field(bumps: Sequence[Bump], x: np.ndarray, t: int) -> np.ndarray:
    out = np.zeros_like(x, dtype=np.float64)
    for b in bumps:
        out += b.displacement(x, t)
    return out


def resample(polygon: np.ndarray, spacing: float = 2.0) -> np.ndarray:
    """The closed polygon with points every <= ``spacing`` px along its edges (vertices kept)."""
    out = []
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0)):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        out.append(a + (b - a) * (np.arange(n)[:, None] / n))
    return np.vstack(out)


def make_scene(source: np.ndarray, n_frames: int = 80, strength: float = 1.0, seed: int = 0,
               out_size: Tuple[int, int] = (1280, 720), noise: float = 2.0) -> WarpScene:
    """``source`` under a global motion and a non-rigid displacement field ``D_t``: the output
    pixel x shows the source at ``H_t^-1(x - D_t(x))``, so a source point s appears at the x that
    solves ``x = H_t(s) + D_t(x)`` (fixed point; the field's slope stays well below 1)."""
    sh, sw = source.shape[:2]
    motion = Motion(out_size=out_size, pan=(1.2, 0.6), rotation_deg=5.0, zoom=0.06)
    poly0 = default_polygon(out_size)
    bumps = scene_bumps(poly0, strength, seed)
    dense0 = resample(poly0)
    src_dense = geometry.transform_points(np.linalg.inv(motion.homography((sw, sh), 0)), dense0)
    gx, gy = np.meshgrid(np.arange(out_size[0], dtype=np.float64), np.arange(out_size[1], dtype=np.float64))
    grid = np.stack([gx, gy], axis=-1)
    # the field is smooth on the scale of the AC: computed every _STEP px and interpolated (the
    # truth uses the exact field; the difference is far below a pixel)
    coarse = grid[::_STEP, ::_STEP]
    cv2.setRNGSeed(seed)
    frames, truth = [], []
    for t in range(n_frames):
        ht = motion.homography((sw, sh), t)
        d = field(bumps, coarse, t).astype(np.float32)
        d = cv2.resize(d, out_size, interpolation=cv2.INTER_LINEAR)
        back = (grid - d).reshape(-1, 1, 2)
        src = cv2.perspectiveTransform(back, np.linalg.inv(ht)).reshape(out_size[1], out_size[0], 2)
        img = cv2.remap(source, src[..., 0].astype(np.float32), src[..., 1].astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        if noise > 0:  # sensor noise (OpenCV's generator: numpy's takes 0.1 s a frame here)
            jitter = np.empty(img.shape, np.int16)
            cv2.randn(jitter, 0, noise)
            img = cv2.add(img, jitter, dtype=cv2.CV_8U)
        frames.append(img)
        base = geometry.transform_points(ht, src_dense)
        x = base.copy()
        for _ in range(25):  # the error shrinks by the field's slope (< 0.5) per iteration
            x = base + field(bumps, x, t)
        truth.append(x)
    return WarpScene(frames, truth, poly0, dense0)


def best_homography_bound(scene: WarpScene) -> float:
    """Mean Jaccard of the least-squares homography from the resampled drawn polygon to its true
    positions, per frame: what no single homography can beat."""
    jac = []
    for t in scene.truth:
        h, _ = cv2.findHomography(scene.drawn_dense, t, 0)
        jac.append(geometry.polygon_jaccard(geometry.transform_points(h, scene.drawn_dense), t))
    return float(np.mean(jac))


def track(scene: WarpScene, config: TrackerConfig) -> Tuple[float, float, List[Optional[float]]]:
    """Runs the tracker through ``scene``: (mean Jaccard with unclaimed frames as 0, share of
    frames claimed, per-frame Jaccard or None)."""
    from softtrack.tracker import Tracker
    tr = Tracker(config)
    results = [tr.init(scene.frames[0], scene.polygon)]
    for f in scene.frames[1:]:
        results.append(tr.update(f))
    tr.close()
    per = [None if r.polygon is None else geometry.polygon_jaccard(r.polygon, t)
           for r, t in zip(results, scene.truth)]
    return float(np.mean([j or 0.0 for j in per])), float(np.mean([j is not None for j in per])), per


def load_source(rel: str) -> np.ndarray:
    img = cv2.imread(str(data_dir() / rel), cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit(f"eval_motion_model: error: cannot read {data_dir() / rel}")
    return img


def model_cost(scene: WarpScene, config: TrackerConfig, n_trackers: int = 150, seed: int = 0,
               outliers: float = 0.1) -> Tuple[float, float, float, float]:
    """Median and p99 ms of fit + move polygon + fold check per frame, at the processing scale,
    for ``n_trackers`` points inside the AC following the scene's true motion (LK-like noise, a
    share of ``outliers`` thrown anywhere): wall clock, then the thread's CPU time (what it costs
    when the machine is not shared; the wall clock also counts time others had the core)."""
    s = config.scale
    rng = np.random.default_rng(seed)
    poly = scene.polygon * s
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    pts = rng.uniform(lo, hi, (4 * n_trackers, 2))
    pts = pts[geometry.polygon_mask(poly, (int(hi[1]) + 2, int(hi[0]) + 2))[pts[:, 1].astype(int),
                                                                             pts[:, 0].astype(int)] > 0]
    pts = pts[:n_trackers]
    # the true position of a tracker: the truth's dense polygon is a map sample; interpolate the
    # displacement of the nearest truth points (enough for timing, which is all this is for)
    d0 = scene.drawn_dense * s
    times, cpu = [], []
    for t in scene.truth:
        disp = t * s - d0
        near = np.argsort(((pts[:, None] - d0[None]) ** 2).sum(-1), axis=1)[:, :4]
        cur = pts + disp[near].mean(axis=1) + rng.normal(0, 0.3, pts.shape)
        bad = rng.random(len(pts)) < outliers
        cur[bad] += rng.uniform(-30, 30, (bad.sum(), 2))
        ref32, cur32 = pts.astype(np.float32), cur.astype(np.float32)
        t0, c0 = time.perf_counter(), time.thread_time()
        m = motion_model.fit(ref32, cur32, config)
        if m is not None:
            moved = m.move_polygon(poly)
            motion_model.is_fold_free(m, poly, moved)
        times.append((time.perf_counter() - t0) * 1000.0)
        cpu.append((time.thread_time() - c0) * 1000.0)
    return (float(np.median(times)), float(np.percentile(times, 99)),
            float(np.median(cpu)), float(np.percentile(cpu, 99)))


def track_realwarp(name: str, seed: int, config: TrackerConfig, frames: Optional[int] = None) -> dict:
    """The tracker through the real-texture benchmark's scene ``name`` (softtrack.sim.realwarp:
    instrument, blackout, leaving the view), rendered frame by frame as it goes: mean Jaccard over
    the frames where the AC is visible (SAV/PO; unclaimed ones score 0), share of them claimed,
    and the scene's best-homography bound.  Frames are fed as fast as the tracker takes them."""
    from softtrack.sim import realwarp
    from softtrack.tracker import Tracker
    scene = realwarp.make_scene(name, seed=seed, frames=frames)
    rng = np.random.default_rng(scene.definition.base_seed * 7919 + scene.seed)
    tr = Tracker(config)
    scores, truths = [], []
    for i in range(scene.frames):
        image, truth = scene.render(i, rng)
        r = tr.init(image, scene.drawn) if i == 0 else tr.update(image)
        if truth.visibility in ("SAV", "PO"):
            truths.append(truth.polygon)
            scores.append(None if r.polygon is None else geometry.polygon_jaccard(r.polygon, truth.polygon))
        else:
            truths.append(None)
    tr.close()
    return dict(mean_jaccard=float(np.mean([j or 0.0 for j in scores])),
                claimed=float(np.mean([j is not None for j in scores])),
                bound=realwarp.best_homography_bound(scene.drawn, truths, scene.size))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--held-out", action="store_true", help="the held-out source frames")
    ap.add_argument("--models", default="homography,mls,tps")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--strength", type=float, default=1.0)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--param", action="append", default=[], help="KEY=VALUE tracker parameter")
    ap.add_argument("--realwarp", default="", help="comma-separated scenes of softtrack.sim.realwarp "
                    "(e.g. real1,real2) instead of this tool's own")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    params = {}
    for kv in args.param:
        k, _, v = kv.partition("=")
        params[k] = json.loads(v) if v[:1] in "0123456789-[{tf" else v
    rows = []
    if args.realwarp:
        for name in args.realwarp.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                for model in args.models.split(","):
                    cfg = TrackerConfig.from_mapping({**params, "motion_model": model})
                    row = dict(scene=f"{name}/s{seed}", model=model,
                               **{k: round(v, 4) for k, v in track_realwarp(name, seed, cfg).items()})
                    rows.append(row)
                    print(json.dumps(row) if args.json else
                          f"{row['scene']:14s} {model:10s} J={row['mean_jaccard']:.3f} (visible frames) "
                          f"claimed={row['claimed']:.2f} bound={row['bound']:.3f}", flush=True)
        return 0
    sources = HELD_OUT_SOURCES if args.held_out else TUNING_SOURCES
    for name, rel in sources:
        src = load_source(rel)
        for seed in (int(s) for s in args.seeds.split(",")):
            scene = make_scene(src, args.frames, args.strength, seed)
            bound = best_homography_bound(scene)
            for model in args.models.split(","):
                cfg = TrackerConfig.from_mapping({**params, "motion_model": model})
                mean_j, claimed, _ = track(scene, cfg)
                med, p99, cpu_med, cpu_p99 = model_cost(scene, cfg)
                row = dict(scene=f"{name}/s{seed}", model=model, mean_jaccard=round(mean_j, 4),
                           claimed=round(claimed, 3), bound=round(bound, 4), model_ms_median=round(med, 3),
                           model_ms_p99=round(p99, 3), model_cpu_ms_median=round(cpu_med, 3),
                           model_cpu_ms_p99=round(cpu_p99, 3))
                rows.append(row)
                if not args.json:
                    print(f"{row['scene']:14s} {model:10s} J={mean_j:.3f} claimed={claimed:.2f} "
                          f"bound={bound:.3f} model ms median={med:.2f} p99={p99:.2f} "
                          f"(CPU {cpu_med:.2f} / {cpu_p99:.2f})", flush=True)
    for model in args.models.split(","):
        js = [r["mean_jaccard"] for r in rows if r["model"] == model]
        meds = [r["model_ms_median"] for r in rows if r["model"] == model]
        if not args.json:
            print(f"{'mean':14s} {model:10s} J={np.mean(js):.3f} (min {np.min(js):.3f}) "
                  f"model ms median={np.median(meds):.2f}")
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
