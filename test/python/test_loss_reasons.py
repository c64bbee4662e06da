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


def test_says_how_the_ac_was_claimed_again_after_a_blackout(real3_across_blackout, tmp_path):
    """real3's frames 160-200 as a scene folder (its 0.5 s black-out is 178-190): the tool names
    the frame the AC is claimed again and how (the scene's motion finds it on the first frame
    after the black-out, test_scene_deformed), and counts it as right in its summary."""
    import json

    import cv2

    (tmp_path / "left").mkdir()
    with open(tmp_path / "gt.jsonl", "w") as gt:
        for k, (image, truth) in enumerate(real3_across_blackout):
            cv2.imwrite(str(tmp_path / "left" / f"{k:06d}.png"), image)
            if k == 0:
                (tmp_path / "polygon.json").write_text(json.dumps({"polygon": truth.polygon.tolist()}))
            present = truth.visibility in ("SAV", "PO")
            gt.write(json.dumps({"frame": k, "visibility": truth.visibility,
                                 "polygon": truth.polygon.tolist() if present else None,
                                 "instrument_fraction": truth.instrument_fraction}) + "\n")
    out = subprocess.run([sys.executable, str(TOOL), str(tmp_path), "--fps", "25"], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    again = [line.split() for line in lines if "claimed again by the scene, reliability" in line]
    assert again, out.stdout
    assert again[0][-2:] == ["hops", "1"], again  # one re-find from the drawing
    frame, _, _, phase, jaccard = again[0][:5]
    assert 191 - 160 <= int(frame) <= 192 - 160 and phase == "tracking" and float(jaccard) >= 0.8, again
    summary = next(line for line in lines if line.startswith("claimed again (how"))
    assert "by the scene right" in summary and "wrong" not in summary, summary
    # the suite's share, from the same claims: the AC is claimed on every present frame but the
    # first one after the black-out at worst
    low = next(line for line in lines if line.startswith("AC claimed where an instrument covers under half"))
    assert float(low.split(":")[1].split("%")[0]) >= 90.0, low
    assert any(line.startswith("re-initializations (") for line in lines), out.stdout
