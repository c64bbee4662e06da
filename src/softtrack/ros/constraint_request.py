"""The ``set_constraint`` service type as the tracker node serves it: a request whose polygon length
is read before its vertices.

rospy deserializes a request before the handler sees it, one Python object per vertex: a million
vertices took 1-3 s of the GIL, which stalled the node's frames, only for the handler to refuse the
polygon as too long.  The length is the first field on the wire, so a longer polygon than
:data:`MAX_VERTICES` is refused without reading its vertices (same type and MD5 sum: clients see
the ordinary softtrack/SetConstraint).
"""

from __future__ import annotations

import struct

import genpy

from softtrack.srv import SetConstraint, SetConstraintRequest

#: the most vertices a service call may define (larger is refused: bounded work per frame)
MAX_VERTICES = 256

_LENGTH = struct.Struct("<I")  # a ROS array's length, before its elements
_POINT32_BYTES = 12  # geometry_msgs/Point32: three float32
_TIME = struct.Struct("<2I")  # secs, nsecs


class BoundedSetConstraintRequest(SetConstraintRequest):
    """A SetConstraint request with ``vertices_given``, the polygon's length on the wire; when it
    exceeds :data:`MAX_VERTICES`, ``polygon`` is left empty (its vertices are never read)."""

    # no __slots__ here: genpy lists the message's fields in the parent's __slots__, and this
    # attribute is not one of them
    vertices_given = 0

    def deserialize(self, str):  # noqa: A002 (genpy's parameter name)
        try:
            (count,) = _LENGTH.unpack_from(str, 0)
        except struct.error as exc:
            raise genpy.DeserializationError(exc) from None
        self.vertices_given = count
        if count <= MAX_VERTICES:
            return super().deserialize(str)
        try:
            secs, nsecs = _TIME.unpack_from(str, _LENGTH.size + _POINT32_BYTES * count)
        except struct.error as exc:
            raise genpy.DeserializationError(exc) from None
        self.polygon = []
        self.stamp = genpy.Time(secs, nsecs)
        return self


class BoundedSetConstraint(SetConstraint):
    """softtrack/SetConstraint, served with :class:`BoundedSetConstraintRequest`."""

    _request_class = BoundedSetConstraintRequest
