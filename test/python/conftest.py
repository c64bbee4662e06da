"""Shared fixtures: real tissue frames (the footage, docs/footage.md) under known motion."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from softtrack.footage import FootageError
from softtrack.synthetic import Motion, data_dir, make_sequence

REPO = Path(__file__).resolve().parents[2]


def pytest_configure(config):
    # No complete copy of the footage: the resolver's one line and exit status 2, before any test
    # module reads a frame (and fails in its own words).
    try:
        data_dir()
    except FootageError as exc:
        pytest.exit(f"softtrack: error: {exc}", returncode=2)


@pytest.fixture(scope="session")
def panning_sequence():
    """60 frames 1280x720 of a real in-vivo frame under a smooth known pan/rotation/zoom."""
    return make_sequence(60, Motion(pan=(2.5, 1.2)))


@pytest.fixture(scope="session")
def blackout_sequence():
    """Frames 25-29 black, and the view jumps by (45, 25) px when it comes back."""
    return make_sequence(70, Motion(pan=(1.5, 0.8), jumps=[(30, 45.0, 25.0)]), blackouts=[(25, 30)])


#: the frames of the real-texture scene real3 around its 0.5 s black-out (178-190)
REAL3_BLACKOUT_FRAMES = (160, 200)


@pytest.fixture(scope="session")
def real3_across_blackout():
    """real3's frames 160-200 (the black-out is 178-190; no instrument over the AC after it):
    [(image, truth)], rendered once for the tests that follow the AC across it."""
    from softtrack.sim import realwarp

    first, last = REAL3_BLACKOUT_FRAMES
    scene = realwarp.make_scene("real3")
    rng = np.random.default_rng(0)
    frames = [scene.render(i, rng) for i in range(first, last + 1)]
    blackout = [first + k for k, (_, t) in enumerate(frames) if t.blackout]
    assert blackout == list(range(178, 191))
    assert all(t.instrument_fraction == 0 for _, t in frames[191 - first:])
    return frames


def run_cli(*args, cwd=None):
    """`python -m softtrack ARGS` with the venv's python, as a user would run it."""
    return subprocess.run([sys.executable, "-m", "softtrack", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


def write_scene(name, n_frames, folder):
    """The first ``n_frames`` of the real-texture scene ``name`` as `softtrack simulate` renders
    them, written to ``folder``/frames as PNGs with the drawn polygon as ``folder``/poly.json;
    returns (folder, each frame's truth)."""
    import json

    import cv2

    from softtrack.sim import realwarp

    scene = realwarp.make_scene(name)
    rng = np.random.default_rng(scene.definition.base_seed * 7919 + scene.seed)  # as `softtrack simulate`
    (folder / "frames").mkdir()
    truths = []
    for i in range(n_frames):
        image, truth = scene.render(i, rng)
        cv2.imwrite(str(folder / "frames" / f"{i:06d}.png"), image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        truths.append(truth)
    (folder / "poly.json").write_text(json.dumps({"polygon": np.round(scene.drawn, 3).tolist()}))
    return folder, truths


def track_scene(scene, *params):
    """`softtrack track` on a folder of write_scene as a user runs it (realtime, fed at 25 fps),
    with ``--param`` ``params``; each frame's Jaccard against the truth (None: nothing claimed)."""
    import json

    from softtrack.geometry import polygon_jaccard

    folder, truths = scene
    out = folder / f"out{abs(hash(params))}.jsonl"
    args = [a for p in params for a in ("--param", p)]
    proc = run_cli("track", folder / "frames", "--polygon", folder / "poly.json", "--output", out, "--quiet", *args)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == len(truths)
    return [None if row["polygon"] is None else polygon_jaccard(np.asarray(row["polygon"]), t.polygon)
            for row, t in zip(rows, truths)]
