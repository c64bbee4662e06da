"""softtrack.ros.bag_gate: what the gate waits for before it resumes a paused bag (pure; no ROS)."""
import pytest

from softtrack.ros.bag_gate import connected_subscribers, parse_wait_for, still_missing


def test_wait_for_entries_are_topic_and_subscriber():
    assert parse_wait_for(["/r/left/image_raw /r/manager", "/img /softtrack"]) == [
        ("/r/left/image_raw", "/r/manager"), ("/img", "/softtrack")]
    for bad in ([], "/img /softtrack", ["/img"], ["img /softtrack"], ["/a /b /c"]):
        with pytest.raises(ValueError):
            parse_wait_for(bad)


def test_only_a_publishers_connected_outgoing_links_count():
    bus_info = [  # getBusInfo rows: id, destination, direction, transport, topic, connected, info
        [1, "/r/manager", "o", "TCPROS", "/r/left/image_raw", True, ""],
        [2, "/softtrack", "o", "TCPROS", "/r/right/image_raw", False, ""],  # not connected yet
        [3, "/other", "i", "TCPROS", "/clock", True, ""],  # this node's own subscription
    ]
    assert connected_subscribers(bus_info) == {("/r/left/image_raw", "/r/manager")}


def test_missing_until_a_publisher_of_the_topic_is_connected_to_the_subscriber():
    wanted = [("/r/left/image_raw", "/r/manager"), ("/r/left/image_rect_color", "/softtrack")]
    publishers = {"/r/left/image_raw": ["/bag_player"], "/r/left/image_rect_color": ["/r/manager"]}
    links = {"/bag_player": {("/r/left/image_raw", "/r/manager")}, "/r/manager": set()}
    got = still_missing(wanted, lambda t: publishers.get(t, []), lambda n: links.get(n, set()))
    assert got == [("/r/left/image_rect_color", "/softtrack")]  # the tracker not subscribed yet
    links["/r/manager"] = {("/r/left/image_rect_color", "/softtrack")}
    assert still_missing(wanted, lambda t: publishers.get(t, []), lambda n: links.get(n, set())) == []
    # a topic nobody publishes yet (the nodelet not loaded) is missing, not an error
    assert still_missing([("/nobody", "/softtrack")], lambda t: [], lambda n: set()) == [("/nobody", "/softtrack")]
