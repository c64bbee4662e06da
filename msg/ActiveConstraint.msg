# The active constraint (AC) tracked in one left endoscope image.
# header.stamp: the stamp of the image it was computed from.
# header.frame_id: the left camera's optical frame (leading '/' stripped).
Header header

# The AC polygon in that image's pixels (z = 0). Empty when valid is false.
geometry_msgs/Point32[] polygon

# "init", "tracking", "reinit" (re-initialization running), "waiting" (no AC defined yet),
# "dropped" (an image the tracker had no time for: answered, never valid),
# "lost" (input stopped or stale: published by the watchdog, stamped with the tracker's ROS time
# rather than an image's, so it may be older than the last image's stamp: it ends every constraint
# before it whatever its stamp).
string phase

# True only when a fresh AC is claimed for this very image. A controller must treat anything
# else as "no constraint known", never as "no constraint".
bool valid

float32 reliability           # reliability index of the last (re-)initialization, NaN if not valid
float32 tracker_reliability   # live trackers / trackers started, NaN if not valid
# share (0..1) of the AC that instruments cover, by softtrack's instrument mask; NaN if not valid
# or when instrument masking is off (thesis mode)
float32 occluded_fraction
uint32 live_trackers
uint32 reinit_count           # accepted re-initializations since the AC was defined
float32 processing_ms         # tracker time for this image
uint32 image_width            # size of the image the polygon refers to
uint32 image_height
