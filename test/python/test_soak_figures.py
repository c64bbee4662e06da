"""The soak's figures of constraint quality (softtrack.drivers.soak.ac_quality, no ROS needed): what
tells a drifting or wrong constraint over an hour from a good one."""

import math

import numpy as np
import pytest

from softtrack.evaluation.records import GtFrame
from softtrack.drivers.soak import ac_quality, resolve_warmup
from softtrack.drivers.soak import main as soak_main

SQUARE = np.array([[100, 100], [300, 100], [300, 300], [100, 300]], np.float32)  # 40 000 px
SIZE = (1280, 720)


def truth(poly, visibility="SAV"):
    return GtFrame(frame=0, polygon=None if poly is None else np.asarray(poly, float), visibility=visibility)


def test_exact_claims_score_one_and_report_their_area():
    q = ac_quality([(SQUARE, truth(SQUARE))] * 5, SIZE)
    assert q["jaccard_mean"] == 1.0
    assert q["ac_area_kpx"] == 40.0
    assert q["valid_while_absent"] == 0


def test_a_grown_constraint_shows_in_area_and_jaccard():
    grown = np.array([[100, 100], [500, 100], [500, 300], [100, 300]], np.float32)  # twice the area
    q = ac_quality([(grown, truth(SQUARE))], SIZE)
    assert q["ac_area_kpx"] == 80.0
    assert abs(q["jaccard_mean"] - 0.5) < 0.01


def test_claims_while_the_target_is_absent_are_counted_not_scored():
    claims = [(SQUARE, truth(SQUARE)), (SQUARE, truth(None, "OFV")), (SQUARE, truth(None, "OFV"))]
    q = ac_quality(claims, SIZE)
    assert q["valid_while_absent"] == 2
    assert q["jaccard_mean"] == 1.0  # only the present frame is scored


def test_truth_clipped_to_the_image_like_the_evaluation():
    half_out = np.array([[1180, 100], [1380, 100], [1380, 300], [1180, 300]], np.float32)
    inside = np.array([[1180, 100], [1280, 100], [1280, 300], [1180, 300]], np.float32)
    assert ac_quality([(inside, truth(half_out))], SIZE)["jaccard_mean"] > 0.99


def test_scores_a_spread_subsample_of_long_stretches():
    shifted = SQUARE + np.float32([100, 0])  # Jaccard 1/3 against the truth
    claims = [(SQUARE, truth(SQUARE))] * 500 + [(shifted, truth(SQUARE))] * 500
    q = ac_quality(claims, SIZE, at_most=10)
    assert abs(q["jaccard_mean"] - (1 + 1 / 3) / 2) < 0.01  # both halves sampled


def test_no_claims_and_no_truth():
    q = ac_quality([], SIZE)
    assert math.isnan(q["jaccard_mean"]) and math.isnan(q["ac_area_kpx"])
    q = ac_quality([(SQUARE, None)], SIZE)  # a scene without gt.jsonl: the area only
    assert q["ac_area_kpx"] == 40.0 and math.isnan(q["jaccard_mean"])


def healthy_summary(jaccard_first=0.9, jaccard_last=0.9):
    """The figures of a soak that met every criterion (as softtrack.drivers.soak.Soak.summary gives them)."""
    def window(j):
        return {"video_min": [5.0, 15.0], "frames": 15000, "answered": 10000, "valid": 7000,
                "latency_p50_ms": 30.0, "latency_p99_ms": 130.0, "latency_max_ms": 250.0,
                "ac_area_kpx": 35.0, "jaccard_mean": j, "valid_while_absent": 0}

    lost = {"tracker (processed, no constraint)": 0}
    return {"memory": {"/softtrack": {"after_warmup_mb": 300.0, "end_mb": 301.0, "growth_pct": 0.3}},
            "dead_nodes": [], "errors_unexpected": [], "first_window": window(jaccard_first),
            "last_window": window(jaccard_last),
            "accounting": {"unaccounted": 0, "published": 90000, "dense_books_difference": 0,
                           "lost_by_stage": lost, "tracker_bad": 0, "tracker_received": 60000, "answered": 60000},
            "answers_out_of_order": 0, "last_frame_answered": True, "watchdog_lost_in_pauses": 20,
            "faults": {"pause": 20}}


def test_judge_fails_a_run_whose_valid_constraints_are_wrong():
    from softtrack.drivers.soak import judge, parser

    args = parser().parse_args([])
    assert judge(healthy_summary(), args) == []
    # the hour of 13 Dec 2026 12:29 UTC: valid constraints three times too large from minute 2
    fails = judge(healthy_summary(0.274, 0.226), args)
    assert len(fails) == 2 and all("mean Jaccard" in f for f in fails)
    assert judge(healthy_summary(0.274, 0.226), parser().parse_args(["--min-jaccard", "0"])) == []
    assert judge(healthy_summary(float("nan"), float("nan")), args) == []  # a scene without truth


def test_judge_fails_a_last_window_with_too_few_valid_constraints_not_a_small_count_by_chance():
    from softtrack.drivers.soak import binomial_cdf, judge, parser

    args = parser().parse_args(["--min-valid-ratio", "0.3"])

    def with_valid(first, last):
        s = healthy_summary()
        s["first_window"] = {**s["first_window"], "answered": first[1], "valid": first[0]}
        s["last_window"] = {**s["last_window"], "answered": last[1], "valid": last[0]}
        return judge(s, args)

    assert abs(binomial_cdf(2, 10, 0.5) - 56 / 1024) < 1e-12
    assert binomial_cdf(10, 10, 0.3) == pytest.approx(1.0)
    # overload.test on a slow host (22 Dec 2026): 12 of 59 valid, then 1 of 56 by chance
    assert with_valid((12, 59), (1, 56)) == []
    # the AC never held in the last window, or held far less than 0.3x as often: a failure
    for first, last in (((12, 59), (0, 56)), ((0, 59), (0, 56)), ((50, 60), (2, 60)),
                        ((7000, 10000), (1500, 10000))):
        fails = with_valid(first, last)
        assert len(fails) == 1 and "valid constraints in the last window" in fails[0], (first, last)
    assert with_valid((7000, 10000), (2300, 10000)) == []


def test_an_unwritable_output_is_refused_before_the_run(tmp_path):
    """--json / --answers are checked before anything starts: one line and exit 2, not a
    traceback after half an hour with the run's figures lost."""
    import subprocess
    import sys

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for option in ("--answers", "--json"):
        r = subprocess.run([sys.executable, "-m", "softtrack.drivers.soak", option, str(blocker / "out.jsonl")],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().startswith("softtrack soak: cannot write") and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_a_right_offset_beyond_one_period_is_refused_before_the_run():
    """At 125 Hz a period is 8 ms: a right camera stamped 9 ms late would be paired with the next
    left image, so the run is refused in one line before anything starts."""
    import subprocess
    import sys

    for extra in (["--rate", "125", "--right-offset-ms", "9"], ["--rate", "0"], ["--right-offset-ms", "-1"]):
        r = subprocess.run([sys.executable, "-m", "softtrack.drivers.soak", *extra],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().startswith("softtrack soak: --rate must be") and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_constraints_lost_on_the_way_to_the_driver_close_the_trackers_books():
    """CI, 13 Dec 2026, 125 Hz: the tracker node processed 3377 frames and 3370 constraints came
    back, none bad: 7 were lost between its publisher and the busy driver. Counted as header.seq
    gaps they close the books; uncounted, the run fails."""
    from softtrack.drivers.soak import judge, parser, tracker_books_difference

    args = parser().parse_args(["--max-unaccounted", "2", "--max-unaccounted-pct", "0"])
    s = healthy_summary()
    acc = s["accounting"]
    acc.update(tracker_received=3377, answered=3370, constraints_lost_in_transport=7)
    acc["lost_by_stage"]["tracker (processed, no constraint)"] = 7
    assert tracker_books_difference(acc) == 0 and judge(s, args) == []
    acc["constraints_lost_in_transport"] = 0
    assert tracker_books_difference(acc) == 7
    assert any("the tracker node processed 3377 frames, answered 3370" in f for f in judge(s, args))


def test_lost_answers_of_dropped_frames_are_not_counted_as_processed_frames_lost():
    """overload.test, 17 Dec 2026: the tracker processed and answered 2600 frames, its mailbox
    dropped 7209 and 7205 "dropped" answers came; the 4 seq gaps were those 4 answers, not
    processed frames' constraints (the books were off by -4 and the test failed)."""
    from softtrack.drivers.soak import processed_constraints_lost, tracker_books_difference

    acc = healthy_summary()["accounting"]
    acc.update(tracker_received=2600, answered=2600, constraints_lost_in_transport=4, tracker_dropped=7209,
               tracker_dropped_answered=7205, tracker_bad=0)
    acc["lost_by_stage"]["tracker (processed, no constraint)"] = 0
    assert processed_constraints_lost(acc) == 0 and tracker_books_difference(acc) == 0
    acc.update(answered=2597, constraints_lost_in_transport=7)  # and 3 of processed frames
    acc["lost_by_stage"]["tracker (processed, no constraint)"] = 3
    assert processed_constraints_lost(acc) == 3 and tracker_books_difference(acc) == 0


def test_the_warm_up_shrinks_with_a_short_run_and_leaves_the_windows_frames():
    assert resolve_warmup(60.0) == 5.0
    assert resolve_warmup(10.0) == 5.0
    assert resolve_warmup(5.0) == 2.5  # `make soak SOAK_ARGS="--video-minutes 5"`: half of it
    assert resolve_warmup(10.0, 4.0) == 4.0  # as asked
    for video, warm in ((5.0, 5.0), (5.0, 7.0), (5.0, -1.0), (0.0, None)):
        with pytest.raises(ValueError):
            resolve_warmup(video, warm)


def test_a_run_no_longer_than_its_warm_up_is_refused_at_once(capsys):
    assert soak_main(["--video-minutes", "5", "--warmup-minutes", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("softtrack soak: --warmup-minutes 5 leaves nothing"), err
