"""tools/loss_reasons.py: a folder that is not a scene is one line and exit status 2; the spans it
reports of wrongly claimed frames are the runs of consecutive frames."""

import subprocess
import sys
from pathlib import Path

TOOL = Path(__file__).resolve().parents[2] / "tools" / "loss_reasons.py"


def test_a_folder_that_is_no_scene_is_one_line_and_exit_2(tmp_path):
    out = subprocess.run([sys.executable, str(TOOL), str(tmp_path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0 and "not a scene folder" in out.stderr


def test_spans_are_runs_of_consecutive_frames():
    sys.path.insert(0, str(TOOL.parent))
    try:
        import loss_reasons
    finally:
        sys.path.pop(0)
    assert loss_reasons.spans([3, 4, 5, 9, 11, 12]) == [(3, 5), (9, 9), (11, 12)]
    assert loss_reasons.spans([]) == []
