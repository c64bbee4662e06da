"""tools/instrument_mask_reach.py: its operating points are read off the probability ranking as
the issue defines them (recall at a precision, precision at a recall, best IoU), and bad input is
one line and exit status 2."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

TOOLS = Path(__file__).resolve().parents[2] / "tools"
sys.path.insert(0, str(TOOLS))

import instrument_mask_reach as reach  # noqa: E402


def test_operating_points_of_a_known_ranking():
    # ten pixels ranked by probability; truth: instrument at ranks 0, 1, 2, 4, 6, 9 (six of them)
    probability = np.linspace(1.0, 0.1, 10)
    truth = np.zeros(10, bool)
    truth[[0, 1, 2, 4, 6, 9]] = True
    o = reach.operating_points(probability, truth)
    # precision >= 0.60 holds down to rank 6 (5 of 7 = 0.714), and at rank 9 (6 of 10 = 0.6): recall 1
    assert o["recall_at_precision"] == pytest.approx(1.0)
    # recall >= 0.90 only with all six, at rank 9: precision 0.6
    assert o["precision_at_recall"] == pytest.approx(0.6)
    # IoU tp / (positives + fp): rank 2 3/6, rank 4 4/7, rank 6 5/8 = 0.625, rank 9 6/10
    assert o["best_iou"] == pytest.approx(0.625)
    assert (o["best_iou_recall"], o["best_iou_precision"]) == pytest.approx((5 / 6, 5 / 7))


def test_a_ranking_that_never_reaches_the_precision_gives_zero_recall_there():
    truth = np.array([False, False, True, False, False])
    o = reach.operating_points(np.linspace(1.0, 0.0, 5), truth)
    assert o["recall_at_precision"] == 0.0
    assert o["precision_at_recall"] == pytest.approx(1 / 3)


@pytest.mark.parametrize("args, env, says", [
    (["--sets", "colour,shape"], {}, "--sets takes some of"),
    ([], {"SOFTTRACK_DATA": "/nonexistent"}, "not a complete copy of the test footage"),
])
def test_bad_input_is_one_line_and_exit_2(args, env, says):
    import os
    out = subprocess.run([sys.executable, str(TOOLS / "instrument_mask_reach.py"), *args],
                         capture_output=True, text=True, timeout=120, env={**os.environ, **env})
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0 and says in out.stderr, out.stderr
