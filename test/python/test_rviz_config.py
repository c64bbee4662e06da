"""rviz/softtrack.rviz: what dvrk.launch opens for the surgeon."""
from pathlib import Path

import yaml

RVIZ = Path(__file__).resolve().parents[2] / "rviz" / "softtrack.rviz"


def displays(node):
    for d in node.get("Displays", []):
        yield d
        yield from displays(d)


def test_every_display_subscribes_over_tcp():
    """UDPROS splits a message into datagrams and loses all of it with any one: the 640x360 dense
    cloud is ~2000 of them, and in one rviz_screenshot.test run 250 000 of 298 000 datagrams were
    dropped at rviz's receive buffer (/proc/net/snmp, RcvbufErrors) on the idle machine, and CI's
    screenshot once showed no cloud at all."""
    config = yaml.safe_load(RVIZ.read_text())
    found = list(displays(config["Visualization Manager"]))
    clouds = [d["Name"] for d in found if d.get("Class") == "rviz/PointCloud2"]
    assert {"Dense cloud", "Constraint points"} <= set(clouds)
    unreliable = [d["Name"] for d in found if d.get("Unreliable")]
    assert unreliable == [], f"displays subscribing over UDP: {unreliable}"
