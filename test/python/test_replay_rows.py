"""softtrack.drivers.replay.latency_rows: the bench's per-frame latency file (pure; no ROS needed)."""
from types import SimpleNamespace

from softtrack.drivers.replay import (file_answer, latency_rows, print_latency, read_into_page_cache,
                                     right_camera_lag_ms)


def test_rows_in_arrival_order_with_the_frames_never_answered():
    figures = {
        "arrivals": {300: 10.080, 100: 10.000, 200: 10.040},
        "rectified": {100: 10.006, 200: 10.047},
        "answers": {100: (10.020, SimpleNamespace(phase="tracking", processing_ms=8.25)),
                    300: (10.121, SimpleNamespace(phase="reinit", processing_ms=11.5)),
                    999: (10.2, SimpleNamespace(phase="lost", processing_ms=0.0))},  # the watchdog's
    }
    rows = latency_rows(figures)
    assert [r["stamp_ns"] for r in rows] == [100, 200, 300]
    assert rows[0] == {"stamp_ns": 100, "arrival_s": 0.0, "rectified_ms": 6.0, "latency_ms": 20.0,
                       "phase": "tracking", "tracker_ms": 8.25}
    assert rows[1]["latency_ms"] is None and rows[1]["phase"] is None and rows[1]["rectified_ms"] == 7.0
    assert rows[2]["rectified_ms"] is None and rows[2]["latency_ms"] == 41.0
    assert rows[2]["arrival_s"] == 0.08


def test_no_frames_no_rows():
    assert latency_rows({"arrivals": {}, "answers": {}}) == []


def test_a_bag_is_read_ahead_unless_it_is_larger_than_the_cache_could_keep(tmp_path):
    bag = tmp_path / "scene.bag"
    bag.write_bytes(b"x" * (3 << 20))
    took = read_into_page_cache(bag, available_bytes=100 << 20)
    assert took is not None and took >= 0.0
    assert read_into_page_cache(bag, available_bytes=5 << 20) is None  # 3 MB > half of 5 MB


def test_right_camera_lag_pairs_each_left_frame_with_the_nearest_right_stamp():
    ms = 1_000_000
    left = {0: 1.000, 40 * ms: 1.040, 80 * ms: 1.080}
    right = {4 * ms: 1.003, 44 * ms: 1.046, 200 * ms: 1.2}  # the right camera stamped 4 ms later
    assert [round(v, 6) for v in right_camera_lag_ms(left, right)] == [3.0, 6.0]  # frame 80: none near
    assert right_camera_lag_ms(left, {}) == []


def test_a_frame_answered_as_dropped_says_so():
    figures = {"arrivals": {100: 1.0, 200: 1.04}, "rectified": {},
               "answers": {200: (1.06, SimpleNamespace(phase="tracking", processing_ms=9.0))},
               "dropped": {100: (1.055, SimpleNamespace(phase="dropped", processing_ms=0.0))}}
    rows = latency_rows(figures)
    assert rows[0]["phase"] == "dropped" and rows[0]["latency_ms"] is None
    assert rows[1]["phase"] == "tracking" and rows[1]["latency_ms"] == 20.0


def _constraint(phase):
    return SimpleNamespace(phase=phase, processing_ms=0.0 if phase in ("lost", "dropped") else 9.0)


def test_the_watchdogs_lost_never_replaces_a_frames_answer(capsys):
    """The watchdog stamps ROS time, which the paused bag's clock holds at frame 0's stamp: its
    "lost" came after frame 0's "init" and, filed with the answers, replaced it."""
    store = {"answers": {}, "dropped": {}, "watchdog": {}}
    file_answer(store, 100, 1.02, _constraint("init"))
    file_answer(store, 100, 1.30, _constraint("lost"))  # the watchdog, while the bag is held
    file_answer(store, 140, 1.33, _constraint("dropped"))
    file_answer(store, 180, 1.36, _constraint("tracking"))
    assert {s: m.phase for s, (_, m) in store["answers"].items()} == {100: "init", 180: "tracking"}
    assert list(store["dropped"]) == [140] and list(store["watchdog"]) == [100]
    figures = {"arrivals": {100: 1.0, 140: 1.04, 180: 1.08}, **store}
    assert [r["phase"] for r in latency_rows(figures)] == ["init", "dropped", "tracking"]
    print_latency(figures)
    out = capsys.readouterr().out
    assert "2 for 3 input frames" in out and "1 from the watchdog" in out
