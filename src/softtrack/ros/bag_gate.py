"""The bag gate: resumes a bag played with ``rosbag play --pause`` once the pipeline is ready for its
first image, so that ``initial_polygon`` (drawn on the bag's first image) is placed on that image.

dvrk.launch starts it with ``bag:=``.  A bag that plays while the nodes start up loses its first
frames: the tracker node warms up before it subscribes (``~warm_up``), the dense cloud subscribes
its inputs only once someone subscribes to its outputs, and a polygon drawn on the first image was
placed on whatever frame the tracker got first (frame 36 or 45 of a 25 Hz bag).

Parameters: ``~player`` (the rosbag play node, whose ``pause_playback`` service, std_srvs/SetBool,
``data: false`` resumes it); ``~wait_for``, a list of ``"TOPIC SUBSCRIBER"`` strings: the bag
stays paused until, for each, a publisher of TOPIC has a connection to the node SUBSCRIBER
(asked of the publisher itself, through its getBusInfo: the publisher sends to exactly those);
``~timeout`` (s, wall clock, default 120): past it, one error line names what is still missing and
the bag stays paused (resuming it would place the polygon on a later frame, the very fault this
gate is for).  What it waits for is logged at the start and every ``~report_period`` s."""

from __future__ import annotations

import sys
import time
import xmlrpc.client

#: what dvrk.launch's pipeline must be connected to before the first image is played: the dense
#: cloud's four inputs (subscribed by the nodelet only once the tracker subscribes to its rectified
#: image, i.e. once the tracker node is warm) and the tracker's input; RIG is the rig's namespace
PIPELINE_INPUTS = (
    ("/RIG/left/image_raw", "/RIG/softtrack_manager"),
    ("/RIG/left/camera_info", "/RIG/softtrack_manager"),
    ("/RIG/right/image_raw", "/RIG/softtrack_manager"),
    ("/RIG/right/camera_info", "/RIG/softtrack_manager"),
    ("/RIG/left/image_rect_color", "/softtrack"),
)


def parse_wait_for(entries) -> list:
    """``["TOPIC SUBSCRIBER", ...]`` -> [(topic, subscriber)]; ValueError naming a bad entry."""
    if isinstance(entries, str) or not isinstance(entries, (list, tuple)) or not entries:
        raise ValueError(f"wait_for must be a non-empty list of 'TOPIC SUBSCRIBER' strings, not {entries!r}")
    pairs = []
    for entry in entries:
        parts = str(entry).split()
        if len(parts) != 2 or not all(p.startswith("/") for p in parts):
            raise ValueError(f"wait_for entry {entry!r} is not 'TOPIC SUBSCRIBER' (two global names)")
        pairs.append((parts[0], parts[1]))
    return pairs


def connected_subscribers(bus_info) -> set:
    """(topic, subscriber) of a node's outgoing connections, from its getBusInfo answer: rows of
    (connection id, destination caller id, direction 'o'/'i', transport, topic, connected, info)."""
    return {(row[4], row[1]) for row in bus_info
            if len(row) >= 6 and row[2] == "o" and row[5] in (True, 1, "true", "True")}


def still_missing(wanted, publishers_of, outgoing_of) -> list:
    """The (topic, subscriber) pairs of ``wanted`` that no publisher of the topic is connected to:
    ``publishers_of(topic)`` gives the topic's publishers, ``outgoing_of(node)`` a publisher's
    connected_subscribers (an empty set when it cannot be asked)."""
    missing = []
    for topic, subscriber in wanted:
        if not any((topic, subscriber) in outgoing_of(p) for p in publishers_of(topic)):
            missing.append((topic, subscriber))
    return missing


def describe(pairs) -> str:
    return ", ".join(f"{sub} on {topic}" for topic, sub in pairs)


class Graph:
    """The master's view of who publishes what, and each publisher's own connections (one query of
    each per poll)."""

    def __init__(self, caller_id: str):
        import rosgraph

        self.caller_id = caller_id
        self.master = rosgraph.Master(caller_id)
        self.publishers, self.outgoing = {}, {}

    def refresh(self) -> None:
        pubs, _subs, _srvs = self.master.getSystemState()
        self.publishers = {topic: list(nodes) for topic, nodes in pubs}
        self.outgoing = {}

    def publishers_of(self, topic: str) -> list:
        return self.publishers.get(topic, [])

    def outgoing_of(self, node: str) -> set:
        if node not in self.outgoing:
            try:
                uri = self.master.lookupNode(node)
                code, _msg, info = xmlrpc.client.ServerProxy(uri).getBusInfo(self.caller_id)
                self.outgoing[node] = connected_subscribers(info) if code == 1 else set()
            except Exception:  # a node starting or going away: asked again at the next poll
                self.outgoing[node] = set()
        return self.outgoing[node]


def main(argv=None) -> int:
    import rospy
    from std_srvs.srv import SetBool

    rospy.init_node("bag_gate")
    try:
        player = str(rospy.get_param("~player"))
        rig = str(rospy.get_param("~stereo_rig_name", "jhu_daVinci")).strip("/")
        default = [f"{t.replace('RIG', rig)} {s.replace('RIG', rig)}" for t, s in PIPELINE_INPUTS]
        wanted = parse_wait_for(rospy.get_param("~wait_for", default))
        timeout = float(rospy.get_param("~timeout", 120.0))
        report_period = float(rospy.get_param("~report_period", 10.0))
    except (KeyError, TypeError, ValueError) as exc:
        rospy.logfatal("softtrack bag gate: bad parameter: %s", exc)
        return 2
    service = player.rstrip("/") + "/pause_playback"
    graph = Graph(rospy.get_name())
    rospy.loginfo("softtrack bag gate: %s held paused until these are connected: %s", player,
                  describe(wanted))
    start = last_report = time.monotonic()
    missing = wanted
    while not rospy.is_shutdown():
        try:
            graph.refresh()
            missing = still_missing(wanted, graph.publishers_of, graph.outgoing_of)
        except Exception as exc:  # the master busy or restarting: asked again
            rospy.logwarn_throttle(report_period, "softtrack bag gate: master not answering (%s)", exc)
        if not missing:
            break
        now = time.monotonic()
        if now - start > timeout:
            rospy.logerr("softtrack bag gate: gave up after %.0f s; still not connected: %s; the bag "
                         "stays paused (rosservice call %s false resumes it)", timeout,
                         describe(missing), service)
            return 1
        if now - last_report >= report_period:
            last_report = now
            rospy.loginfo("softtrack bag gate: %.0f s, still waiting for: %s", now - start, describe(missing))
        time.sleep(0.1)
    if rospy.is_shutdown():
        return 0
    ready = time.monotonic() - start
    try:
        rospy.wait_for_service(service, max(1.0, timeout - ready))
        answer = rospy.ServiceProxy(service, SetBool)(False)
    except (rospy.ROSException, rospy.ServiceException) as exc:
        rospy.logerr("softtrack bag gate: could not resume the bag through %s: %s", service, exc)
        return 1
    # not success: the bag was already playing (resumed by hand, or started without --pause)
    rospy.loginfo("softtrack bag gate: pipeline ready after %.1f s; %s", ready, answer.message)
    return 0


if __name__ == "__main__":
    sys.exit(main())
