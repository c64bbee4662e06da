"""Gaps in header.seq counted per publisher (softtrack.ros.seq_gaps, no ROS needed): the tracker
node's dropped_in_transport."""

from types import SimpleNamespace

from softtrack.ros.seq_gaps import MAX_GAP, MAX_PUBLISHERS, SeqGaps, publisher_of


def test_a_second_publisher_on_the_topic_loses_nothing():
    gaps = SeqGaps()
    # the camera at 1000.., a second publisher from 0, interleaved as in the issue (~45 injected)
    lost = sum(gaps.add("/camera", 1000 + i) + gaps.add("/intruder", i) for i in range(45))
    assert lost == 0
    assert gaps.add("/camera", 1045 + 3) == 3  # three of the camera's own frames lost
    assert gaps.add("/intruder", 45) == 0


def test_restarts_repeats_and_jumps_are_no_losses():
    gaps = SeqGaps()
    gaps.add("/camera", 500)
    assert gaps.add("/camera", 5) == 0  # restarted: its numbers start again
    assert gaps.add("/camera", 7) == 1
    assert gaps.add("/camera", 7) == 0
    assert gaps.add("/camera", 7 + MAX_GAP + 1) == 0


def test_publishers_beyond_the_bound_are_forgotten_oldest_first():
    gaps = SeqGaps()
    gaps.add("/camera", 1)
    for i in range(MAX_PUBLISHERS - 1):
        gaps.add("/anonymous_%d" % i, 100)
    assert gaps.add("/camera", 3) == 1  # still remembered: the newest heard
    for i in range(10 * MAX_PUBLISHERS):
        gaps.add("/other_%d" % i, 100)
    assert gaps.add("/camera", 10) == 0  # forgotten: its first message again


def test_publisher_of_reads_rospys_connection_header():
    assert publisher_of(SimpleNamespace(_connection_header={"callerid": "/dvrk_cam"})) == "/dvrk_cam"
    assert publisher_of(SimpleNamespace()) == ""
