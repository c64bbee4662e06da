# Distance from one instrument tip to the active constraint's 3D points: what a constraint
# controller acts on. header.frame_id: the constraint points' (camera) frame; header.stamp: the
# time of the tip pose used.
Header header
string tool_frame

uint8 UNKNOWN=0   # no fresh valid constraint, or no pose for the tip: never treat as safe
uint8 OK=1
uint8 WARN=2
uint8 STOP=3
uint8 level
string level_name
string reason            # why UNKNOWN (empty otherwise)

float64 distance         # m, tip to the closest constraint point; NaN when UNKNOWN
geometry_msgs/Point tip            # the tip, in header.frame_id
geometry_msgs/Point closest_point  # the closest constraint point
geometry_msgs/Vector3 direction    # unit vector from closest_point towards the tip (push away along it)
time constraint_stamp    # stamp of the constraint points used
float32 constraint_age   # s, at header.stamp
uint32 constraint_points
