"""Who runs the ROS graph: the process of each node, by its XML-RPC API.  The rostests and the soak
use it to kill, watch and measure the real processes."""

from __future__ import annotations

import time
import xmlrpc.client
from typing import Dict, Optional

CALLER = "/softtrack_graph"  #: the caller id given to the master and to getPid (informational)


def node_pid(name: str, timeout: float = 0.0) -> Optional[int]:
    """The PID a node reports through its XML-RPC getPid (found via the master), waiting up to
    ``timeout`` s for it to register; None when it has not by then."""
    import rosgraph

    deadline = time.monotonic() + timeout
    while True:
        try:
            uri = rosgraph.Master(CALLER).lookupNode(name)
            code, _, pid = xmlrpc.client.ServerProxy(uri).getPid(CALLER)
            if code == 1:
                return int(pid)
        except (rosgraph.MasterError, OSError, xmlrpc.client.Error):
            pass
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.2)


def node_pids(caller: str = CALLER) -> Dict[str, int]:
    """PID of every node registered with the master (except ``caller``)."""
    import rosgraph

    master = rosgraph.Master(caller)
    pids = {}
    for name in sorted(set(n for _, nodes in sum(master.getSystemState(), []) for n in nodes)):
        if name == caller:
            continue
        pid = node_pid(name)
        if pid is not None:  # None: a node going away, not ours to judge here
            pids[name] = pid
    return pids


def proc_rss_mb(pid: int) -> Optional[float]:
    """A process's resident memory (VmRSS) in MB; None when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def workspace_problem() -> str:
    """'' when this process can talk to softtrack's ROS graph (rospy, softtrack's generated
    messages, roslaunch on PATH), else one line saying what is missing and what to do."""
    import shutil

    try:
        import rospy  # noqa: F401
        import softtrack.msg  # noqa: F401  (generated into the catkin workspace's devel space)
    except ImportError as exc:
        return (f"{exc}: source build/catkin_ws/devel/setup.bash first "
                "(make demo, make bench-pipeline and make soak do)")
    if shutil.which("roslaunch") is None:
        return "roslaunch is not on PATH: source build/catkin_ws/devel/setup.bash first"
    return ""
