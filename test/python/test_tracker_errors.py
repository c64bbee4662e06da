"""tools/tracker_errors.py: bad input is one line and exit status 2 (a name that is no real-texture
scene, a folder that is no scene, a folder of another scene or seed, a malformed --frames)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "tracker_errors.py"


def run(*args):
    return subprocess.run([sys.executable, str(TOOL), *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def other_scene(folder):
    """A folder that looks like real2 seed 0 as softtrack simulate writes it (only what the tool
    checks before it reads a frame)."""
    (folder / "left").mkdir(parents=True)
    (folder / "left" / "000000.png").write_bytes(b"")
    (folder / "scene.json").write_text(json.dumps({"scenario": "real2", "seed": 0}))
    return folder


@pytest.mark.parametrize("args, says", [
    (("exp1", "--scene-dir", "."), "not a real-texture scene"),
    (("real4", "--scene-dir", "{tmp}/nothing"), "not a scene folder"),
    (("real4", "--scene-dir", "{other}"), "holds real2 seed 0, not real4 seed 0"),
    (("real2", "--scene-dir", "{other}", "--seed", "3"), "not real2 seed 3"),
    (("real2", "--scene-dir", "{other}", "--frames", "9-2"), "--frames takes FIRST-LAST"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, says):
    other = other_scene(tmp_path / "other")
    out = run(*(a.format(tmp=tmp_path, other=other) for a in args))
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0 and says in out.stderr, out.stderr
