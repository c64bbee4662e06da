"""softtrack suite: the summary figures, the averages and the target verdicts."""

import json

import pytest

from softtrack.evaluation import suite


def row(jv, f05, f08, hidden, claimed, events, ms=20.0):
    return {"mean_jaccard_visible": jv, "mean_jaccard_claimed": jv, "f1_05_strict": f05,
            "f1_05_thesis": f05, "f1_08_strict": f08, "f1_08_thesis": f08,
            "hidden_frames": hidden, "hidden_claimed": claimed,
            "hidden_claimed_pct": 100.0 * claimed / hidden if hidden else None,
            "recovery_events": events, "recovery_mean_frames": None, "ms_median": ms,
            "ms_p99": 2 * ms, "frames": 100}


def event(frames=None, window=None):
    return {"visible_again": 10, "recovered_at": None if frames is None else 10 + frames,
            "frames": frames, "window": window}


def test_recovery_verdict_counts_only_events_the_tracker_had_time_for():
    verdict = suite.recovery_verdict([event(2), event(4), event(None, 3), event(None, 40)], 5)
    assert verdict == {"events": 4, "judged": 3, "recovered": 2, "not_recovered": 1, "late": 0,
                       "mean_frames": 3.0, "max_frames": 4}


def test_aggregate_averages_scenarios_and_pools_hidden_frames():
    rows = {"exp1": {"realtime": row(0.9, 1.0, 0.8, 100, 1, [event(1)])},
            "exp2": {"realtime": row(0.7, 0.8, 0.6, 0, 0, [event(3)])},
            "exp3": {"realtime": None}}  # a failed run is left out
    average = suite.aggregate(rows, "realtime", ["exp1", "exp2", "exp3"])
    assert average["runs"] == 2
    assert average["mean_jaccard_visible"] == pytest.approx(0.8)
    assert average["f1_05_strict"] == pytest.approx(0.9)
    assert average["hidden_claimed_pct"] == pytest.approx(1.0)  # 1 of 100, pooled
    assert average["recovery_mean_frames"] == 2 and average["recovery_max_frames"] == 3


def test_targets_pass_and_fail_honestly():
    good = suite.aggregate({"e": {"m": row(0.85, 0.95, 0.8, 200, 2, [event(5)])}}, "m", ["e"])
    assert [c["passed"] for c in suite.check_targets(good)] == [True] * 5
    bad = suite.aggregate({"e": {"m": row(0.79, 0.89, 0.74, 100, 3, [event(6)])}}, "m", ["e"])
    assert [c["passed"] for c in suite.check_targets(bad)] == [False] * 5
    lost = suite.aggregate({"e": {"m": row(0.9, 1, 1, 10, 0, [event(1), event(None, 50)])}},
                           "m", ["e"])
    recovery = suite.check_targets(lost)[-1]
    assert recovery["passed"] is False and "1 event(s) not recovered" in recovery["value"]
    unmeasured = suite.check_targets({"runs": 0})
    assert all(c["passed"] is None for c in unmeasured)


def test_summary_table_has_every_run_and_the_average():
    rows = {"exp1": {"realtime": row(0.9, 1.0, 0.8, 100, 1, [event(1)]), "lk": None}}
    text = suite.summary_table(rows, ["exp1"], ["realtime", "lk"], markdown=True)
    assert "| exp1 | realtime | 0.900 |" in text
    assert "| exp1 | lk | failed |" in text
    assert "| average | realtime | 0.900 |" in text


def test_unknown_method_is_a_one_line_error(tmp_path, capsys):
    from softtrack.cli import main

    assert main(["suite", "--out", str(tmp_path), "--methods", "realtime,magic"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "magic" in err


def test_step_time_table_totals_per_method():
    text = suite.step_time_table({"exp1/simulate": 2.0, "exp1/lk": 1.5, "exp2/simulate": 3.0,
                                  "exp2/lk": 2.5}, ["exp1", "exp2"], ["lk"], markdown=True)
    assert "| total | 5.0 | 4.0 |" in text


def test_full_length_estimate_scales_with_the_simulator_defaults():
    lengths = suite.default_frames()
    if "exp1" not in lengths:
        pytest.skip("the simulator is not installed")
    text = suite.full_length_estimate({"exp1/simulate": 40.0, "exp1/lk": 20.0}, 40, ["exp1"])
    assert f"{60.0 * lengths['exp1'] / 40 / 60:.0f} min" in text and "exp1" in text


def test_suite_runs_simulate_track_baselines_and_evaluate(tmp_path, capsys):
    """End to end on 4 frames of exp1: every step really runs, every run is scored."""
    from softtrack.cli import main

    if "exp1" not in suite.default_frames():
        pytest.skip("the simulator is not installed")
    markdown = tmp_path / "results.md"
    status = main(["suite", "--out", str(tmp_path / "out"), "--frames", "4", "--scenarios",
                   "exp1", "--methods", "realtime,lk,csrt", "--markdown", str(markdown)])
    printed = capsys.readouterr().out
    assert status == 0, printed
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["failures"] == []
    for method in ("realtime", "lk", "csrt"):
        run = summary["rows"]["exp1"][method]
        assert run["frames"] == 4
        assert (tmp_path / "out" / "exp1" / method / "report" / "report.md").exists()
    assert [c["key"] for c in summary["targets"]] == [t[0] for t in suite.TARGETS]
    text = markdown.read_text()
    assert "| exp1 | csrt |" in text and "## Targets" in text and "Python" in text
    assert "estimated wall time at the default lengths" in text
    assert "PASS" in printed or "FAIL" in printed
    # a rerun rewrites the suite's part and keeps what was written by hand after the marker
    markdown.write_text(text + "\n## Faults and soak\nhand-written figures\n")
    suite.write_markdown(markdown, summary)
    rerun = markdown.read_text()
    assert rerun.count(suite.SUITE_END_MARKER) == 1 and rerun.count("## Targets") == 1
    assert rerun.endswith("## Faults and soak\nhand-written figures\n")



def test_summary_counts_the_frames_claimed_wrongly():
    """An AC claimed below J 0.7, or claimed while the target is absent, is counted in
    ``wrong_claims_07``; a right one, an unclaimed frame and a frame right at 0.8 are not."""
    import numpy as np

    from softtrack.evaluation.evaluate import evaluate
    from softtrack.evaluation.records import GtFrame, OutFrame

    square = np.array([[0, 0], [100, 0], [100, 100], [0, 100]], float)
    half = np.array([[0, 0], [50, 0], [50, 100], [0, 100]], float)  # J 0.5 against the square
    gt = {i: GtFrame(i, square, "SAV") for i in range(4)}
    gt[4] = GtFrame(4, None, "OFV")
    claims = {0: square, 1: half, 2: None, 3: square, 4: square}
    out = {i: OutFrame(i, "tracking", p, None, None, 10, 5.0) for i, p in claims.items()}
    summary = suite.summarize(evaluate(out, gt))
    assert summary["wrong_claims_07"] == 2


def test_suite_on_a_real_texture_scene_reports_its_wrong_claims(tmp_path, capsys):
    """The README's real-scene command in short form (30 frames of real2, the fewest a real scene
    has): the real-texture table, with the frames claimed wrongly, and the summary's count."""
    from softtrack.cli import main
    from softtrack.synthetic import data_dir

    if not (data_dir() / "surgt_stereo").is_dir():
        pytest.skip("../shared/data is not here")
    markdown = tmp_path / "results.md"
    status = main(["suite", "--out", str(tmp_path / "out"), "--frames", "30", "--scenarios", "real2",
                   "--methods", "realtime", "--markdown", str(markdown)])
    printed = capsys.readouterr().out
    assert status == 0, printed
    run = json.loads((tmp_path / "out" / "summary.json").read_text())["rows"]["real2"]["realtime"]
    assert run["frames"] == 30 and isinstance(run["wrong_claims_07"], int) and 0 <= run["wrong_claims_07"] <= 30
    text = markdown.read_text()
    header = next(line for line in text.splitlines() if "best-homography bound" in line and line.startswith("|"))
    row = next(line for line in text.splitlines() if line.startswith("| real2 | tuning | realtime |"))
    columns = [c.strip() for c in header.strip("|").split("|")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[columns.index("claimed wrongly (J < 0.7 or absent), frames")] == str(run["wrong_claims_07"])
