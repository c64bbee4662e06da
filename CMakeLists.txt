cmake_minimum_required(VERSION 3.10)
project(softtrack)

# Python: the tracker core (src/softtrack) and the thin ROS nodes around it.
# C++: where the big buffers are (stereo matching, point clouds), as nodelets.

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(catkin REQUIRED COMPONENTS
  roscpp rospy std_msgs std_srvs sensor_msgs geometry_msgs visualization_msgs diagnostic_msgs
  message_generation
)

catkin_python_setup()

# ---- messages and services (ROS integration) ---------------------------------------------------
# (added by the ROS-integration work)

catkin_package(
  CATKIN_DEPENDS roscpp rospy std_msgs std_srvs sensor_msgs geometry_msgs visualization_msgs
                 diagnostic_msgs message_runtime
)

# ---- C++ nodelets (dense stereo cloud, constraint cloud) ---------------------------------------
# (added by the dense-cloud work)

# ---- Python nodes and tools -----------------------------------------------------------------------
# catkin_install_python also writes devel-space relays whose interpreter is PYTHON_EXECUTABLE
# (the venv's python), so `rosrun softtrack <script>` sees the venv's numpy/OpenCV/scikit.
file(GLOB SOFTTRACK_SCRIPTS RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} scripts/*)
if(SOFTTRACK_SCRIPTS)
  catkin_install_python(PROGRAMS ${SOFTTRACK_SCRIPTS} DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
endif()

install(DIRECTORY launch rviz config DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})

# ---- tests ---------------------------------------------------------------------------------------
if(CATKIN_ENABLE_TESTING)
  find_package(rostest REQUIRED)
  # rostests and gtests are added next to the code they test.
endif()
