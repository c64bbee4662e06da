"""docs/parameters.md is generated from config.py and must never disagree with it."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TOOL = REPO / "tools" / "gen_parameter_table.py"


def test_the_committed_parameter_table_matches_config():
    run = subprocess.run([sys.executable, str(TOOL), "--check"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_every_tracker_parameter_is_a_row_with_its_default_and_thesis_value():
    from softtrack.config import THESIS_OVERRIDES, TrackerConfig
    import dataclasses

    table = (REPO / "docs" / "parameters.md").read_text().split("## Tracker parameters", 1)[1]
    for f in dataclasses.fields(TrackerConfig):
        row = next((line for line in table.splitlines() if line.startswith(f"| `{f.name}` |")), None)
        assert row is not None, f"{f.name} has no row"
        cells = [c.strip() for c in row.strip("|").split(" | ")]
        assert cells[2] == "`" + (repr(f.default) if isinstance(f.default, str) else str(f.default)) + "`"
        if f.name in THESIS_OVERRIDES:
            assert cells[3] == "`" + (repr(THESIS_OVERRIDES[f.name]) if isinstance(THESIS_OVERRIDES[f.name], str)
                                      else str(THESIS_OVERRIDES[f.name])) + "`"


def test_check_fails_when_the_table_is_stale(tmp_path):
    # The check must be able to fail: a copy of the tool pointed at a stale page says so, exit 1.
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen_parameter_table", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    stale = tmp_path / "parameters.md"
    stale.write_text(module.render().replace("| `0.5` |", "| `0.25` |", 1))
    module.OUTPUT = stale
    assert module.main(["--check"]) == 1
    module.main([])
    assert module.main(["--check"]) == 0


def test_every_launch_argument_is_documented():
    # roslaunch --ros-args prints each argument's doc; one without it says "undocumented"
    import xml.etree.ElementTree as ET

    args = ET.parse(str(REPO / "launch" / "dvrk.launch")).getroot().findall("arg")
    assert args
    assert [a.get("name") for a in args if not (a.get("doc") or "").strip()] == []
