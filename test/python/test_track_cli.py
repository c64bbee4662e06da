"""`softtrack track` as a user runs it (`python -m softtrack`), including every bad input."""

import json

import cv2
import numpy as np
import pytest

from softtrack.synthetic import make_sequence

from conftest import run_cli


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("clip")
    seq = make_sequence(12)
    (d / "frames").mkdir()
    for i, f in enumerate(seq.frames):
        cv2.imwrite(str(d / "frames" / f"{i:04d}.png"), f)
    (d / "poly.json").write_text(json.dumps({"polygon": seq.polygon.tolist()}))
    writer = cv2.VideoWriter(str(d / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25, (1280, 720))
    for f in seq.frames:
        writer.write(f)
    writer.release()
    return d, seq


def assert_one_line_error(proc, *words):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    # the progress bar redraws itself with \r; the error is the one line after it
    lines = [l for l in proc.stderr.splitlines() if l.strip() and "frame/s" not in l and "%|" not in l]
    assert len(lines) == 1 and lines[0].startswith("softtrack: error:"), proc.stderr
    assert proc.stderr.rstrip("\n").splitlines()[-1] == lines[0]
    for w in words:
        assert w in lines[0], lines[0]


@pytest.mark.parametrize("source", ["frames", "clip.avi"])
def test_track_writes_one_line_per_frame_and_an_overlay(clip, tmp_path, source):
    d, seq = clip
    out, overlay = tmp_path / "out.jsonl", tmp_path / "overlay.mp4"
    proc = run_cli("track", d / source, "--polygon", d / "poly.json", "--output", out,
                   "--overlay", overlay, "--fps", 0)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    assert [l["frame"] for l in lines] == list(range(len(seq.frames)))
    keys = {"frame", "phase", "polygon", "reliability", "tracker_reliability", "trackers", "ms", "refind_hops",
            "occluded_fraction"}
    assert all(set(l) == keys for l in lines)
    assert all(0.0 <= l["occluded_fraction"] <= 1.0 for l in lines)  # claimed in every frame
    assert lines[0]["phase"] == "init" and all(l["polygon"] for l in lines)
    assert all(l["ms"] > 0 for l in lines)
    assert "frame" in proc.stderr  # the progress bar
    cap = cv2.VideoCapture(str(overlay))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = cap.read()
    assert ok and n == len(seq.frames) and first.shape == (720, 1280, 3)


def test_quiet_prints_nothing(clip, tmp_path):
    d, _ = clip
    proc = run_cli("track", d / "frames", "--polygon", d / "poly.json", "--output", tmp_path / "o.jsonl",
                   "--quiet", "--fps", 0, "--mode", "thesis")
    assert proc.returncode == 0 and proc.stderr == ""


@pytest.mark.parametrize("polygon, words", [
    ({"polygon": [[10, 10], [50, 50]]}, ["at least 3"]),
    ({"polygon": [[10, 10], [20, 20], [30, 30]]}, ["zero area"]),
    ({"polygon": [[100, 100], [600, 500], [600, 100], [100, 400]]}, ["self-intersecting"]),
    ({"polygon": [[100, 100], [2000, 100], [100, 400]]}, ["outside the 1280x720 frame"]),
    ({"points": []}, ["must hold"]),
    ("not json", ["not JSON"]),
])
def test_bad_polygons(clip, tmp_path, polygon, words):
    d, _ = clip
    p = tmp_path / "p.json"
    p.write_text(polygon if isinstance(polygon, str) else json.dumps(polygon))
    proc = run_cli("track", d / "frames", "--polygon", p, "--output", tmp_path / "o.jsonl", "--quiet")
    assert_one_line_error(proc, *words)


def test_bad_inputs(clip, tmp_path):
    d, _ = clip
    poly = d / "poly.json"
    assert_one_line_error(run_cli("track", tmp_path / "nope.mp4", "--polygon", poly, "--output",
                                  tmp_path / "o.jsonl"), "not found")
    (tmp_path / "empty").mkdir()
    assert_one_line_error(run_cli("track", tmp_path / "empty", "--polygon", poly, "--output",
                                  tmp_path / "o.jsonl"), "no images")
    fake = tmp_path / "fake.mp4"
    fake.write_text("this is not a video")
    assert_one_line_error(run_cli("track", fake, "--polygon", poly, "--output", tmp_path / "o.jsonl"),
                          "fake.mp4")
    assert_one_line_error(run_cli("track", d / "frames", "--polygon", tmp_path / "missing.json",
                                  "--output", tmp_path / "o.jsonl"), "polygon file not found")
    assert_one_line_error(run_cli("track", d / "frames", "--polygon", poly, "--output",
                                  tmp_path / "no" / "such" / "dir" / "o.jsonl"), "cannot write")
    assert_one_line_error(run_cli("track", d / "frames", "--polygon", poly, "--output",
                                  tmp_path / "o.jsonl", "--param", "scale=9"), "scale")
    assert_one_line_error(run_cli("track", d / "frames", "--polygon", poly, "--output",
                                  tmp_path / "o.jsonl", "--param", "frame_area_change=1"),
                          "frame_area_change must be 0 (off) or > 1")


def test_gray_frames_are_refused(clip, tmp_path):
    d, seq = clip
    gray = tmp_path / "gray"
    gray.mkdir()
    for i, f in enumerate(seq.frames[:3]):
        cv2.imwrite(str(gray / f"{i:04d}.png"), cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    proc = run_cli("track", gray, "--polygon", d / "poly.json", "--output", tmp_path / "o.jsonl")
    assert_one_line_error(proc, "frame 0", "colour")


def test_error_part_way_keeps_every_line_and_names_the_frame(clip, tmp_path):
    d, seq = clip
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for i, f in enumerate(seq.frames[:8]):
        img = f if i < 5 else cv2.resize(f, (640, 360))
        cv2.imwrite(str(mixed / f"{i:04d}.png"), img)
    out = tmp_path / "o.jsonl"
    proc = run_cli("track", mixed, "--polygon", d / "poly.json", "--output", out, "--fps", 0)
    assert_one_line_error(proc, "frame 5", "size changed", "5 frames written")
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    assert [l["frame"] for l in lines] == [0, 1, 2, 3, 4]
    # an unreadable image part-way is reported the same way
    (mixed / "0003.png").write_bytes(b"garbage")
    proc = run_cli("track", mixed, "--polygon", d / "poly.json", "--output", out, "--fps", 0)
    assert_one_line_error(proc, "frame 3", "cannot read", "3 frames written")
    assert len(out.read_text().splitlines()) == 3


def test_bench_prints_median_and_p99(tmp_path):
    proc = run_cli("bench", "--frames", 30, "--every", 15, "--size", "640x360", "--fps", 0, "--json")
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout)
    assert "cores" in figures["machine"] and figures["host_reference_ms"] > 0
    modes = {m["mode"]: m for m in figures["modes"]}
    assert set(modes) == {"realtime", "templates", "thesis"}
    for m in modes.values():
        assert m["all_frames_ms"]["n"] == 29 and m["all_frames_ms"]["p99"] >= m["all_frames_ms"]["median"] > 0
        # every black-out puts the tracker in re-initialization; in the realtime modes the worker's
        # attempt may still be running when the 29 frames (fed as fast as possible) are over
        assert m["reinit_frame_ms"]["n"] >= 1
    assert modes["thesis"]["reinit_attempts"] >= 1


def test_bench_param_sets_a_tracker_parameter_in_every_mode_and_a_bad_one_is_one_line():
    from softtrack.bench import mode_config
    cfg = mode_config("templates", {"surround_width": 0, "max_trackers": 90})
    assert cfg.surround_width == 0 and cfg.max_trackers == 90 and not cfg.scene_recovery
    assert mode_config("thesis", {"max_trackers": 90}).motion_model == "homography"
    proc = run_cli("bench", "--frames", 12, "--every", 6, "--size", "320x240", "--fps", 0, "--modes",
                   "realtime", "--param", "surround_width=0", "--param", "max_trackers=90", "--json")
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout)
    assert figures["params"] == {"surround_width": 0, "max_trackers": 90}
    assert figures["modes"][0]["all_frames_ms"]["n"] == 11
    for bad, says in ((["--param", "no_such=1"], "unknown tracker parameter"),
                      (["--param", "max_trackers"], "KEY=VALUE"),
                      (["--param", "motion_model=spline"], "motion_model")):
        proc = run_cli("bench", "--frames", 12, "--every", 6, "--modes", "realtime", *bad)
        assert proc.returncode == 2 and says in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stdout == "", proc.stderr


def test_host_reference_is_a_positive_time_and_leaves_opencv_threads_alone():
    import cv2
    from softtrack.bench import host_line, host_reference_ms
    before = cv2.getNumThreads()
    assert 0 < host_reference_ms(repeats=5) < 1000
    assert cv2.getNumThreads() == before  # it runs on one thread, then gives back the caller's setting
    assert "host reference 1.50 ms" in host_line(1.5)
    with pytest.raises(ValueError, match="repeats"):
        host_reference_ms(repeats=0)


def test_a_huge_polygon_file_is_refused_by_its_size_before_it_is_parsed(clip, tmp_path):
    # a million vertices (15 MB): parsing it took 2.4 s before its vertex count could be refused
    d, _ = clip
    p = tmp_path / "huge.json"
    p.write_text(json.dumps({"polygon": [[100 + i % 7, 100 + i % 5] for i in range(1_000_000)]}))
    proc = run_cli("track", d / "frames", "--polygon", p, "--output", tmp_path / "o.jsonl", "--quiet")
    assert_one_line_error(proc, "huge.json", "bytes")


def test_frames_are_paced_by_the_clock_not_by_the_frame_before():
    """softtrack.frames.wait_until_due (softtrack track, softtrack bench, tools/loss_reasons.py):
    a frame waits until it is due, a late one does not wait, no rate means no wait."""
    import time

    from softtrack.frames import wait_until_due

    start = time.perf_counter()
    wait_until_due(start, 3, 50.0)  # due 60 ms after start
    assert 0.055 <= time.perf_counter() - start < 0.5
    late = time.perf_counter()
    wait_until_due(start, 1, 50.0)  # was due 20 ms after start: long past
    wait_until_due(late, 1000, 0.0)
    wait_until_due(late, 1000, None)
    assert time.perf_counter() - late < 0.05
