"""Every command README.md gives a user is run by a test in a short form, or exempt with a reason.

README.md's commands are the lines of its ```sh blocks, the `command` column of its figures table,
the `make ...` commands named in its prose, and its ```python block. COVERED names, for each, the
tests that run it (pytest node ids, rostest files registered in CMakeLists.txt, or a line of
.ci/run or the Makefile); EXEMPT says why a command cannot run in CI. A command added to the README
without either fails test_every_readme_command_is_covered_or_exempt, and a test renamed away fails
test_every_named_test_exists: the README's commands cannot rot unseen.

The short forms below run the command as a user types it (same program, same arguments; only the
input is short): real footage cut to a few frames, a short simulator scene for `make demo`.
"""

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from softtrack.footage import data_dir
from softtrack.geometry import polygon_jaccard
# `make footage` against a local mirror: test_footage.py's real HTTP server, subset of the footage
# and layout (fixtures), and its checks of a fetched copy
from test_footage import assert_good_copy, files_under, layout, server, subset  # noqa: F401


@pytest.fixture(autouse=True)
def as_typed_at_a_shell(monkeypatch):
    """The commands run as a user types them at a shell, not as a sub-make of `make test`: a make
    started with the outer make's MAKELEVEL/MAKEFLAGS prints "make[1]: Entering directory" lines
    (and takes its flags)."""
    for name in ("MAKELEVEL", "MAKEFLAGS", "MFLAGS", "MAKEOVERRIDES"):
        monkeypatch.delenv(name, raising=False)

REPO = Path(__file__).resolve().parents[2]
HERE = "test/python/test_readme_commands.py"
PYTHON_BLOCK = "```python block"

#: README command -> the tests that run it (each must exist)
COVERED = {
    "make setup": [".ci/run: make setup"],
    "make test": [".ci/run: make test"],
    ".venv/bin/softtrack track clip.mp4 --polygon ac.json --output ac.jsonl --overlay overlay.mp4": [
        f"{HERE}::test_track_a_video_as_typed",
        "test/python/test_track_cli.py::test_track_writes_one_line_per_frame_and_an_overlay"],
    ".venv/bin/softtrack track frames/ --polygon ac.json --output ac.jsonl --mode thesis": [
        f"{HERE}::test_track_a_folder_of_frames_in_thesis_mode_as_typed"],
    PYTHON_BLOCK: [f"{HERE}::test_python_snippet_as_written"],
    # the Makefile's ROSENV, in which test-ros runs every rostest
    "source build/catkin_ws/devel/setup.bash": ["Makefile: source $(WS)/devel/setup.bash",
                                                "test/rostest/bag_command.test"],
    "roslaunch softtrack dvrk.launch bag:=surgery.bag initial_polygon:=ac.json": [
        "test/rostest/bag_command.test"],
    # the tool on a virtual display, clicked by xdotool (its image topic remapped to the test's)
    "rosrun softtrack define_constraint image:=/jhu_daVinci/left/image_rect_color": [
        "test/rostest/define_constraint.test"],
    "make demo": [f"{HERE}::test_make_demo_on_a_short_scene"],
    "make bench-pipeline": [f"{HERE}::test_make_bench_pipeline_on_a_short_scene"],
    ".venv/bin/softtrack bench": ["test/python/test_track_cli.py::test_bench_prints_median_and_p99"],
    "make bench-distance": [f"{HERE}::test_make_bench_distance_prints_median_and_p99"],
    ".venv/bin/python tools/bench_instrument_mask.py": [
        f"{HERE}::test_bench_instrument_mask_prints_held_out_recall_precision_and_ms"],
    ".venv/bin/softtrack suite --scenarios real1,real2,real3,real4 --methods realtime": [
        "test/python/test_eval_suite.py::test_suite_on_a_real_texture_scene_reports_its_wrong_claims"],
    "SOFTTRACK_DATA_MIRROR=URL make footage": [f"{HERE}::test_make_footage_from_a_mirror"],
}

#: README command -> why no test runs it in CI, and what it needs
EXEMPT = {
    "roslaunch softtrack dvrk.launch initial_polygon:=ac.json":
        "live dVRK cameras: needs the dVRK stereo endoscope publishing /jhu_daVinci/{left,right}/"
        "{image_raw,camera_info}; the same launch file is run on a bag by bag_command.test",
    "make suite":
        "long: 5 scenes x 4 methods, and it rewrites docs/results.md; its steps run on a short scene in "
        "test_eval_suite.py::test_suite_runs_simulate_track_baselines_and_evaluate",
    "make soak":
        "long: an hour of video in 30 min of wall time; its CI version is test/rostest/soak_short.test "
        "(5 min of video with the same faults)",
}


# --- the README's commands -------------------------------------------------------------------

def _without_comment(line: str) -> str:
    return re.split(r"(?:^|\s)#", line, maxsplit=1)[0].strip()


def readme_commands(text: str) -> list:
    """The commands README.md gives a user, in order, without duplicates: ```sh lines (without
    their comments), the ```python block (as PYTHON_BLOCK), the figures table's `command` column and
    the `make ...` commands named in the prose."""
    found = []
    for lang, body in re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.M | re.S):
        if lang == "sh":
            found += [c for c in map(_without_comment, body.splitlines()) if c]
        elif lang == "python":
            found.append(PYTHON_BLOCK)
    command_column = None
    for line in text.splitlines():
        if not line.startswith("|"):
            command_column = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if command_column is None and "command" in cells:
            command_column = cells.index("command")
        elif command_column is not None and len(cells) > command_column:
            found += re.findall(r"`([^`]+)`", cells[command_column])
    prose = re.sub(r"^```.*?^```", "", text, flags=re.M | re.S)
    found += re.findall(r"`((?:[A-Z_]+=\S+ )*make [\w-]+)`", prose)
    return list(dict.fromkeys(found))


def uncovered(commands) -> list:
    """The commands neither COVERED nor EXEMPT."""
    return [c for c in commands if c not in COVERED and c not in EXEMPT]


def readme_text() -> str:
    return (REPO / "README.md").read_text()


def test_every_readme_command_is_covered_or_exempt():
    commands = readme_commands(readme_text())
    assert len(commands) >= 10, commands  # the parser still finds them
    assert uncovered(commands) == [], "README commands without a test (add one to COVERED) or a reason (EXEMPT)"
    stale = [c for c in list(COVERED) + list(EXEMPT) if c not in commands]
    assert stale == [], "COVERED/EXEMPT name commands the README no longer has"
    assert not set(COVERED) & set(EXEMPT)


def test_a_command_added_to_the_readme_without_a_test_is_reported():
    text = readme_text()
    assert uncovered(readme_commands(text + "\n```sh\nmake demo-fast  # new\n```\n")) == ["make demo-fast"]
    lines = text.splitlines(keepends=True)
    header = next(i for i, l in enumerate(lines) if l.startswith("|") and "| command |" in l)
    with_row = "".join(lines[:header + 2] + ["| a new figure | 1 ms | `make bench-new` |\n"] + lines[header + 2:])
    assert uncovered(readme_commands(with_row)) == ["make bench-new"]
    assert uncovered(readme_commands(text + "\nThen `SOME_VAR=1 make lint`.\n")) == ["SOME_VAR=1 make lint"]


def collected_pytest_ids(files) -> set:
    r = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *files],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return {l.strip() for l in r.stdout.splitlines() if "::" in l}


def missing_tests(references) -> list:
    """The references that name no existing test: a pytest node id that does not collect, a rostest
    not registered in CMakeLists.txt, a line that .ci/run or the Makefile does not have."""
    cmake = (REPO / "CMakeLists.txt").read_text()
    node_ids = [r for r in references if "::" in r]
    collected = collected_pytest_ids(sorted({n.split("::")[0] for n in node_ids})) if node_ids else set()
    missing = []
    for ref in references:
        if "::" in ref:
            ok = any(c == ref or c.startswith(ref + "[") for c in collected)
        elif ref.endswith(".test"):
            ok = (REPO / ref).is_file() and re.search(rf"add_rostest\({re.escape(ref)}\b", cmake) is not None
        else:
            path, text = ref.split(": ", 1)  # a line of that file, not a comment, has the text
            ok = any(text in l and not l.lstrip().startswith("#") for l in (REPO / path).read_text().splitlines())
        if not ok:
            missing.append(ref)
    return missing


def test_every_named_test_exists():
    references = sorted({r for refs in COVERED.values() for r in refs})
    assert missing_tests(references) == []
    assert missing_tests([f"{HERE}::test_not_there", "test/rostest/not_there.test", ".ci/run: make nothing"]) \
        == [f"{HERE}::test_not_there", "test/rostest/not_there.test", ".ci/run: make nothing"]


# --- short forms -----------------------------------------------------------------------------

CLIP_FRAMES = 15
#: liver, right of the instruments, on the first frame of cholec_clip/video3.mp4 (854x480)
CLIP_POLYGON = [[560, 140], [700, 150], [690, 260], [570, 250]]
#: peritoneum in the middle of davinci_stereo/clip/left (640x512)
DAVINCI_POLYGON = [[240, 190], [400, 190], [400, 320], [240, 320]]


def readme_argv(prefix: str) -> list:
    """The README command that starts with ``prefix``, split as a shell would; a program given by
    a path relative to the repository (`.venv/bin/softtrack`) made absolute, since the tests run it
    in a folder of their own beside the short input."""
    matches = [c for c in readme_commands(readme_text()) if c.startswith(prefix)]
    assert len(matches) == 1, (prefix, matches)
    argv = shlex.split(matches[0])
    if "/" in argv[0]:
        argv[0] = str(REPO / argv[0])
    return argv


def read_jsonl(path: Path) -> list:
    return [json.loads(l) for l in path.read_text().splitlines()]


def assert_one_line_per_frame(lines, n):
    assert [l["frame"] for l in lines] == list(range(n))
    assert lines[0]["phase"] == "init" and lines[0]["polygon"]
    assert all(l["phase"] in ("init", "tracking", "reinit") for l in lines)
    assert {"frame", "phase", "polygon", "reliability", "tracker_reliability", "trackers", "ms", "refind_hops",
            "occluded_fraction"} <= set(lines[0])


def test_track_a_video_as_typed(tmp_path):
    """`.venv/bin/softtrack track clip.mp4 ...` on the first frames of the real Cholec80 clip."""
    cap = cv2.VideoCapture(str(data_dir() / "cholec_clip" / "video3.mp4"))
    writer = cv2.VideoWriter(str(tmp_path / "clip.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25, (854, 480))
    for _ in range(CLIP_FRAMES):
        ok, frame = cap.read()
        assert ok
        writer.write(frame)
    writer.release()
    (tmp_path / "ac.json").write_text(json.dumps({"polygon": CLIP_POLYGON}))
    r = subprocess.run(readme_argv(".venv/bin/softtrack track clip.mp4 "), cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = read_jsonl(tmp_path / "ac.jsonl")
    assert_one_line_per_frame(lines, CLIP_FRAMES)
    assert np.allclose(lines[0]["polygon"], CLIP_POLYGON, atol=1.0)  # placed where it was drawn
    overlay = cv2.VideoCapture(str(tmp_path / "overlay.mp4"))
    ok, first = overlay.read()
    assert ok and first.shape == (480, 854, 3)
    assert int(overlay.get(cv2.CAP_PROP_FRAME_COUNT)) == CLIP_FRAMES


def davinci_frames(n):
    folder = data_dir() / "davinci_stereo" / "clip" / "left"
    return sorted(folder.glob("*.jpg"))[:n]


def test_track_a_folder_of_frames_in_thesis_mode_as_typed(tmp_path):
    """`.venv/bin/softtrack track frames/ ... --mode thesis` on 10 real da Vinci frames."""
    (tmp_path / "frames").mkdir()
    for path in davinci_frames(10):
        os.symlink(path, tmp_path / "frames" / path.name)
    (tmp_path / "ac.json").write_text(json.dumps({"polygon": DAVINCI_POLYGON}))
    r = subprocess.run(readme_argv(".venv/bin/softtrack track frames/ "), cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = read_jsonl(tmp_path / "ac.jsonl")
    assert_one_line_per_frame(lines, 10)
    # breathing motion of a few pixels in 10 frames: the thesis pipeline keeps the AC throughout
    assert all(l["polygon"] for l in lines)


def python_block(text: str) -> str:
    blocks = re.findall(r"^```python\n(.*?)^```", text, flags=re.M | re.S)
    assert len(blocks) == 1
    return blocks[0]


def test_python_snippet_as_written():
    """The README's Python block, executed as it is written, on two real da Vinci frames."""
    first, second = davinci_frames(2)
    names = {"first_frame_bgr": cv2.imread(str(first)), "polygon": np.array(DAVINCI_POLYGON, float),
             "next_frame_bgr": cv2.imread(str(second))}
    exec(compile(python_block(readme_text()), "README.md", "exec"), names)
    result = names["result"]
    assert result.phase == "tracking" and result.polygon is not None and result.polygon.shape[1] == 2
    assert polygon_jaccard(result.polygon, np.array(DAVINCI_POLYGON, float)) > 0.9  # a frame of breathing


def test_bench_instrument_mask_prints_held_out_recall_precision_and_ms():
    """As typed (the whole benchmark: 32 frames, a few seconds): the held-out rows of softtrack's
    mask, both views, and its time a frame at the 1280x720 input's processing size."""
    r = subprocess.run(readme_argv(".venv/bin/python tools/bench_instrument_mask.py"), cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    row = re.search(r"^softtrack\s+held-out\s+both\s+([0-9.]+)\s+([0-9.]+)\s+([0-9.]+)$", r.stdout, re.M)
    assert row, r.stdout
    recall, precision, iou = map(float, row.groups())
    assert 0 < iou <= min(recall, precision) <= 1
    assert re.search(r"mask time at 640x360 \(1280x720 input\): median [0-9.]+ ms, p99 [0-9.]+ ms", r.stdout), r.stdout


def test_make_bench_distance_prints_median_and_p99():
    r = subprocess.run(readme_argv("make bench-distance"), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "machine:" in r.stdout
    assert re.search(r"per-tip update .*median [\d.]+ ms, p99 [\d.]+ ms", r.stdout), r.stdout


def test_make_footage_from_a_mirror(layout, subset, server):
    """`SOFTTRACK_DATA_MIRROR=URL make footage`, with FOOTAGE_ARGS pointing it at the subset's
    registry, an absent shared copy and an empty cache."""
    entries = subset[0]
    registry, shared, cache = layout
    env = {k: v for k, v in os.environ.items() if k != "SOFTTRACK_DATA"}
    variable, *make = readme_argv("SOFTTRACK_DATA_MIRROR=URL make footage")
    name, _ = variable.split("=")
    env[name] = server.url
    r = subprocess.run(make + [f"FOOTAGE_ARGS=--registry {registry} --shared {shared} --cache {cache}"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1] == f"footage: fetched {len(entries)} files; complete copy in {cache}"
    assert_good_copy(cache, entries)
    assert files_under(cache) == sorted(e["path"] for e in entries)
    assert server.requests  # from the mirror the variable names


WS_SETUP = REPO / "build" / "catkin_ws" / "devel" / "setup.bash"
needs_workspace = pytest.mark.skipif(not WS_SETUP.exists(),
                                     reason="the catkin workspace is not built (`make setup` builds it)")
DEMO_FRAMES = 40


@pytest.fixture(scope="module")
def short_scene(tmp_path_factory):
    """A folder for the short exp5 scene: simulated by the first make target that needs it."""
    return tmp_path_factory.mktemp("short") / "exp5"


@needs_workspace
def test_make_demo_on_a_short_scene(tmp_path, short_scene):
    """`make demo` on a 40-frame exp5 scene (DEMO_ARGS): rviz on its own Xvfb, the scored
    constraint topic, the overlay video and a non-blank screenshot."""
    scene, out = short_scene, tmp_path / "demo"
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}  # rviz on the demo's own Xvfb
    r = subprocess.run(readme_argv("make demo") + [f"DEMO_ARGS=--scene {scene} --frames {DEMO_FRAMES} --out {out}"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    lines, truth = read_jsonl(out / "constraint.jsonl"), read_jsonl(scene / "gt.jsonl")
    assert [l["frame"] for l in lines] == list(range(DEMO_FRAMES))
    # exp5's instrument and its occlusions come within these 40 frames: the AC is claimed in about
    # half of them (21 on 17 Dec), and where it is claimed it must be where the truth is
    claimed = [(l["polygon"], t["polygon"]) for l, t in zip(lines, truth) if l["polygon"] is not None]
    assert lines[0]["polygon"] is not None and len(claimed) >= 10, [l["phase"] for l in lines]
    jaccard = [polygon_jaccard(np.array(p), np.array(q)) for p, q in claimed if q]
    assert min(jaccard) > 0.8, jaccard
    assert (out / "constraint.bag").stat().st_size > 0
    assert any((out / "report").iterdir())
    # as published: one overlay frame per frame tracked. Frames the node's mailbox dropped under
    # the demo's load (rviz and Xvfb share the 2 cores: 5-13 of 40 in runs of 21 Dec) are answered
    # "dropped" and get none, so the count is checked against the frames tracked
    tracked = [l for l in lines if l["phase"] != "dropped"]
    assert len(tracked) >= DEMO_FRAMES // 2, [l["phase"] for l in lines]
    overlay = cv2.VideoCapture(str(out / "overlay.mp4"))
    assert int(overlay.get(cv2.CAP_PROP_FRAME_COUNT)) >= len(tracked) * 0.9
    assert cv2.imread(str(out / "rviz.png")) is not None
    assert "screenshot ok" in r.stderr


@needs_workspace
def test_make_bench_pipeline_on_a_short_scene(tmp_path, short_scene):
    """`make bench-pipeline` on the short exp5 scene (BENCH_PIPELINE_ARGS): the latency figures
    printed, one latency row per input frame."""
    out = tmp_path / "bench"
    r = subprocess.run(readme_argv("make bench-pipeline")
                       + [f"BENCH_PIPELINE_ARGS=--scene {short_scene} --frames {DEMO_FRAMES} --out {out}"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert re.search(r"end-to-end latency.*median [\d.]+ ms, p99 [\d.]+ ms", r.stdout), r.stdout
    assert "host reference" in r.stdout
    rows = read_jsonl(out / "latency.jsonl")
    # how many frames the tracker had time for depends on the machine's load (a figure, not
    # behaviour): every row is a latency, or a frame the tracker node answered as dropped
    assert len(rows) == DEMO_FRAMES and any(row["latency_ms"] is not None for row in rows)
    assert all(row["latency_ms"] is not None or row["phase"] == "dropped" for row in rows), rows
