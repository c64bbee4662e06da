"""softtrack evaluate: metrics against hand-computed cases, the CLI, and every bad input."""

import json

import numpy as np
import pytest

from softtrack.cli import main
from softtrack.evaluation import metrics
from softtrack.evaluation.evaluate import evaluate
from softtrack.evaluation.records import load_gt, load_out

SQUARE = [[0, 0], [10, 0], [10, 10], [0, 10]]
IMAGE = "100x100"


def shifted(polygon, dx, dy=0.0):
    return [[x + dx, y + dy] for x, y in polygon]


def out_line(frame, polygon, phase="tracking", trackers=20, ms=10.0, reliability=0.9):
    return {"frame": frame, "phase": phase, "polygon": polygon, "reliability": reliability,
            "tracker_reliability": None, "trackers": trackers, "ms": ms}


def gt_line(frame, polygon, visibility):
    return {"frame": frame, "polygon": polygon, "visibility": visibility}


def write_jsonl(path, objects):
    path.write_text("".join(json.dumps(o) + "\n" for o in objects))
    return path


def run_json(capsys, out, gt, *extra):
    status = main(["evaluate", str(out), "--gt", str(gt), "--image-size", IMAGE, "--json",
                   *extra])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    return json.loads(captured.out)


# --- Jaccard ---------------------------------------------------------------------------------

def test_jaccard_unit_squares_shifted_by_half_is_one_third():
    unit = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert metrics.jaccard(unit, unit + [0.5, 0]) == pytest.approx(1 / 3, abs=0.002)


def test_jaccard_identical_disjoint_contained():
    square = np.array(SQUARE, float)
    assert metrics.jaccard(square, square) == pytest.approx(1.0, abs=1e-9)
    assert metrics.jaccard(square, square + [20, 0]) == 0.0
    inner = np.array([[2.5, 2.5], [7.5, 2.5], [7.5, 7.5], [2.5, 7.5]])
    assert metrics.jaccard(square, inner) == pytest.approx(0.25, abs=0.002)


def test_jaccard_non_convex_polygon():
    # an L (area 75: the 10x10 square minus its top-right 5x5 quarter) against the square
    ell = np.array([[0, 0], [10, 0], [10, 5], [5, 5], [5, 10], [0, 10]], float)
    assert metrics.jaccard(ell, np.array(SQUARE, float)) == pytest.approx(0.75, abs=0.002)


def test_jaccard_of_degenerate_polygon_is_zero():
    assert metrics.jaccard(np.array([[0, 0], [10, 0]]), np.array(SQUARE, float)) == 0.0


def test_clipping_to_the_image():
    # truth half out of a 100x100 image (x from -10 to 10); the claim covers exactly the visible half
    truth = np.array(SQUARE, float) * [2, 1] - [10, 0]
    claim = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    assert metrics.jaccard(claim, truth) == pytest.approx(0.5, abs=0.002)  # unclipped
    assert metrics.jaccard(claim, truth, (100, 100)) == pytest.approx(1.0, abs=0.002)
    assert metrics.inside_fraction(truth, (100, 100)) == pytest.approx(0.5, abs=0.002)
    assert metrics.inside_fraction(claim, (100, 100)) == pytest.approx(1.0, abs=1e-9)
    assert metrics.jaccard(claim - [50, 0], truth - [50, 0], (100, 100)) == 0.0  # all outside


# --- confusion: both rules ------------------------------------------------------------------

def test_frame_outcome_rules():
    cases = [  # present, claimed, J -> strict, thesis at t = 0.5
        (True, True, 0.9, {"TP": 1}, {"TP": 1}),
        (True, True, 0.2, {"FP": 1, "FN": 1}, {"ignored": 1}),
        (True, False, None, {"FN": 1}, {"FN": 1}),
        (False, True, None, {"FP": 1}, {"FP": 1}),
        (False, False, None, {"TN": 1}, {"TN": 1}),
    ]
    for present, claimed, value, strict, thesis in cases:
        assert metrics.frame_outcome(present, claimed, value, 0.5, "strict") == strict
        assert metrics.frame_outcome(present, claimed, value, 0.5, "thesis") == thesis


def hand_built_pair(tmp_path):
    """Nine frames with known Jaccards: 1, 9/11 = 0.818, 0.6, 1/3, 0.75 and every other case."""
    frames = [  # (visibility, GT polygon, OUT polygon)
        ("SAV", SQUARE, SQUARE),  # 0: J = 1
        ("SAV", SQUARE, shifted(SQUARE, 1)),  # 1: J = 9/11
        ("SAV", SQUARE, shifted(SQUARE, 2.5)),  # 2: J = 0.6
        ("PO", SQUARE, shifted(SQUARE, 5)),  # 3: J = 1/3
        ("SAV", SQUARE, None),  # 4: present, not claimed
        ("TO", None, SQUARE),  # 5: absent, claimed
        ("OFV", None, None),  # 6: absent, not claimed
        ("TO", None, None),  # 7: absent, not claimed
        ("SAV", SQUARE, shifted(SQUARE, 10 / 7)),  # 8: J = 0.75
    ]
    gt = write_jsonl(tmp_path / "gt.jsonl",
                     [gt_line(i, g, v) for i, (v, g, _) in enumerate(frames)])
    out = write_jsonl(tmp_path / "out.jsonl",
                      [out_line(i, o) for i, (_, _, o) in enumerate(frames)])
    return out, gt


EXPECTED = {  # threshold -> rule -> (TP, FP, FN, TN, ignored), counted by hand
    "0.3": {"strict": (5, 1, 1, 2, 0), "thesis": (5, 1, 1, 2, 0)},
    "0.5": {"strict": (4, 2, 2, 2, 0), "thesis": (4, 1, 1, 2, 1)},
    "0.7": {"strict": (3, 3, 3, 2, 0), "thesis": (3, 1, 1, 2, 2)},
    "0.8": {"strict": (2, 4, 4, 2, 0), "thesis": (2, 1, 1, 2, 3)},
}


def test_confusion_tables_of_hand_built_pair(tmp_path, capsys):
    out, gt = hand_built_pair(tmp_path)
    result = run_json(capsys, out, gt)
    for threshold, rules in EXPECTED.items():
        for rule, counts in rules.items():
            cell = result["detection"][rule][threshold]
            got = tuple(cell[k] for k in ("TP", "FP", "FN", "TN", "ignored"))
            assert got == counts, (threshold, rule)
    strict, thesis = result["detection"]["strict"]["0.8"], result["detection"]["thesis"]["0.8"]
    assert strict["precision"] == pytest.approx(2 / 6) and strict["recall"] == pytest.approx(2 / 6)
    assert strict["accuracy"] == pytest.approx(4 / 12) and strict["f1"] == pytest.approx(1 / 3)
    assert thesis["precision"] == pytest.approx(2 / 3) and thesis["recall"] == pytest.approx(2 / 3)
    assert thesis["accuracy"] == pytest.approx(4 / 6) and thesis["f1"] == pytest.approx(2 / 3)
    quality = result["quality"]["claimed_while_visible"]
    values = [1, 9 / 11, 0.6, 1 / 3, 0.75]
    assert quality["n"] == 5 and quality["mean"] == pytest.approx(np.mean(values), abs=0.002)
    assert quality["min"] == pytest.approx(1 / 3, abs=0.002) and quality["max"] == pytest.approx(1)
    assert result["quality"]["visible_unclaimed_as_zero"]["mean"] == pytest.approx(
        np.sum(values) / 6, abs=0.002)
    vis = result["visibility"]
    assert (vis["SAV"]["frames"], vis["SAV"]["claimed"]) == (5, 4)
    assert (vis["PO"]["frames"], vis["PO"]["claimed"]) == (1, 1)
    assert (vis["TO"]["frames"], vis["TO"]["claimed"]) == (2, 1)
    assert (vis["OFV"]["frames"], vis["OFV"]["claimed"]) == (1, 0)
    assert vis["TO+OFV"]["claimed_fraction"] == pytest.approx(1 / 3)


def test_every_scores_only_multiples(tmp_path, capsys):
    out, gt = hand_built_pair(tmp_path)
    result = run_json(capsys, out, gt, "--every", "4")  # frames 0 (J 1), 4 (unclaimed), 8 (0.75)
    assert result["frames"]["scored"] == 3
    cell = result["detection"]["strict"]["0.8"]
    assert (cell["TP"], cell["FP"], cell["FN"], cell["TN"]) == (1, 1, 2, 0)
    cell = result["detection"]["thesis"]["0.5"]
    assert (cell["TP"], cell["FP"], cell["FN"], cell["TN"], cell["ignored"]) == (2, 0, 1, 0, 0)


def test_thesis_rule_rewards_a_polygon_that_never_moves(tmp_path, capsys):
    # the truth drifts 1 px per frame; the "tracker" repeats the first polygon forever
    frames = range(20)
    gt = write_jsonl(tmp_path / "gt.jsonl",
                     [gt_line(i, shifted(SQUARE, 1.0 * i), "SAV") for i in frames])
    out = write_jsonl(tmp_path / "out.jsonl", [out_line(i, SQUARE) for i in frames])
    result = run_json(capsys, out, gt)
    thesis = result["detection"]["thesis"]["0.8"]
    assert thesis["precision"] == thesis["recall"] == thesis["f1"] == 1.0
    assert thesis["TP"] == 2 and thesis["ignored"] == 18  # J(1 px) = 9/11 >= 0.8, then < 0.8
    strict = result["detection"]["strict"]["0.8"]
    assert (strict["TP"], strict["FP"], strict["FN"]) == (2, 18, 18)
    assert strict["f1"] == pytest.approx(0.1)


# --- recovery and phases ---------------------------------------------------------------------

def test_recovery_events_from_flags():
    # frames:      0  1  2  3  4  5  6  7  8  9
    hidden = [0, 0, 1, 1, 0, 0, 0, 1, 0, 0]
    half = [1, 1, 0, 0, 1, 1, 1, 0, 1, 1]
    recovered = [1, 1, 0, 0, 0, 0, 1, 0, 0, 0]
    events = metrics.recovery_events(list(range(10)), *(list(map(bool, x))
                                                         for x in (hidden, half, recovered)))
    assert events == [
        {"visible_again": 4, "recovered_at": 6, "frames": 2, "window": None},
        {"visible_again": 8, "recovered_at": None, "frames": None, "window": 2},
    ]


def test_recovery_waits_for_half_visible_and_ends_if_hidden_again():
    frames = list(range(8))
    hidden = [False, True, False, False, False, True, False, False]
    half = [True, False, False, True, True, False, True, True]  # frame 2: present, < 50 % in view
    recovered = [True, False, True, False, False, False, False, True]
    events = metrics.recovery_events(frames, hidden, half, recovered)
    assert events == [
        {"visible_again": 3, "recovered_at": None, "frames": None, "window": 2},
        {"visible_again": 6, "recovered_at": 7, "frames": 1, "window": None},
    ]


def test_recovery_through_evaluate_uses_image_fraction(tmp_path, capsys):
    # the AC leaves the 100x100 image to the right (OFV), comes back partly (PO): 20 % in view at
    # frame 3, 60 % at frame 4; the tracker gets it right from frame 6 on: recovery = 2 frames
    xs = {0: 50, 1: 95, 2: 120, 3: 98, 4: 94, 5: 90, 6: 85, 7: 80}
    vis = {0: "SAV", 1: "PO", 2: "OFV", 3: "PO", 4: "PO", 5: "PO", 6: "PO", 7: "SAV"}
    gt = write_jsonl(tmp_path / "gt.jsonl",
                     [gt_line(i, shifted(SQUARE, x) if vis[i] != "OFV" else None, vis[i])
                      for i, x in xs.items()])
    out = write_jsonl(tmp_path / "out.jsonl", [
        out_line(i, shifted(SQUARE, xs[i]) if i in (0, 6, 7) else None,
                 phase="tracking" if i in (0, 6, 7) else "reinit") for i in xs])
    result = run_json(capsys, out, gt)
    assert result["recovery"]["events"] == [
        {"visible_again": 4, "recovered_at": 6, "frames": 2, "window": None}]
    assert result["recovery"]["mean_frames"] == 2 and result["recovery"]["not_recovered"] == 0


def test_recovery_uses_the_gts_visible_fraction_when_it_has_one(tmp_path, capsys):
    # an instrument slides off the AC: labelled PO from the first uncovered pixel (frame 2), but
    # half visible only from frame 4; the tracker has it from frame 5: recovery = 1 frame, not 3
    vis = {0: "SAV", 1: "TO", 2: "PO", 3: "PO", 4: "PO", 5: "PO", 6: "SAV"}
    fraction = {0: 1.0, 1: 0.0, 2: 0.05, 3: 0.3, 4: 0.55, 5: 0.8, 6: 1.0}
    gt = write_jsonl(tmp_path / "gt.jsonl", [
        dict(gt_line(i, SQUARE if v != "TO" else None, v), visible_fraction=fraction[i])
        for i, v in vis.items()])
    out = write_jsonl(tmp_path / "out.jsonl", [
        out_line(i, SQUARE if i in (0, 5, 6) else None) for i in vis])
    result = run_json(capsys, out, gt)
    assert result["recovery"]["events"] == [
        {"visible_again": 4, "recovered_at": 5, "frames": 1, "window": None}]
    bad = write_jsonl(tmp_path / "bad.jsonl", [dict(gt_line(0, SQUARE, "SAV"), visible_fraction=1.5)])
    assert main(["evaluate", str(out), "--gt", str(bad), "--image-size", IMAGE]) == 2
    assert "visible_fraction" in capsys.readouterr().err


def test_tracking_phase_runs_and_effective_ones(tmp_path, capsys):
    phases = ["init", "tracking", "tracking", "reinit", "tracking", "tracking", "tracking",
              "tracking", "reinit", "tracking"]
    assert metrics.runs_of(phases) == [(1, 2), (4, 4), (9, 1)]
    gt = write_jsonl(tmp_path / "gt.jsonl", [gt_line(i, SQUARE, "SAV") for i in range(10)])
    out = write_jsonl(tmp_path / "out.jsonl", [
        out_line(i, None if p == "reinit" else SQUARE, phase=p, trackers=10 + i, ms=10 + 10 * i)
        for i, p in enumerate(phases)])
    result = run_json(capsys, out, gt)
    assert result["phases"]["tracking_runs"] == [2, 4, 1]
    assert result["phases"]["tracking_run_starts"] == [1, 4, 9]
    assert result["phases"]["effective_runs"] == [4]
    assert result["phases"]["counts"] == {"init": 1, "tracking": 7, "reinit": 2}
    assert result["trackers"]["min"] == 10 and result["trackers"]["max"] == 19
    assert result["speed"]["ms"]["mean"] == pytest.approx(55.0)
    assert result["speed"]["hz"]["max"] == pytest.approx(100.0)
    assert result["speed"]["hz"]["min"] == pytest.approx(10.0)
    assert result["reliability"]["n"] == 10 and result["reliability"]["mean"] == pytest.approx(0.9)


# --- output formats --------------------------------------------------------------------------

def test_text_output_has_strict_rule_first(tmp_path, capsys):
    out, gt = hand_built_pair(tmp_path)
    assert main(["evaluate", str(out), "--gt", str(gt), "--image-size", IMAGE]) == 0
    text = capsys.readouterr().out
    assert text.index("strict rule") < text.index("thesis rule")
    for title in ("AC quality", "Visibility", "Recovery", "live trackers", "Hz",
                  "reliability index", "effective phase"):
        assert title in text


def test_report_writes_markdown_and_pngs(tmp_path, capsys):
    out, gt = hand_built_pair(tmp_path)
    report = tmp_path / "report"
    result = run_json(capsys, out, gt, "--report", str(report))
    text = (report / "report.md").read_text()
    assert "| 0.8 | 2 | 4 | 4 | 2 | 0 |" in text  # the strict table's row at 0.8
    for name in ("jaccard.png", "trackers.png", "hz.png", "phases.png"):
        assert f"]({name})" in text
        assert (report / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["inputs"]["report"] == str(report / "report.md")


def test_image_size_is_taken_from_the_simulator_folder(tmp_path, capsys):
    import cv2

    (tmp_path / "left").mkdir()
    cv2.imwrite(str(tmp_path / "left" / "000000.png"), np.zeros((48, 64, 3), np.uint8))
    out, gt = hand_built_pair(tmp_path)
    assert main(["evaluate", str(out), "--gt", str(gt), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["inputs"]["image_size"] == [64, 48]


# --- bad inputs: one line and exit 2 ---------------------------------------------------------

def expect_error(capsys, out, gt, fragment, image_size=IMAGE):
    args = ["evaluate", str(out), "--gt", str(gt)]
    if image_size:
        args += ["--image-size", image_size]
    assert main(args) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "\n" not in err and err.startswith("softtrack: error:"), err
    assert fragment in err, err
    assert captured.out == ""
    return err


GOOD_GT = [gt_line(0, SQUARE, "SAV"), gt_line(1, SQUARE, "SAV")]
GOOD_OUT = [out_line(0, SQUARE), out_line(1, SQUARE)]


@pytest.mark.parametrize("which, lines, fragment", [
    ("out", ["not json"], "not JSON"),
    ("out", ["[1, 2]"], "not a JSON object"),
    ("out", [json.dumps({"frame": 0, "polygon": SQUARE})], "missing key(s) phase"),
    ("out", [json.dumps(out_line("0", SQUARE))], "'frame' must be"),
    ("out", [json.dumps(out_line(-1, SQUARE))], "'frame' must be"),
    ("out", [json.dumps(out_line(0, "square"))], "'polygon' must be"),
    ("out", [json.dumps(out_line(0, [[0, 0], [1], [2, 2]]))], "point that is not"),
    ("out", [json.dumps(out_line(0, [[0, 0], [1, "a"], [2, 2]]))], "point that is not"),
    ("out", [json.dumps(out_line(0, SQUARE, trackers=2.5))], "'trackers' must be"),
    ("out", [json.dumps(out_line(0, SQUARE, ms=-1))], "'ms' must be"),
    ("out", [json.dumps(out_line(0, SQUARE, phase=3))], "'phase' must be"),
    ("out", [json.dumps(out_line(0, SQUARE, reliability="high"))], "'reliability' must be"),
    ("out", [json.dumps(out_line(0, SQUARE)), json.dumps(out_line(0, SQUARE))],
     "duplicate frame 0"),
    ("out", [json.dumps(out_line(0, SQUARE)), "", json.dumps(out_line(1, SQUARE))],
     "empty line"),
    ("out", [], "empty"),
    ("gt", [json.dumps(gt_line(0, [[0, 0], [1, 1]], "SAV"))], "at least 3 needed"),
    ("gt", [json.dumps(gt_line(0, None, "PO"))], "needs a polygon"),
    ("gt", [json.dumps(gt_line(0, SQUARE, "hidden"))], "'visibility' must be one of"),
    ("gt", [json.dumps({"frame": 0, "polygon": SQUARE})], "missing key(s) visibility"),
    ("gt", [json.dumps(gt_line(1, SQUARE, "SAV")), json.dumps(gt_line(1, SQUARE, "SAV"))],
     "duplicate frame 1"),
])
def test_malformed_lines_are_one_line_errors(tmp_path, capsys, which, lines, fragment):
    out = write_jsonl(tmp_path / "out.jsonl", GOOD_OUT)
    gt = write_jsonl(tmp_path / "gt.jsonl", GOOD_GT)
    target = out if which == "out" else gt
    target.write_text("".join(line + "\n" for line in lines))
    err = expect_error(capsys, out, gt, fragment)
    assert str(target) in err  # the message names the file (and the line, where there is one)


def test_error_names_file_and_line(tmp_path, capsys):
    out = write_jsonl(tmp_path / "out.jsonl", GOOD_OUT)
    gt = tmp_path / "gt.jsonl"
    gt.write_text(json.dumps(GOOD_GT[0]) + "\n{broken\n")
    expect_error(capsys, out, gt, f"{gt}:2: not JSON")


def test_missing_files_and_unknown_image_size(tmp_path, capsys):
    out = write_jsonl(tmp_path / "out.jsonl", GOOD_OUT)
    gt = write_jsonl(tmp_path / "gt.jsonl", GOOD_GT)
    expect_error(capsys, tmp_path / "nope.jsonl", gt, "OUT file not found")
    expect_error(capsys, out, tmp_path / "nope.jsonl", "GT file not found")
    expect_error(capsys, out, gt, "image size unknown", image_size=None)


def test_bad_options_exit_2(tmp_path, capsys):
    out = write_jsonl(tmp_path / "out.jsonl", GOOD_OUT)
    gt = write_jsonl(tmp_path / "gt.jsonl", GOOD_GT)
    for args in (["--every", "0"], ["--image-size", "100"]):
        with pytest.raises(SystemExit) as exit_info:
            main(["evaluate", str(out), "--gt", str(gt), *args])
        assert exit_info.value.code == 2
        capsys.readouterr()


# --- bad inputs: counted and reported --------------------------------------------------------

def test_missing_out_frames_count_as_not_claimed(tmp_path, capsys):
    gt = write_jsonl(tmp_path / "gt.jsonl", [gt_line(i, SQUARE, "SAV") for i in range(6)])
    out = write_jsonl(tmp_path / "out.jsonl", [out_line(i, SQUARE) for i in (0, 2, 5)])
    result = run_json(capsys, out, gt)
    assert result["frames"]["gt_without_out"] == 3
    assert "3 GT frame(s) have no OUT line (3 of them scored): counted as not claimed" in \
        result["notes"]
    cell = result["detection"]["strict"]["0.5"]
    assert (cell["TP"], cell["FN"]) == (3, 3)


def test_extra_out_frames_are_not_scored_but_counted(tmp_path, capsys):
    gt = write_jsonl(tmp_path / "gt.jsonl", [gt_line(i, SQUARE, "SAV") for i in range(3)])
    out = write_jsonl(tmp_path / "out.jsonl", [out_line(i, SQUARE) for i in range(5)])
    result = run_json(capsys, out, gt)
    assert result["frames"]["out_without_gt"] == 2 and result["frames"]["scored"] == 3
    assert any(note.startswith("2 OUT frame(s) have no GT line") for note in result["notes"])
    assert result["speed"]["ms"]["n"] == 5  # still counted for speed
    assert result["detection"]["strict"]["0.5"]["TP"] == 3


def test_degenerate_out_polygon_is_a_claim_with_jaccard_zero(tmp_path, capsys):
    gt = write_jsonl(tmp_path / "gt.jsonl", [gt_line(i, SQUARE, "SAV") for i in range(3)])
    out = write_jsonl(tmp_path / "out.jsonl",
                      [out_line(0, SQUARE), out_line(1, [[0, 0], [5, 5]]), out_line(2, SQUARE)])
    result = run_json(capsys, out, gt)
    assert result["frames"]["degenerate_out_polygons"] == 1
    assert "1 OUT polygon(s) with fewer than 3 points: counted as claimed with Jaccard 0" in \
        result["notes"]
    cell = result["detection"]["strict"]["0.3"]
    assert (cell["TP"], cell["FP"], cell["FN"]) == (2, 1, 1)
    assert result["quality"]["claimed_while_visible"]["min"] == 0.0


def test_loaders_return_frames_by_number(tmp_path):
    gt = load_gt(write_jsonl(tmp_path / "gt.jsonl", [gt_line(3, SQUARE, "PO"),
                                                       gt_line(1, None, "TO")]))
    out = load_out(write_jsonl(tmp_path / "out.jsonl", [out_line(1, None)]))
    assert sorted(gt) == [1, 3] and gt[3].present and not gt[1].present
    assert not out[1].claimed
    result = evaluate(out, gt, image_size=(100, 100))
    assert result["visibility"]["TO"]["frames"] == 1
