"""The baseline trackers on a real endoscope frame moved by a known translation."""

import json

import cv2
import numpy as np
import pytest

from softtrack.cli import main
from softtrack.evaluation import baselines, metrics
from softtrack.synthetic import data_dir

FRAME = data_dir() / "surgt_stereo" / "left" / "0000.png"
POLYGON = np.array([[250, 200], [390, 190], [400, 320], [260, 330]], float)
STEP = np.array([2.0, 1.0])  # px per frame, at half resolution (640x512)
FRAMES = 6


@pytest.fixture(scope="module")
def moved_sequence():
    """(frames, true polygon per frame): the real frame at half size shifted by STEP per frame."""
    image = cv2.resize(cv2.imread(str(FRAME)), (640, 512), interpolation=cv2.INTER_AREA)
    frames, truths = [], []
    for i in range(FRAMES):
        dx, dy = STEP * i
        frames.append(cv2.warpAffine(image, np.float32([[1, 0, dx], [0, 1, dy]]), (640, 512)))
        truths.append(POLYGON + STEP * i)
    return frames, truths


def write_folder(folder, frames):
    folder.mkdir()
    for i, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:04d}.png"), frame)
    return folder


def test_lk_baseline_follows_a_known_translation(moved_sequence, tmp_path):
    frames, truths = moved_sequence
    out = tmp_path / "lk.jsonl"
    with out.open("w") as stream:
        assert baselines.run("lk", frames, POLYGON, stream) == FRAMES
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["frame"] for line in lines] == list(range(FRAMES))
    assert lines[0]["phase"] == "init" and lines[1]["phase"] == "tracking"
    for line, truth in zip(lines, truths):
        assert line["polygon"] is not None
        assert metrics.jaccard(np.array(line["polygon"]), truth) >= 0.9
        assert line["trackers"] >= 4


def test_lk_baseline_never_re_detects(moved_sequence):
    frames, _ = moved_sequence
    tracker = baselines.LKHomographyBaseline()
    tracker.init(frames[0], POLYGON)
    black = np.zeros_like(frames[0])
    polygon, phase, _ = tracker.update(black)  # no texture: LK loses every point
    assert polygon is None and phase == "lost"
    polygon, phase, trackers = tracker.update(frames[1])  # the texture is back, the points not
    assert polygon is None and phase == "lost" and trackers < 4


def test_csrt_baseline_cli_writes_one_line_per_frame_that_evaluate_scores(
        moved_sequence, tmp_path, capsys):
    frames, truths = moved_sequence
    folder = write_folder(tmp_path / "left", frames)
    polygon_file = tmp_path / "polygon.json"
    polygon_file.write_text(json.dumps({"polygon": POLYGON.tolist()}))
    out = tmp_path / "csrt.jsonl"
    assert main(["baseline", "csrt", str(folder), "--polygon", str(polygon_file),
                 "--output", str(out)]) == 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["frame"] for line in lines] == list(range(FRAMES))
    assert all(line["trackers"] in (0, 1) and line["ms"] >= 0 for line in lines)
    gt = tmp_path / "gt.jsonl"
    gt.write_text("".join(json.dumps({"frame": i, "polygon": t.tolist(), "visibility": "SAV"})
                          + "\n" for i, t in enumerate(truths)))
    assert main(["evaluate", str(out), "--gt", str(gt), "--json"]) == 0  # size from left/
    result = json.loads(capsys.readouterr().out)
    assert result["frames"]["scored"] == FRAMES and result["inputs"]["image_size"] == [640, 512]
    assert result["quality"]["claimed_while_visible"]["n"] >= 1


def test_csrt_polygon_follows_the_box():
    tracker = baselines.CSRTBaseline()
    tracker.polygon0 = np.array([[0, 0], [10, 0], [10, 20]], float)
    tracker.box0 = (0, 0, 10, 20)
    moved = tracker.polygon_for_box((5, 5, 20, 40))  # centre (5, 10) -> (15, 25), scale 2
    np.testing.assert_allclose(moved, [[5, 5], [25, 5], [25, 45]])


def test_baseline_bad_inputs_are_one_line_errors(tmp_path, capsys):
    polygon_file = tmp_path / "polygon.json"
    polygon_file.write_text(json.dumps({"polygon": [[0, 0], [1, 1]]}))
    good_polygon = tmp_path / "good.json"
    good_polygon.write_text(json.dumps({"polygon": [[0, 0], [9, 0], [9, 9]]}))
    folder = tmp_path / "left"
    folder.mkdir()
    cv2.imwrite(str(folder / "0000.png"), np.zeros((32, 32, 3), np.uint8))
    for args, fragment in (
            (["lk", str(tmp_path / "missing"), "--polygon", str(good_polygon)], "not found"),
            (["lk", str(folder), "--polygon", str(polygon_file)], "at least 3 points"),
            (["csrt", str(folder), "--polygon", str(tmp_path / "none.json")], "not found")):
        assert main(["baseline", *args, "--output", str(tmp_path / "o.jsonl")]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and fragment in err, err
        assert not (tmp_path / "o.jsonl").exists()  # nothing written before the input is known
