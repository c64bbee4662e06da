"""``softtrack suite``: simulate -> track -> evaluate over the scenarios and methods.

For each scenario the simulator writes one sequence (``DIR/<scenario>/data``); every method then
tracks the same left frames from the same ``polygon.json``:

* ``realtime``, ``thesis``: ``softtrack track --mode ...`` (frames fed at the source's rate, as a
  camera would: realtime mode's background re-initialization depends on that);
* ``lk``, ``csrt``: the baselines of :mod:`.baselines` (``softtrack baseline ...``).

Each step runs as its own process (``python -m softtrack ...``), one after another (the machine
has 2 cores; the tracker uses them itself).  Each run is scored with :func:`.run.run_evaluation`
(report in ``DIR/<scenario>/<method>/report``).  The summary follows the thesis's table 37, and
the issue's targets are checked for the realtime mode under the strict rule.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

from softtrack.cli import UserError

from .report import fmt, table

SCENARIOS = ("exp1", "exp2", "exp3", "exp4", "exp5")
#: real-texture non-rigid scenes (``softtrack simulate realN``, issue #17): their own table and
#: targets (evaluation/realwarp_suite.py), left out of the simulator's average
REAL_SCENARIOS = ("real1", "real2", "real3", "real4")
DEFAULT_SCENARIOS = SCENARIOS + REAL_SCENARIOS
TRACKER_MODES = ("realtime", "thesis")
BASELINE_METHODS = ("lk", "csrt")
METHODS = TRACKER_MODES + BASELINE_METHODS
#: the method the issue's targets apply to
TARGET_METHOD = "realtime"

#: (key, description, comparison, limit): checked on the target method, strict rule
TARGETS = (
    ("mean_jaccard_visible", "mean Jaccard while the AC is visible", ">=", 0.80),
    ("f1_05_strict", "F1@0.5 (strict rule)", ">=", 0.90),
    ("f1_08_strict", "F1@0.8 (strict rule)", ">=", 0.75),
    ("hidden_claimed_pct", "ACs claimed during TO/OFV, % of those frames", "<=", 2.0),
    ("recovery_max_frames", "recovery after the AC is half visible again, frames (every event)",
     "<=", 5),
)
THESIS_REFERENCE = ("For reference (not the same data): the thesis reports a mean AC quality of"
                    " 0.67 and F1@0.8 = 0.727 (thesis rule) on its in-vivo experiment; its"
                    " predecessor LT-SAT (Penza et al.) F1 ~ 0.6.")


def _softtrack(*args: str) -> List[str]:
    return [sys.executable, "-m", "softtrack", *args]


def _run_step(command: List[str], log) -> Optional[str]:
    """Run one step; None on success, else its last stderr line (the step's error)."""
    log.write(f"$ {' '.join(command)}\n")
    log.flush()
    completed = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True)
    log.write(completed.stderr)
    if completed.returncode == 0:
        return None
    lines = [line for line in completed.stderr.strip().splitlines() if line.strip()]
    return (lines[-1] if lines else f"exit status {completed.returncode}")[:300]


def summarize(result: dict) -> dict:
    """The table-37 figures of one evaluation result."""
    detection = result["detection"]
    hidden = result["visibility"]["TO+OFV"]
    recovery = result["recovery"]
    ms = result["speed"]["ms"]
    return {
        "mean_jaccard_visible": result["quality"]["visible_unclaimed_as_zero"]["mean"],
        "mean_jaccard_claimed": result["quality"]["claimed_while_visible"]["mean"],
        "f1_05_strict": detection["strict"]["0.5"]["f1"],
        "f1_05_thesis": detection["thesis"]["0.5"]["f1"],
        "f1_08_strict": detection["strict"]["0.8"]["f1"],
        "f1_08_thesis": detection["thesis"]["0.8"]["f1"],
        # the worst failure for a robot: an AC claimed where it is not (below J 0.7, or claimed
        # while the target is absent), i.e. the strict rule's false positives at 0.7
        "wrong_claims_07": detection["strict"]["0.7"]["FP"],
        "hidden_frames": hidden["frames"], "hidden_claimed": hidden["claimed"],
        "hidden_claimed_pct": (None if not hidden["frames"]
                               else 100.0 * hidden["claimed"] / hidden["frames"]),
        "recovery_events": recovery["events"],
        "recovery_mean_frames": recovery["mean_frames"],
        "ms_median": ms["median"], "ms_p99": ms["p99"],
        "frames": result["frames"]["out"],
    }


def _mean(values) -> Optional[float]:
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def recovery_verdict(events: List[dict], limit: int) -> dict:
    """Pooled recovery figures and whether every event recovered within ``limit`` frames.

    An event that was not recovered fails if the tracker had more than ``limit`` frames before the
    AC vanished again or the sequence ended; with fewer it could not be judged (not counted).
    """
    recovered = [e["frames"] for e in events if e["frames"] is not None]
    failed = [e for e in events if e["frames"] is None and (e["window"] or 0) > limit]
    late = [f for f in recovered if f > limit]
    return {"events": len(events), "judged": len(recovered) + len(failed),
            "recovered": len(recovered), "not_recovered": len(failed), "late": len(late),
            "mean_frames": _mean(recovered), "max_frames": max(recovered) if recovered else None}


def aggregate(rows: Dict[str, Dict[str, dict]], method: str, scenarios) -> dict:
    """Averages of ``method`` over ``scenarios`` (runs that failed are left out and named)."""
    runs = [rows[s][method] for s in scenarios if rows.get(s, {}).get(method) is not None]
    if not runs:
        return {"runs": 0}
    hidden_frames = sum(r["hidden_frames"] for r in runs)
    hidden_claimed = sum(r["hidden_claimed"] for r in runs)
    events = [e for r in runs for e in r["recovery_events"]]
    recovery = recovery_verdict(events, 5)
    return {
        "runs": len(runs),
        **{key: _mean(r[key] for r in runs) for key in (
            "mean_jaccard_visible", "mean_jaccard_claimed", "f1_05_strict", "f1_05_thesis",
            "f1_08_strict", "f1_08_thesis", "ms_median", "ms_p99")},
        "hidden_frames": hidden_frames, "hidden_claimed": hidden_claimed,
        "hidden_claimed_pct": None if not hidden_frames else 100.0 * hidden_claimed / hidden_frames,
        "recovery_mean_frames": recovery["mean_frames"],
        "recovery_max_frames": recovery["max_frames"], "recovery": recovery,
    }


def check_targets(average: dict) -> List[dict]:
    """Each target with the measured value and pass/fail (fail when it could not be measured)."""
    checks = []
    for key, description, comparison, limit in TARGETS:
        value = average.get(key)
        if key == "recovery_max_frames" and average.get("recovery", {}).get("not_recovered"):
            # an event the tracker had time for but never recovered fails the target outright
            checks.append({"key": key, "target": f"{description} {comparison} {limit:g}",
                           "value": f"{average['recovery']['not_recovered']} event(s) not"
                                    " recovered", "passed": False})
            continue
        if value is None:
            passed = None
        elif comparison == ">=":
            passed = value >= limit
        else:
            passed = value <= limit
        check = {"key": key, "target": f"{description} {comparison} {limit:g}",
                 "value": value, "passed": passed}
        if key == "recovery_max_frames" and value is not None:
            recovery = average["recovery"]
            check["detail"] = (f"max {fmt(value)} (mean {fmt(recovery['mean_frames'], 1)},"
                               f" {recovery['late']} of {recovery['events']} events late)")
        checks.append(check)
    return checks


def _verdict(passed) -> str:
    return {True: "PASS", False: "FAIL", None: "not measured"}[passed]


def recovery_cell(run: dict) -> str:
    """Mean recovery frames with how many of the events recovered at all, e.g. "2.5 (2/3)"."""
    events = run.get("recovery_events")
    if events is None:  # an average row
        events = []
        recovery = run["recovery"]
        total, done = recovery["events"], recovery["recovered"]
    else:
        total, done = len(events), sum(e["frames"] is not None for e in events)
    if not total:
        return "no events"
    if not done:
        return f"none ({done}/{total})"
    return f"{fmt(run['recovery_mean_frames'], 1)} ({done}/{total})"


def recovery_events_table(rows, scenarios, method, markdown=False) -> str:
    """Every recovery event of ``method``: when the AC was half visible again, how long it took."""
    body = []
    for scenario in scenarios:
        run = rows.get(scenario, {}).get(method)
        for e in (run or {}).get("recovery_events", []):
            body.append((scenario, e["visible_again"], fmt(e["recovered_at"]), fmt(e["frames"]),
                         fmt(e["window"])))
    if not body:
        return "no events"
    return table(("scenario", "half visible again at frame", "recovered at (J >= 0.5)",
                  "frames", "frames available if not recovered"), body, markdown)


def summary_table(rows, scenarios, methods, markdown=False) -> str:
    headers = ("scenario", "method", "mean J visible", "mean J claimed", "F1@0.5 strict",
               "F1@0.5 thesis", "F1@0.8 strict", "F1@0.8 thesis", "TO/OFV claimed %",
               "recovery mean (recovered/events)", "ms median", "ms p99")
    body = []
    for scenario in list(scenarios) + ["average"]:
        for method in methods:
            if scenario == "average":
                r = aggregate(rows, method, scenarios)
                if not r["runs"]:
                    continue
            else:
                r = rows.get(scenario, {}).get(method)
                if r is None:
                    body.append((scenario, method, "failed") + ("",) * (len(headers) - 3))
                    continue
            body.append((scenario, method, fmt(r["mean_jaccard_visible"]),
                         fmt(r["mean_jaccard_claimed"]), fmt(r["f1_05_strict"]),
                         fmt(r["f1_05_thesis"]), fmt(r["f1_08_strict"]), fmt(r["f1_08_thesis"]),
                         fmt(r["hidden_claimed_pct"], 1), recovery_cell(r),
                         fmt(r["ms_median"], 1), fmt(r["ms_p99"], 1)))
    return table(headers, body, markdown)


def targets_table(checks, markdown=False) -> str:
    def show(check):
        value = check["value"]
        if check.get("detail"):
            return check["detail"]
        if isinstance(value, str):
            return value
        return fmt(value, 3 if check["key"].startswith(("mean_jaccard", "f1")) else 1)

    return table(("target (realtime mode, strict rule, over the scenarios)", "measured",
                  "verdict"),
                 [(c["target"], show(c), _verdict(c["passed"])) for c in checks], markdown)


def step_time_table(step_seconds: Dict[str, float], scenarios, methods, markdown=False) -> str:
    """Wall seconds of every step (simulate, each method), per scenario and in total."""
    columns = ["simulate"] + list(methods)
    body = []
    for scenario in scenarios:
        body.append([scenario] + [fmt(step_seconds.get(f"{scenario}/{c}"), 1) for c in columns])
    totals = [sum(step_seconds.get(f"{s}/{c}", 0.0) for s in scenarios) for c in columns]
    body.append(["total"] + [fmt(t, 1) for t in totals])
    return table(["wall s"] + columns, body, markdown)


def machine_note() -> str:
    import cv2

    try:
        os_name = dict(line.rstrip().split("=", 1) for line in open("/etc/os-release")
                       if "=" in line).get("PRETTY_NAME", "").strip('"')
    except OSError:
        os_name = platform.system()
    return (f"{os.cpu_count()}-core {os_name} machine ({platform.machine()}), Python"
            f" {platform.python_version()}, OpenCV {cv2.__version__}")


def code_version() -> str:
    """The repository's commit, and whether the working tree differed from it."""
    root = Path(__file__).resolve().parents[3]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "src"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return f"commit {commit}" + (" with uncommitted changes under src/" if dirty else "")


#: the end of `softtrack suite`'s part of docs/results.md
SUITE_END_MARKER = "<!-- end of the softtrack suite's output; what follows is kept by reruns -->"


def write_markdown(path: Path, summary: dict) -> None:
    rows, methods = summary["rows"], summary["methods"]
    everything = summary["scenarios"]
    scenarios = [s for s in everything if s not in REAL_SCENARIOS]
    lines = [
        "# softtrack benchmark results",
        "",
        "Generated by `softtrack suite` (" + summary["command"] + ").",
        "",
        f"- Machine: {summary['machine']}",
        f"- Date: {summary['date']} (UTC); code: {summary['code']}",
        f"- Frames per scenario: {summary['frames_note']}",
        f"- Machine load (5-minute load average at start / end): {summary['load'][0]:.1f} /"
        f" {summary['load'][1]:.1f} on {os.cpu_count()} cores; times are per-frame figures of"
        " this machine under that load",
        f"- Seed: {summary['seed']}; wall time of the whole suite: {summary['wall_s']:.0f} s"
        + (f"; {summary['estimate']}" if summary.get("estimate") else ""),
        "",
        "Methods: `realtime` and `thesis` are softtrack's two tracker modes (`softtrack track"
        " --mode`); `lk` (textbook LK + homography from frame 0, no re-detection) and `csrt`"
        " (OpenCV CSRT on the polygon's box) are the baselines of"
        " `src/softtrack/evaluation/baselines.py`, scored unchanged by `softtrack evaluate`.",
        "",
        "Columns: mean J visible = mean Jaccard over frames where the AC is present (SAV/PO),"
        " frames without a claimed AC counted as 0; mean J claimed = over present frames with a"
        " claimed AC; F1 at Jaccard 0.5 and 0.8 under the strict rule (a claimed AC with J < t is"
        " one FP and one FN) and the thesis rule (it is ignored); TO/OFV claimed % = frames with"
        " a claimed AC among totally occluded / out-of-view frames; recovery mean = frames from the"
        " AC being at least half visible again to a claimed AC with J >= 0.5; ms per frame as"
        " reported by each method. The average row averages the scenarios (TO/OFV % and recovery"
        " pooled over them).",
        "",
        "Reproduce: `make suite` (this file and `suite-out/`), or `softtrack suite`;"
        " `make suite SUITE_ARGS=\"--frames 100\"` for a shorter run.",
        "",
        "## Summary (cf. the thesis's table 37)",
        "",
        summary_table(rows, scenarios, methods, markdown=True),
        "",
        "Reading the F1 columns: under the thesis rule a claimed AC with J < t costs nothing, so a"
        " tracker that keeps claiming a polygon that has drifted off the target (the `lk` baseline"
        " after it loses the tissue, for one) can still score F1 near 1 there; the strict columns"
        " count such a frame as a false detection and a miss, and the targets use them.",
        "",
        "## Targets",
        "",
        targets_table(summary["targets"], markdown=True),
        "",
        THESIS_REFERENCE,
        "",
        f"## Recovery events ({TARGET_METHOD})",
        "",
        recovery_events_table(rows, scenarios, TARGET_METHOD, markdown=True),
        "",
    ]
    real = [s for s in everything if s in REAL_SCENARIOS]
    if real:
        from .realwarp_suite import markdown_lines as real_lines
        lines += real_lines(rows, real, methods, TARGET_METHOD, summary.get("pingpong"))
    lines += [
        "## Wall time per step",
        "",
        "Seconds per process (start-up, reading frames and, for `track`, pacing at the source's"
        " frame rate included; evaluation not included).",
        "",
        step_time_table(summary["step_seconds"], everything, methods, markdown=True),
        "",
    ]
    if summary["failures"]:
        lines += ["## Failed steps", ""] + [f"- {f}" for f in summary["failures"]] + [""]
    lines += ["## Per-run reports", "",
              "Each run's full report (every table of `softtrack evaluate`, plots) is written to"
              " `<suite out>/<scenario>/<method>/report/report.md`; they are not committed.", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    # what follows the marker is written by hand (other benchmarks' figures): kept across reruns
    kept = ""
    if path.exists():
        old = path.read_text()
        if SUITE_END_MARKER in old:
            kept = old[old.index(SUITE_END_MARKER) + len(SUITE_END_MARKER):]
    path.write_text("\n".join(lines) + "\n\n" + SUITE_END_MARKER + kept)


def default_frames() -> Dict[str, int]:
    """The simulator's default length of each scenario ({} if the simulator is not there)."""
    try:
        from softtrack.sim.scenarios import SCENARIOS as SIMULATED
    except ImportError:
        return {}
    lengths = {name: scenario.default_frames for name, scenario in SIMULATED.items()}
    from softtrack.sim.realwarp import REAL_SCENES
    lengths.update({name: scene.default_frames for name, scene in REAL_SCENES.items()})
    return lengths


def full_length_estimate(step_seconds: Dict[str, float], frames: int, scenarios) -> Optional[str]:
    """Wall time the suite would take at the simulator's default lengths, scaling each step
    linearly with the number of frames (start-up costs make this a slight over-estimate)."""
    lengths = default_frames()
    if not lengths or not all(s in lengths for s in scenarios):
        return None
    # steps of no scenario (the ping-pong on the real clip) do not scale with --frames
    total = sum(seconds * lengths[key.split("/")[0]] / frames if key.split("/")[0] in lengths
                else seconds for key, seconds in step_seconds.items())
    return (f"estimated wall time at the default lengths"
            f" ({', '.join(f'{s} {lengths[s]}' for s in scenarios)} frames): {total / 60:.0f} min")


def run_suite(out_dir: Path, frames: Optional[int], scenarios: str, seed: int, methods: str,
              markdown_path: Optional[str]) -> int:
    """The whole benchmark; returns 0 when every step ran, 1 when some failed (summary anyway)."""
    from .run import run_evaluation

    scenario_list = [s.strip() for s in scenarios.split(",") if s.strip()]
    method_list = [m.strip() for m in methods.split(",") if m.strip()]
    unknown = [m for m in method_list if m not in METHODS]
    if unknown or not method_list:
        raise UserError(f"--methods: unknown {', '.join(unknown) or '(none)'};"
                        f" choose from {', '.join(METHODS)}")
    if not scenario_list:
        raise UserError("--scenarios: none given")
    known = default_frames()
    unknown = [s for s in scenario_list if known and s not in known]
    if unknown:
        raise UserError(f"--scenarios: unknown {', '.join(unknown)}; choose from"
                        f" {', '.join(known)}")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        log = (out_dir / "suite.log").open("w")
    except OSError as exc:
        raise UserError(f"cannot write to {out_dir}: {exc}") from None

    started = time.perf_counter()
    load_before = os.getloadavg()[1]
    rows: Dict[str, Dict[str, Optional[dict]]] = {}
    failures: List[str] = []
    step_seconds: Dict[str, float] = {}
    for scenario in scenario_list:
        rows[scenario] = {}
        data = out_dir / scenario / "data"
        # --force: a rerun of the suite overwrites the scenes of the previous one
        command = ["simulate", scenario, "--out", str(data), "--seed", str(seed), "--force",
                   "--quiet"]
        if frames:
            command += ["--frames", str(frames)]
        print(f"[suite] {scenario}: simulate", file=sys.stderr, flush=True)
        tick = time.perf_counter()
        error = _run_step(_softtrack(*command), log)
        step_seconds[f"{scenario}/simulate"] = time.perf_counter() - tick
        if error:
            failures.append(f"{scenario} simulate: {error}")
            print(f"[suite] {scenario}: simulate failed: {error}", file=sys.stderr, flush=True)
            continue
        for method in method_list:
            run_dir = out_dir / scenario / method
            run_dir.mkdir(parents=True, exist_ok=True)
            out_file = run_dir / "out.jsonl"
            if method in TRACKER_MODES:
                command = ["track", str(data / "left"), "--polygon", str(data / "polygon.json"),
                           "--output", str(out_file), "--mode", method, "--quiet"]
            else:
                command = ["baseline", method, str(data / "left"), "--polygon",
                           str(data / "polygon.json"), "--output", str(out_file)]
            print(f"[suite] {scenario}: {method}", file=sys.stderr, flush=True)
            tick = time.perf_counter()
            error = _run_step(_softtrack(*command), log)
            step_seconds[f"{scenario}/{method}"] = time.perf_counter() - tick
            if error:
                failures.append(f"{scenario} {method}: {error}")
                rows[scenario][method] = None
                print(f"[suite] {scenario}: {method} failed: {error}", file=sys.stderr,
                      flush=True)
                continue
            try:
                result = run_evaluation(out_file, data / "gt.jsonl",
                                        report_dir=run_dir / "report",
                                        title=f"{scenario} / {method}")
            except UserError as exc:
                failures.append(f"{scenario} {method} evaluate: {exc}")
                rows[scenario][method] = None
                continue
            (run_dir / "evaluation.json").write_text(json.dumps(result))
            rows[scenario][method] = summarize(result)
            if scenario in REAL_SCENARIOS:
                from .realwarp_suite import scene_figures
                rows[scenario][method].update(scene_figures(data, out_file, result))
    sim_list = [s for s in scenario_list if s not in REAL_SCENARIOS]
    real_list = [s for s in scenario_list if s in REAL_SCENARIOS]
    pingpong = None
    if real_list:
        # the GT-free check on the real clip goes with the real-texture scenes
        from .pingpong import METHODS as PINGPONG_METHODS, run_pingpong
        print("[suite] ping-pong on davinci_stereo/clip", file=sys.stderr, flush=True)
        tick = time.perf_counter()
        try:
            pingpong = run_pingpong(out_dir / "pingpong",
                                    [m for m in method_list if m in PINGPONG_METHODS])
        except UserError as exc:
            failures.append(f"ping-pong: {exc}")
        step_seconds["pingpong/all"] = time.perf_counter() - tick
    log.close()

    wall = time.perf_counter() - started
    average = aggregate(rows, TARGET_METHOD, sim_list) if TARGET_METHOD in method_list \
        else {}
    checks = check_targets(average)
    frame_counts = sorted({r["frames"] for s in rows.values() for r in s.values() if r})
    summary = {
        "command": "softtrack suite " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["suite"]
        else "softtrack suite",
        "machine": machine_note(), "code": code_version(),
        # other work on the machine slows every step: the 5-minute load average says how much
        "load": (load_before, os.getloadavg()[1]),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        "seed": seed, "scenarios": scenario_list, "methods": method_list,
        "frames_note": (f"{frames} (reduced with --frames)" if frames else "simulator default")
        + (f"; frames tracked: {', '.join(map(str, frame_counts))}" if frame_counts else ""),
        "wall_s": wall, "step_seconds": step_seconds,
        "estimate": full_length_estimate(step_seconds, frames, scenario_list) if frames else None,
        "rows": rows, "average": average, "targets": checks, "failures": failures,
        "pingpong": pingpong,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, default=str))
    markdown = Path(markdown_path) if markdown_path else out_dir / "results.md"
    write_markdown(markdown, summary)

    print(summary_table(rows, sim_list, method_list))
    print()
    if TARGET_METHOD in method_list:
        print(targets_table(checks))
        print()
    if real_list:
        from .pingpong import HEADERS, summary_rows
        from .realwarp_suite import scenes_table, targets_table as real_targets_table
        print(scenes_table(rows, real_list, method_list))
        print()
        print(real_targets_table(rows, [s for s in real_list if rows[s].get(TARGET_METHOD)
                                        and rows[s][TARGET_METHOD]["split"] == "held-out"],
                                 TARGET_METHOD))
        print()
        if pingpong:
            print(table(HEADERS, summary_rows(pingpong)))
            print()
    print(THESIS_REFERENCE)
    for failure in failures:
        print(f"failed: {failure}")
    print(f"\nwall time {wall:.0f} s on {summary['machine']}"
          + (f"; {summary['estimate']}" if summary["estimate"] else "") + f"; report: {markdown}")
    return 1 if failures else 0
