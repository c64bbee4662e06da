"""Messages lost before a callback, counted from gaps in ``header.seq`` (no ROS needed).

roscpp and rospy number each publisher's messages on its own, so when a second publisher shares a
topic the numbers of the two interleave. Counted as one sequence, every switch from the newcomer's
low numbers back to the camera's looked like hundreds of messages lost (990 in the dense cloud's
diagnostics from about 45 injected messages). So the gaps are counted per publisher: the node
named by the message's connection header (``callerid``).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

#: a larger step is no count of lost messages (a publisher's counter reset to a large value)
MAX_GAP = 100000
#: publishers remembered; the one unheard of longest is forgotten first (it then costs at most one
#: gap uncounted)
MAX_PUBLISHERS = 64


class SeqGaps:
    """Per-publisher ``header.seq`` gap counter."""

    def __init__(self) -> None:
        self._last: "OrderedDict[str, int]" = OrderedDict()

    def add(self, publisher: str, seq: int) -> int:
        """How many of ``publisher``'s messages are missing just before this one numbered ``seq``:
        0 for its first one, for a repeated or smaller seq (a restarted publisher) and for a jump
        larger than MAX_GAP."""
        last = self._last.pop(publisher, None)
        self._last[publisher] = seq
        if len(self._last) > MAX_PUBLISHERS:
            self._last.popitem(last=False)
        if last is None or not last < seq <= last + MAX_GAP:
            return 0
        return seq - last - 1


def publisher_of(msg: Any) -> str:
    """The node that published a message rospy delivered (its connection header's callerid), ""
    when it has none."""
    header = getattr(msg, "_connection_header", None) or {}
    return str(header.get("callerid", ""))
