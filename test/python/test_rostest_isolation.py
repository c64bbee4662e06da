"""Every rostest that starts a tracker node gives it a state directory of its own.

The tracker node persists the surgeon's AC in ``~state_dir`` (default ``~/.ros/softtrack``) and
re-reads it after a restart or a camera size change.  A test left on the default shares that file
with the user's own tracker and with every other test: in a fresh-clone run where rostests ran side
by side, tracker_node.test's size change could re-find the definition dvrk_replay.test (another
scene) had written there meanwhile.
"""

import pathlib
import xml.etree.ElementTree as ET

import pytest

ROSTEST = pathlib.Path(__file__).resolve().parents[1] / "rostest"
LAUNCH = pathlib.Path(__file__).resolve().parents[2] / "launch"


def tracker_state_dirs(test_file: pathlib.Path):
    """(how the tracker is started, the state_dir it is given or None) for each tracker node the
    file starts: a tracker_node of its own, or dvrk.launch (which starts one)."""
    root = ET.parse(test_file).getroot()
    args = {a.get("name"): a.get("default") for a in root.findall("arg")}  # the file's own
    resolve = lambda value: args.get("state_dir") if value == "$(arg state_dir)" else value
    found = []
    for node in root.iter("node"):
        if node.get("pkg") == "softtrack" and node.get("type") == "tracker_node":
            params = {p.get("name"): p.get("value") for p in node.iter("param")}
            found.append(("tracker_node", resolve(params.get("state_dir"))))
    for include in root.iter("include"):
        if include.get("file", "").endswith("/launch/dvrk.launch"):
            passed = {a.get("name"): a.get("value") for a in include.iter("arg")}
            found.append(("dvrk.launch", resolve(passed.get("state_dir"))))
    return found


def test_dvrk_launch_still_starts_the_tracker_with_the_state_dir_arg():
    # the check below relies on dvrk.launch handing its state_dir arg to the tracker node
    root = ET.parse(LAUNCH / "dvrk.launch").getroot()
    trackers = [n for n in root.iter("node") if n.get("type") == "tracker_node"]
    assert trackers
    assert all({p.get("name"): p.get("value") for p in n.iter("param")}.get("state_dir")
               == "$(arg state_dir)" for n in trackers)


@pytest.mark.parametrize("test_file", sorted(ROSTEST.glob("*.test")), ids=lambda p: p.name)
def test_each_tracker_under_test_has_its_own_state_dir(test_file):
    for how, state_dir in tracker_state_dirs(test_file):
        assert state_dir and state_dir.startswith("/tmp/"), (
            f"{test_file.name}: the tracker started by {how} uses state_dir {state_dir!r}; give it "
            "/tmp/$(anon ...) so that it never reads or overwrites another's persisted AC")
        assert "$(anon " in state_dir or state_dir.count("/") >= 3, state_dir


def test_the_check_sees_a_tracker_left_on_the_default(tmp_path):
    bad = tmp_path / "bad.test"
    bad.write_text('<launch><include file="$(find softtrack)/launch/dvrk.launch">'
                   '<arg name="rviz" value="false"/></include>'
                   '<node pkg="softtrack" type="tracker_node" name="t"/></launch>')
    assert tracker_state_dirs(bad) == [("tracker_node", None), ("dvrk.launch", None)]
