"""ROS 1 adapters around the tracker core (the only part of softtrack that imports rospy)."""
