"""The tracker node: a thin rospy adapter around :class:`softtrack.tracker.Tracker`.

Subscribes ``image`` (the rectified left image; in dvrk.launch the dense-cloud nodelet's
``left/image_rect_color``, whose pixels are the cloud's rows and columns).  Publishes, privately:
``~constraint`` (softtrack/ActiveConstraint), ``~polygon`` (geometry_msgs/PolygonStamped, pixels),
``~overlay`` (the surgeon's HUD, only while someone watches) and diagnostics.  Services
``~set_constraint`` (softtrack/SetConstraint) and ``~force_reinit`` (std_srvs/Trigger).

Parameters: ``~initial_polygon`` (a polygon.json path or an inline [[x, y], ...] list, drawn on
the first image the node receives: it is placed on that image),
``~initial_polygon_scale`` (multiplies it, e.g. 0.5 for a full-resolution polygon on the
half-resolution rectified image), ``~mode`` and every field of TrackerConfig by its name;
``~state_dir`` (default ``$ROS_HOME/softtrack``, i.e. ``~/.ros/softtrack``) and ``~restore``;
``~warm_up`` (default true: a throwaway tracker runs a synthetic clip of ``~warm_up_size``
before the node subscribes, so that imports and first-call set-ups do not stall the first frames);
``~heap_trim_period`` (s, default 10, 0 = never: freed heap memory is given back to the system at
this period, see softtrack.ros.periodic.start_heap_trim); ``~memory_report`` and
``~memory_report_period`` (a file and a period in s: tracemalloc reports for diagnosing memory over
hours, off by default, see softtrack.ros.periodic.start_memory_report).

Restarts: every AC definition (service, ``~initial_polygon``) is persisted in ``~state_dir``
(polygon, image size and the frame it was drawn on; see ac_state.py).  ``set_constraint`` answers
success only after the definition is checked as the tracker checks it (a refusal keeps the AC in
use) and written, fsynced: a crash after the answer restores the new AC.  A node that starts in the
same ROS session (the master's ``/run_id``: a respawn, or the launch restarted against a running
roscore) defines the AC again on that frame and re-finds it in the current view by
re-initialization; until then the constraint is published as not valid.  ``~restore``:
``session`` (default), ``always`` (also a state from an earlier session) or ``never``.  The path
is a node parameter only: nothing in a service call names a file.

Time jumps: an image stamped earlier than the previous one (a bag played with --loop, a clock
reset) drops the kept frames and re-initializes the tracker from its model buffer instead of
tracking across the cut.  Watchdog and diagnostics run on the wall clock (a paused bag stops ROS
time; a time jump back would end a rospy.Timer).

Latency stays bounded: the subscriber's callback only files each image (rospy's queue holds the
few that come while it waits for the GIL) and hands it to a processing thread through a one-slot,
latest-wins mailbox; an image replaced before it was processed is counted
as dropped and answered with a not-valid ActiveConstraint of phase "dropped" stamped with it (just
before the next image's answer: answers keep the images' order), so that every image received gets
an answer.  Under sustained overload while the re-initialization worker runs, the processing
thread waits ``~yield_to_reinit`` (default 1.0) times its last frame's time before the next one
(softtrack.ros.reinit_pacing; 0 = never wait).  Bad images get a throttled error naming the
reason, are counted and answered as "dropped"; the node lives on.  Images of another size are
skipped (answered "dropped") until 25 of them have come (a new camera mode): then the persisted
definition is rescaled to the new size and re-found by re-initialization, as after a restart, never
the last polygon placed on the new frame.
"""

from __future__ import annotations

import gc
import json
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np

import rospy
from cv_bridge import CvBridge, CvBridgeError
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point32, PolygonStamped
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger, TriggerResponse

from softtrack.config import TrackerConfig
from softtrack.geometry import PolygonError, validate_polygon
from softtrack.msg import ActiveConstraint
from softtrack.overlay import draw_overlay
from softtrack.priority import lower_current_thread
from softtrack.ros.ac_state import ConstraintStore, StateError, fit_to_size
from softtrack.ros.constraint_request import MAX_VERTICES, BoundedSetConstraint
from softtrack.ros.periodic import start_heap_trim, start_memory_report, start_periodic
from softtrack.ros.reinit_pacing import ReinitPacing
from softtrack.ros.seq_gaps import SeqGaps, publisher_of
from softtrack.srv import SetConstraintResponse

# softtrack.tracker pulls in OpenCV and the tracker's modules (it once pulled in scikit-learn too),
# seconds on a loaded machine: TrackerNode.start() imports it once the services and the watchdog
# are up, so that a restarted node answers sooner
FrameError = Tracker = None

#: recent frames kept so that a polygon drawn on an older frame can be applied where it was drawn
FRAME_HISTORY = 25
#: and one frame a second for a minute: a surgeon takes a while to draw (bounded memory: ~40 MB at
#: 640x360); a polygon on one of these becomes the surgeon's template and is re-found by matching
KEYFRAMES, KEYFRAME_PERIOD = 60, 1.0
#: while no image comes, the watchdog's "lost" constraint is repeated this often (s, wall clock)
WATCHDOG_REPEAT = 1.0
ENCODINGS = {"bgr8": None, "rgb8": "RGB2BGR", "bgra8": "BGRA2BGR", "rgba8": "RGBA2BGR"}
RESTORE_MODES = ("session", "always", "never")
#: the nice value of the thread that writes a definition to ~state_dir: the lowest priority, so that
#: it takes only CPU time the frames do not need (it is a few ms of work, done once per definition)
PERSIST_NICE = 19


def strip_frame_id(frame_id: str) -> str:
    """tf2 rejects frame ids with a leading '/', which the dVRK uses."""
    return frame_id.lstrip("/")


def load_polygon_param(value, scale: float = 1.0):
    """``~initial_polygon``: a path to a polygon.json, a JSON string or a list of [x, y]."""
    if isinstance(value, str):
        text = value.strip()
        if not text:
            return None
        if not text.startswith("["):
            with open(os.path.expanduser(text)) as f:
                data = json.load(f)
            value = data["polygon"] if isinstance(data, dict) else data
        else:
            value = json.loads(text)
    poly = np.asarray(value, dtype=float)
    if poly.ndim != 2 or poly.shape[1] != 2:
        raise ValueError("initial_polygon must be a list of [x, y] pairs")
    return poly * scale


def config_from_params() -> TrackerConfig:
    """TrackerConfig from the node's private parameters of the same names (unknown keys ignored:
    they belong to the node itself)."""
    names = set(TrackerConfig.__dataclass_fields__)
    values = {k: rospy.get_param("~" + k) for k in names if rospy.has_param("~" + k)}
    return TrackerConfig.from_mapping(values)


def default_state_dir() -> str:
    ros_home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return os.path.join(ros_home, "softtrack")


#: rospy's queue for ``image``: images that arrive while on_image waits (it only files them)
IMAGE_QUEUE = 5


class Mailbox:
    """A one-slot, latest-wins hand-over between the subscriber and the processing thread.  The
    items it replaced (never to be processed) are handed over with the next one, oldest first, so
    that they can be answered in order (the newest MAX_SKIPPED of them: bounded memory)."""

    MAX_SKIPPED = 100

    def __init__(self):
        self._cv = threading.Condition()
        self._item = None
        self._skipped = deque(maxlen=self.MAX_SKIPPED)
        self.dropped = 0

    def put(self, item) -> None:
        with self._cv:
            if self._item is not None:
                self.dropped += 1
                self._skipped.append(self._item)
            self._item = item
            self._cv.notify()

    def take(self, timeout: float):
        """(the newest item or None after ``timeout`` s without one, [the items it replaced])."""
        with self._cv:
            if self._item is None:
                self._cv.wait(timeout)
            item, self._item = self._item, None
            skipped = list(self._skipped)
            self._skipped.clear()
            return item, skipped


class DefinitionRefused(ValueError):
    """A set_constraint definition that cannot be made; the message says why, in one line."""


@dataclass
class PreparedDefinition:
    """A service definition checked and persisted, waiting for the processing thread: its own
    tracker, initialized on the frame the polygon was drawn on."""
    polygon: np.ndarray
    stamp: rospy.Time  #: of the frame it was drawn on
    via_keyframe: bool  #: drawn on an older keyframe: re-found by re-initialization, not tracked
    tracker: object  #: a Tracker
    result: object  #: the TrackResult of its init()
    size: tuple  #: (width, height)


def drawn_message(stamp, newest, history, keyframes):
    """The kept image a polygon of ``stamp`` was drawn on, and whether it is a keyframe standing
    for it (within KEYFRAME_PERIOD); the newest image for no stamp.  Raises DefinitionRefused for a
    stamp newer than the newest image (``newest``) or one no longer kept."""
    if stamp is None:
        if not history:
            raise DefinitionRefused("no image received yet: the polygon cannot be checked")
        return history[-1][1], False
    if newest is not None and stamp > newest:
        # a polygon is drawn on an image the surgeon saw: one the node has received
        raise DefinitionRefused(f"stamp {stamp.to_sec():.6f} is newer than the newest image "
                                f"({newest.to_sec():.6f})")
    exact = [m for s, m in history if s == stamp]
    if exact:
        return exact[-1], False
    near = min(((abs((s - stamp).to_sec()), i) for i, (s, _) in enumerate(keyframes)), default=None)
    if near is not None and near[0] <= KEYFRAME_PERIOD:
        return keyframes[near[1]][1], True
    raise DefinitionRefused(f"unknown stamp {stamp.to_sec():.6f}: not among the frames of the last "
                            f"{KEYFRAMES * KEYFRAME_PERIOD:.0f} s")


class TrackerNode:
    def __init__(self):
        self.config = config_from_params()
        self.tracker = None  # made by start()
        self.bridge = CvBridge()
        self.lock = threading.Lock()  # guards the tracker against service calls
        self.history_lock = threading.Lock()  # guards the received-image history
        self.pending_polygon = None  # (polygon, stamp or None, source) to apply on the next frame
        self.pending_restore = None  # a persisted definition to restore on the next frame
        self.pending_prepared = None  # a PreparedDefinition from the service, for the next frame
        self.define_lock = threading.Lock()  # one service definition at a time
        # every received image (not only the processed ones: the mailbox drops some), as messages,
        # decoded only when a polygon was drawn on one of them
        self.history = deque(maxlen=FRAME_HISTORY)  # (stamp, Image message)
        self.keyframes = deque(maxlen=KEYFRAMES)  # (stamp, Image message), one a second
        self.first_image_stamp = None  # of the first image received: ~initial_polygon is drawn on it
        self.defined = False
        self.size = None
        self.new_size, self.new_size_count = None, 0
        self.counts = {"received": 0, "processed": 0, "bad_image": 0, "size_change": 0,
                       "time_jump": 0, "state_error": 0, "dropped_in_transport": 0}
        self.last_error = ""
        self.last_ms = float("nan")
        self.last_frame_id = ""

        self.pub_constraint = rospy.Publisher("~constraint", ActiveConstraint, queue_size=10)
        self.pub_polygon = rospy.Publisher("~polygon", PolygonStamped, queue_size=10)
        self.pub_overlay = rospy.Publisher("~overlay", Image, queue_size=1)
        self.pub_diag = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=10)
        self.last_stamp = None  # of the last received image, to see time jump back
        self.seq_gaps = SeqGaps()  # its header.seq per publisher, to count the frames lost on the way
        # time jumps back seen by the subscriber, and the count the last processed image came with
        self.timeline, self.processed_timeline = 0, None

        self.session = str(rospy.get_param("/run_id", ""))
        self.store = ConstraintStore(rospy.get_param("~state_dir", "") or default_state_dir(),
                                     rospy.get_name(), MAX_VERTICES)
        self.restore_mode = str(rospy.get_param("~restore", "session"))
        if self.restore_mode not in RESTORE_MODES:
            raise ValueError(f"~restore must be one of {', '.join(RESTORE_MODES)}, not {self.restore_mode!r}")
        self.save_lock, self.save_seq = threading.Lock(), 0
        self.saved = self.restored_definition()
        self.pending_restore = self.saved
        initial = rospy.get_param("~initial_polygon", "")
        if initial and self.saved is None:
            try:
                poly = load_polygon_param(initial, float(rospy.get_param("~initial_polygon_scale", 1.0)))
                self.pending_polygon = (poly, None, "initial_polygon")
            except (OSError, ValueError, KeyError, TypeError) as exc:
                rospy.logerr("softtrack: ~initial_polygon unusable (%s); waiting for set_constraint", exc)
        # the services only once the persisted definition is queued: a call wins over it
        rospy.Service("~set_constraint", BoundedSetConstraint, self.on_set_constraint)
        rospy.Service("~force_reinit", Trigger, self.on_force_reinit)
        self.mailbox = Mailbox()
        self.reinit_pacing = ReinitPacing(number_param("~yield_to_reinit", 1.0, float, 0.0))
        # watchdog (wall clock: a paused bag stops ROS time): no image for 2.5 frame periods (at
        # least ~watchdog_min_timeout) and the constraint is declared lost, again every
        # WATCHDOG_REPEAT while no image comes, also when none ever came (a restarted node)
        self.watchdog_min_timeout = float(rospy.get_param("~watchdog_min_timeout", 0.1))
        self.last_image_wall = None
        self.started_wall = time.monotonic()
        self.frame_period = deque(maxlen=25)
        self.watchdog_fired = None  # when it last published, while the input is stopped
        start_periodic("softtrack: watchdog", 0.02, self.watchdog)

    def start(self):
        """The tracker itself, then the input: the services and the watchdog already run."""
        global FrameError, Tracker
        from softtrack.tracker import FrameError, Tracker, warm_up

        start_heap_trim(number_param("~heap_trim_period", 10.0))
        start_memory_report(str(rospy.get_param("~memory_report", "")),
                            number_param("~memory_report_period", 60.0, float, 1.0))
        if rospy.get_param("~warm_up", True):
            # before the first real frame, not on it: see softtrack.tracker.warm_up
            size = rospy.get_param("~warm_up_size", [640, 360])  # warm_up refuses a bad one (ValueError)
            rospy.loginfo("softtrack: tracker warmed up in %.2f s", warm_up(self.config, size))
        self.tracker = Tracker(self.config)
        rospy.on_shutdown(lambda: self.tracker.close())  # the one in use then (a definition replaces it)
        self.worker = threading.Thread(target=self.loop, name="softtrack-tracker", daemon=True)
        self.worker.start()
        start_periodic("softtrack: diagnostics", 1.0, self.publish_diagnostics)
        # the mailbox does the latest-wins dropping (each image it replaces is answered "dropped");
        # rospy's own queue only has to hold the images that come while on_image waits for the GIL
        # (the processing thread's Python code): with a queue of one those were lost unanswered
        # (10 of 200 frames of bag_command.test's 1x bag once, and 16 % of the soak's images under
        # load, docs/soak.md). on_image only files the image, so a queue of a few adds no latency.
        self.sub = rospy.Subscriber("image", Image, self.on_image, queue_size=IMAGE_QUEUE,
                                    buff_size=2 ** 24, tcp_nodelay=True)

    # ------------------------------------------------------------------ services
    def on_set_constraint(self, req):
        """Answers success only once the definition is durable: checked as the tracker checks it
        (a refusal keeps the AC in use) and written to ~state_dir, fsynced (a crash right after the
        answer restores it).  Frames are tracked meanwhile: the work is done in this thread, and
        the processing thread takes the prepared tracker on its next frame."""
        if req.vertices_given > MAX_VERTICES:  # its vertices were not even read
            return SetConstraintResponse(False, f"polygon has {req.vertices_given} vertices; at most {MAX_VERTICES}")
        pts = [(p.x, p.y) for p in req.polygon]
        with self.define_lock:  # the definition persisted last is the one applied last
            try:
                prepared = self.prepare_definition(pts, None if req.stamp.is_zero() else req.stamp)
            except DefinitionRefused as exc:
                return SetConstraintResponse(False, str(exc))
            with self.lock:
                replaced, self.pending_prepared = self.pending_prepared, prepared
                self.pending_polygon = None  # the surgeon's new polygon replaces a queued one
                self.pending_restore = None  # and the persisted one
            if replaced is not None:
                replaced.tracker.close()
        return SetConstraintResponse(True, f"active constraint of {len(prepared.polygon)} vertices accepted")

    def prepare_definition(self, pts, stamp) -> PreparedDefinition:
        """Everything that can refuse a service definition, cheap checks first: the stamp, the
        polygon, the tracker's own initialization on the frame it was drawn on (e.g. too few
        trackable points inside), then the write to ~state_dir.  Raises DefinitionRefused."""
        t0 = time.monotonic()
        size = self.size
        if size is None:
            raise DefinitionRefused("no image received yet: the polygon cannot be checked")
        with self.history_lock:
            history, keyframes, newest = list(self.history), list(self.keyframes), self.last_stamp
        msg, via_keyframe = drawn_message(stamp, newest, history, keyframes)
        try:
            poly = validate_polygon(pts, size, MAX_VERTICES)
        except PolygonError as exc:
            raise DefinitionRefused(str(exc)) from None
        drawn = self.decoded(msg, size)
        if drawn is None:
            raise DefinitionRefused("the image the polygon was drawn on is unusable (another size or "
                                    "a bad encoding)")
        tracker = Tracker(self.config)
        try:
            result = tracker.init(drawn, poly)
            t_checked = time.monotonic()
            path = self.persist_now(poly, drawn, "service")
        except (PolygonError, FrameError) as exc:
            tracker.close()
            raise DefinitionRefused(str(exc)) from None
        except OSError as exc:
            tracker.close()
            raise DefinitionRefused(f"not persisted in {self.store.directory} ({exc}); the active "
                                    f"constraint in use is kept") from None
        rospy.loginfo("softtrack: active constraint persisted in %s (checked in %.0f ms, written in %.0f ms)",
                      path, (t_checked - t0) * 1e3, (time.monotonic() - t_checked) * 1e3)
        return PreparedDefinition(poly, msg.header.stamp, via_keyframe, tracker, result, size)

    def on_force_reinit(self, _req):
        with self.lock:
            if not self.defined:
                return TriggerResponse(False, "no active constraint defined yet")
            self.tracker.force_reinit()
        return TriggerResponse(True, "re-initialization requested")

    # ------------------------------------------------------------------ processing
    def on_image(self, msg):
        with self.history_lock:
            stamp = msg.header.stamp
            if self.last_stamp is not None and stamp < self.last_stamp:
                # the kept frames belong to another timeline: a polygon's stamp could name the
                # wrong one, and tracking from them across the cut makes no sense
                rospy.logwarn_throttle(2.0, "softtrack: image stamp went back by %.3f s (bag loop or "
                                       "time reset): kept frames dropped, re-initializing",
                                       (self.last_stamp - stamp).to_sec())
                self.history.clear()
                self.keyframes.clear()
                self.timeline += 1
            self.last_stamp = stamp
            # roscpp numbers each message it publishes: a gap is frames lost before this callback
            # (rospy's queue of one, the publisher's queue), which nothing else would count; per
            # publisher, as each numbers its own
            self.counts["dropped_in_transport"] += self.seq_gaps.add(publisher_of(msg), msg.header.seq)
            # the watchdog watches arrivals: a frame that takes long to process is not "no image"
            now = time.monotonic()
            if self.last_image_wall is not None:
                # every interval, also one the watchdog fired in: a stream slower than the first
                # guess (0.1 s) must be learned, and the median ignores the odd pause
                self.frame_period.append(now - self.last_image_wall)
            self.last_image_wall = now
            self.watchdog_fired = None
            self.history.append((stamp, msg))
            if self.first_image_stamp is None:
                self.first_image_stamp = stamp
            if not self.keyframes or (stamp - self.keyframes[-1][0]).to_sec() >= KEYFRAME_PERIOD \
                    or stamp < self.keyframes[-1][0]:
                self.keyframes.append((stamp, msg))
            timeline = self.timeline
        # with its timeline: the processing thread cuts the tracker before the first image it takes
        # of a new timeline (this one or a later one, when this is dropped), not before whichever
        # image it happens to take after the subscriber saw the jump
        self.mailbox.put((msg, timeline))

    def loop(self):
        frozen = False
        while not rospy.is_shutdown():
            item, skipped = self.mailbox.take(0.5)
            for old, _ in skipped:
                # an image the tracker had no time for is answered all the same, as no AC: whoever
                # waits for that image's constraint learns that none is claimed for it; before the
                # newer image's answer, so that answers keep the images' order
                self.publish(old, None, "dropped")
            if item is None:
                continue
            msg, timeline = item
            t0 = time.monotonic()
            self.reinit_pacing.frame_taken(self.mailbox.dropped)
            try:
                self.process(msg, timeline)
            except Exception as exc:  # the node must outlive anything one image can do
                self.count_error("bad_image", f"processing failed: {exc!r}")
            wait = self.reinit_pacing.wait_after(time.monotonic() - t0, self.tracker.reinit_running)
            if wait > 0:
                time.sleep(wait)
            if not frozen and self.counts["processed"] >= 50:
                # A full garbage collection walks every object of rospy, OpenCV, scikit-*: ~120k
                # of them, 40-170 ms in which no frame is processed. Once warm (the worker has
                # imported what it needs), everything alive is moved out of the collector's sight
                # (no collect() first: that would be the very pause avoided).
                gc.freeze()
                frozen = True

    def count_error(self, key, reason):
        self.counts[key] += 1
        self.last_error = reason
        rospy.logerr_throttle(2.0, "softtrack tracker: image skipped: " + reason)

    def to_bgr(self, msg) -> Optional[np.ndarray]:
        import cv2

        if msg.width == 0 or msg.height == 0:
            self.count_error("bad_image", f"zero-size image {msg.width}x{msg.height}")
            return None
        if msg.encoding not in ENCODINGS:
            self.count_error("bad_image", f"unsupported encoding '{msg.encoding}' "
                                          f"(colour needed: {', '.join(ENCODINGS)})")
            return None
        channels = 4 if msg.encoding.endswith("a8") else 3
        if msg.step < msg.width * channels or len(msg.data) < msg.step * msg.height:
            self.count_error("bad_image", f"image data ({len(msg.data)} bytes, step {msg.step}) does "
                                          f"not match {msg.width}x{msg.height} {msg.encoding}")
            return None
        try:
            img = self.bridge.imgmsg_to_cv2(msg, desired_encoding="passthrough")
        except (CvBridgeError, TypeError, ValueError) as exc:
            self.count_error("bad_image", f"cv_bridge: {exc}")
            return None
        conv = ENCODINGS[msg.encoding]
        return np.ascontiguousarray(img) if conv is None else cv2.cvtColor(img, getattr(cv2, "COLOR_" + conv))

    def watchdog_timeout(self) -> float:
        period = float(np.median(self.frame_period)) if self.frame_period else 0.04
        return max(self.watchdog_min_timeout, 2.5 * period)

    def watchdog(self):
        """Publishes an invalid ActiveConstraint (phase "lost") once the input has stopped, and
        again every WATCHDOG_REPEAT while it stays stopped."""
        last = self.last_image_wall if self.last_image_wall is not None else self.started_wall
        now = time.monotonic()
        if now - last < self.watchdog_timeout() or (
                self.watchdog_fired is not None and now - self.watchdog_fired < WATCHDOG_REPEAT):
            return
        self.watchdog_fired = now
        out = ActiveConstraint()
        out.header.stamp = rospy.Time.now()
        out.header.frame_id = self.last_frame_id
        out.phase, out.valid = "lost", False
        out.reliability = out.tracker_reliability = out.occluded_fraction = float("nan")
        out.image_width, out.image_height = self.size or (0, 0)
        self.pub_constraint.publish(out)
        rospy.logwarn_throttle(5.0, "softtrack: no image for %.2f s: constraint marked lost",
                               time.monotonic() - last)

    def process(self, msg, timeline: int = 0):
        """Tracks the AC into one image; ``timeline`` counts the time jumps back seen up to that
        image (on_image): when it differs from the last processed image's, the tracker is cut."""
        self.last_frame_id = strip_frame_id(msg.header.frame_id)
        self.counts["received"] += 1
        frame = self.to_bgr(msg)
        if frame is None:
            self.publish(msg, None, "dropped")  # answered all the same: no AC claimed for it
            return
        size = (frame.shape[1], frame.shape[0])
        with self.lock:
            if self.size is not None and size != self.size and self.defined:
                if not self.handle_size_change(size):
                    self.publish(msg, None, "dropped")
                    return
            self.size = size
            pending, self.pending_polygon = self.pending_polygon, None
            if pending is not None and pending[1] is None and pending[2] == "initial_polygon":
                # drawn on the first image received (a bag's first image: dvrk.launch holds the bag
                # until this node listens), placed there even if the tracker was busy when it came
                pending = (pending[0], self.first_image_stamp, pending[2])
            restore, self.pending_restore = (self.pending_restore, None) if pending is None else (None, None)
            jumped = self.processed_timeline is not None and timeline != self.processed_timeline
            self.processed_timeline = timeline
            prepared, self.pending_prepared = self.pending_prepared, None
            if prepared is not None and prepared.size != size:
                prepared.tracker.close()
                prepared = None
                rospy.logerr("softtrack: the image size changed since set_constraint: that definition "
                             "is dropped (a restart would restore it rescaled)")
            try:
                if prepared is not None:
                    result = self.adopt(prepared, msg, frame, jumped)
                elif pending is not None:
                    result = self.define(pending, msg, frame)
                    if result is None:
                        return
                elif restore is not None and self.restore(restore, frame):
                    result = self.tracker.update(frame)
                elif not self.defined:
                    self.publish(msg, None, "waiting")
                    return
                else:
                    if jumped:
                        self.counts["time_jump"] += 1
                        self.tracker.cut()  # re-found from the model buffer, not tracked or followed
                    result = self.tracker.update(frame)
            except FrameError as exc:
                self.count_error("bad_image", str(exc))
                return
            except PolygonError as exc:
                rospy.logerr("softtrack: active constraint refused: %s", exc)
                self.defined = False
                return
        self.counts["processed"] += 1
        self.last_ms = result.ms
        self.publish(msg, result, result.phase)
        if self.pub_overlay.get_num_connections() > 0:
            img = draw_overlay(frame, result, self.config, hz=1000.0 / max(result.ms, 1e-3),
                               last_reinit_reliability=getattr(self.tracker.last_reinit, "reliability", None))
            out = self.bridge.cv2_to_imgmsg(img, encoding="bgr8")
            out.header = msg.header
            out.header.frame_id = strip_frame_id(msg.header.frame_id)
            self.pub_overlay.publish(out)

    def decoded(self, msg, size):
        """The BGR frame of a kept message, if it is still usable (same size, good encoding)."""
        frame = self.to_bgr(msg)
        return frame if frame is not None and (frame.shape[1], frame.shape[0]) == size else None

    def define(self, pending, current_msg, current_frame):
        """Starts tracking a new AC on the frame it was drawn on, then brings it to the current one:
        by tracking through the frames since, or, from an older keyframe, by re-initialization
        (the drawn frame is the surgeon's template).  The definition is persisted.  When the drawn
        frame is no longer kept (a time jump emptied the history), nothing is defined and None is
        returned: the polygon placed on another frame would claim tissue it was not drawn on."""
        poly, stamp, source = pending
        size = (current_frame.shape[1], current_frame.shape[0])
        current_stamp = current_msg.header.stamp
        if stamp is None or stamp == current_stamp:
            result = self.tracker.init(current_frame, poly)
            self.defined = True
            rospy.loginfo("softtrack: active constraint of %d vertices defined", len(poly))
            self.persist(poly, current_frame, source)
            return result
        with self.history_lock:
            history, keyframes = list(self.history), list(self.keyframes)
        try:
            drawn_msg, via_keyframe = drawn_message(stamp, current_stamp, history, keyframes)
            drawn = self.decoded(drawn_msg, size)
            if drawn is None:
                raise DefinitionRefused("the frame it was drawn on is no longer usable")
        except DefinitionRefused as exc:
            self.last_error = f"{source} not placed: {exc}"
            rospy.logerr("softtrack: %s; define the AC with set_constraint", self.last_error)
            self.publish(current_msg, None, "waiting")
            return None
        result = self.tracker.init(drawn, poly)
        if via_keyframe:
            self.tracker.force_reinit()
            rospy.loginfo("softtrack: active constraint of %d vertices defined on a frame %.1f s old; "
                          "re-finding it now", len(poly), (current_stamp - stamp).to_sec())
        else:
            for s, m in history:
                if stamp < s < current_stamp:
                    f = self.decoded(m, size)
                    if f is not None:
                        result = self.tracker.update(f)
            rospy.loginfo("softtrack: active constraint of %d vertices defined", len(poly))
        result = self.tracker.update(current_frame)
        self.defined = True
        self.persist(poly, drawn, source)
        return result

    def adopt(self, prepared: PreparedDefinition, current_msg, current_frame, jumped: bool):
        """Makes a service definition the AC: its tracker, initialized on the frame the polygon was
        drawn on, replaces the node's and is brought to the current frame, by tracking through the
        kept frames since, or by re-initialization (from an older keyframe, or across a time jump).
        It is already persisted."""
        old, self.tracker = self.tracker, prepared.tracker
        # closing joins its worker, which may be busy re-initializing: not on a frame's time
        threading.Thread(target=old.close, name="softtrack-close", daemon=True).start()
        current_stamp = current_msg.header.stamp
        with self.history_lock:
            kept = list(self.history)
        # tracked through every image since the drawn one, or not at all: the oldest kept image
        # newer than the drawn one means some in between are gone (a slow answer, a time jump)
        gap = not kept or kept[0][0] > prepared.stamp
        refind = prepared.via_keyframe or jumped or current_stamp < prepared.stamp
        if current_stamp == prepared.stamp and not jumped:
            result = prepared.result
        elif refind or gap:
            if jumped or current_stamp < prepared.stamp:
                self.tracker.cut()  # the drawn frame is of another timeline: nothing to follow from it
            else:
                self.tracker.force_reinit()
            result = self.tracker.update(current_frame)
        else:
            later = [m for s, m in kept if prepared.stamp < s < current_stamp]
            for m in later:
                f = self.decoded(m, prepared.size)
                if f is not None:
                    self.tracker.update(f)
            result = self.tracker.update(current_frame)
        self.defined = True
        rospy.loginfo("softtrack: active constraint of %d vertices defined on a frame %.2f s old%s",
                      len(prepared.polygon), (current_stamp - prepared.stamp).to_sec(),
                      "; re-finding it now" if refind or gap else "")
        return result

    # ------------------------------------------------------------------ persistence
    def restored_definition(self):
        """The persisted AC to restore at start-up, or None (a bad state file: one error line)."""
        if self.restore_mode == "never":
            return None
        try:
            saved = self.store.load()
        except StateError as exc:
            self.counts["state_error"] += 1
            self.last_error = str(exc)
            rospy.logerr("softtrack: persisted active constraint not restored: %s", exc)
            return None
        if saved is None:
            return None
        age = time.time() - saved.saved_at
        if self.restore_mode == "session" and (not self.session or saved.session != self.session):
            rospy.loginfo("softtrack: the persisted active constraint (%.0f s old) is from another ROS "
                          "session: not restored (~restore:=always would)", age)
            return None
        rospy.loginfo("softtrack: restoring the active constraint defined %.1f s ago (%d vertices on a "
                      "%dx%d frame, from %s); not valid until it is re-found", age, len(saved.polygon),
                      saved.size[0], saved.size[1], saved.source or "?")
        return saved

    def restore(self, saved, frame) -> bool:
        """Defines the persisted AC on the frame it was drawn on and starts re-finding it in
        ``frame`` (the first frame after a restart).  Returns False when it cannot be used."""
        try:
            drawn, poly = fit_to_size(saved, (frame.shape[1], frame.shape[0]))
            self.tracker.init(drawn, poly)
        except (StateError, PolygonError, FrameError) as exc:
            self.counts["state_error"] += 1
            self.last_error = f"persisted active constraint not restored: {exc}"
            rospy.logerr("softtrack: %s; waiting for set_constraint", self.last_error)
            return False
        # the drawn frame is of another time (before the restart): nothing is followed from it
        self.tracker.cut()
        self.defined = True
        rospy.loginfo("softtrack: persisted active constraint restored; re-finding it in the current view")
        return True

    def persist_now(self, poly, frame, source):
        """Writes the definition to ~state_dir before returning its path (files and directory
        fsynced, see ConstraintStore.save); a background write of an earlier definition not yet
        made is superseded.  Raises OSError."""
        with self.save_lock:
            self.save_seq += 1
            return self.store.save(np.array(poly, float), frame, self.session, source)

    def persist(self, poly, frame, source):
        """Writes the definition to ~state_dir in the background (the frame keeps its budget);
        of definitions made in quick succession the last one wins."""
        with self.save_lock:
            self.save_seq += 1
            seq = self.save_seq
        poly, frame = np.array(poly, float), frame.copy()

        def write():
            # PNG encoding and three fsyncs, right after a definition: at normal priority they
            # delayed the first frames' answers by 20-40 ms in 2 of 3 runs of make bench-pipeline
            lower_current_thread(PERSIST_NICE)
            with self.save_lock:
                if seq != self.save_seq:
                    return  # a newer definition is waiting to be written
                try:
                    path = self.store.save(poly, frame, self.session, source)
                except OSError as exc:
                    self.counts["state_error"] += 1
                    self.last_error = f"active constraint not persisted: {exc}"
                    rospy.logerr("softtrack: %s (a restart would not restore it)", self.last_error)
                    return
            rospy.loginfo("softtrack: active constraint persisted in %s", path)

        threading.Thread(target=write, name="softtrack-persist", daemon=True).start()

    def handle_size_change(self, size) -> bool:
        """Skips frames of a new size; after a second of them, follows the camera to the new size
        (the persisted definition rescaled and re-found).  Returns True when the frame may be processed."""
        self.count_error("size_change", f"image size changed from {self.size[0]}x{self.size[1]} to "
                                        f"{size[0]}x{size[1]}")
        if size != self.new_size:
            self.new_size, self.new_size_count = size, 0
        self.new_size_count += 1
        if self.new_size_count < 25:
            return False
        self.new_size = None
        # the AC's last place, rescaled onto a frame a second later, would claim tissue that moved
        # meanwhile: the definition the surgeon drew (persisted) is rescaled and re-found instead,
        # as after a restart, and the constraint is not valid until then
        try:
            saved = self.store.load()
        except StateError as exc:
            saved, reason = None, str(exc)
        else:
            reason = "no persisted definition"
        if saved is None:
            self.defined = False
            self.last_error = f"image size changed to {size[0]}x{size[1]}: the AC cannot be rescaled ({reason})"
            rospy.logerr("softtrack: %s; define it again with set_constraint", self.last_error)
            return True
        rospy.logwarn("softtrack: image size is now %dx%d; re-finding the AC defined at %dx%d", size[0],
                      size[1], saved.size[0], saved.size[1])
        self.pending_polygon, self.pending_restore = None, saved
        return True

    # ------------------------------------------------------------------ output
    def publish(self, msg, result, phase):
        out = ActiveConstraint()
        out.header.stamp = msg.header.stamp
        out.header.frame_id = strip_frame_id(msg.header.frame_id)
        out.phase = phase
        out.image_width, out.image_height = (self.size or (msg.width, msg.height))
        nan = float("nan")
        valid = result is not None and result.polygon is not None
        out.valid = valid
        if valid:
            out.polygon = [Point32(float(x), float(y), 0.0) for x, y in result.polygon]
            out.reliability = float(result.reliability)
            out.tracker_reliability = float(result.tracker_reliability)
            # None: instrument masking is off (thesis), nothing to say
            out.occluded_fraction = nan if result.occluded_fraction is None else float(result.occluded_fraction)
        else:
            out.reliability = out.tracker_reliability = out.occluded_fraction = nan
        if result is not None:
            out.live_trackers = int(result.trackers)
            out.reinit_count = int(result.reinit_count)
            out.processing_ms = float(result.ms)
        self.pub_constraint.publish(out)
        poly = PolygonStamped()
        poly.header = out.header
        poly.polygon.points = out.polygon
        self.pub_polygon.publish(poly)

    def publish_diagnostics(self, _event=None):
        st = DiagnosticStatus()
        st.name = rospy.get_name() + ": tracker"
        st.hardware_id = "softtrack"
        bad = self.counts["bad_image"] + self.counts["size_change"] + self.counts["state_error"]
        st.level = DiagnosticStatus.WARN if bad else DiagnosticStatus.OK
        st.message = self.last_error if bad else "ok"
        values = dict(self.counts, dropped=self.mailbox.dropped, waits_for_reinit=self.reinit_pacing.waits,
                      defined=self.defined,
                      phase=self.tracker.phase, last_ms=round(self.last_ms, 2)
                      if not math.isnan(self.last_ms) else "nan")
        st.values = [KeyValue(k, str(v)) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = rospy.Time.now()
        arr.status = [st]
        self.pub_diag.publish(arr)


def number_param(name: str, default, kind=float, minimum=None):
    """A numeric private parameter; ValueError naming it when it is not a number (>= ``minimum``
    when one is given)."""
    value = rospy.get_param(name, default)
    try:
        number = kind(value)
        if isinstance(value, bool) or (minimum is not None and not number >= minimum):
            raise ValueError
    except (TypeError, ValueError):
        at_least = f" >= {minimum}" if minimum is not None else ""
        raise ValueError(f"{name.lstrip('~')} must be a number{at_least}, not {value!r}") from None
    return number


def main():
    rospy.init_node("softtrack")
    import cv2

    try:
        # One OpenCV thread: on a loaded 2-core machine, OpenCV's parallel loops wait for their
        # slowest chunk, so a descheduled helper thread stalls the whole frame (tails of 50-80 ms
        # seen); the tracker's own background worker already gives it a second core.
        cv2.setNumThreads(number_param("~opencv_threads", 1, int, 1))
        # The processing thread spends its time in OpenCV calls, which release the GIL, and must
        # take it back after each one (~20 times a frame); while another Python thread (the
        # re-initialization worker, rospy's receivers) runs, each retake waits up to the switch
        # interval, 5 ms by default.
        sys.setswitchinterval(number_param("~gil_switch_interval", 0.001, float, 1e-6))
        TrackerNode().start()
    except ValueError as exc:  # a bad parameter: one clear line, not a traceback
        rospy.logfatal("softtrack: bad parameter: %s", exc)
        raise SystemExit(2)
    rospy.spin()
