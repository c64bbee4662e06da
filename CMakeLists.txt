cmake_minimum_required(VERSION 3.10)
project(softtrack)

# Python: the tracker core (src/softtrack) and the thin ROS nodes around it.
# C++: where the big buffers are (stereo matching, point clouds), as nodelets.

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(catkin REQUIRED COMPONENTS
  roscpp rospy std_msgs std_srvs sensor_msgs geometry_msgs visualization_msgs diagnostic_msgs
  message_generation
  nodelet pluginlib cv_bridge image_transport image_geometry message_filters pcl_conversions
  dynamic_reconfigure diagnostic_updater stereo_msgs
)

catkin_python_setup()

# dynamic_reconfigure must be generated before catkin_package().
generate_dynamic_reconfigure_options(cfg/DenseCloud.cfg)

# ---- messages and services (ROS integration) ---------------------------------------------------
add_message_files(FILES ActiveConstraint.msg ToolDistance.msg)
add_service_files(FILES SetConstraint.srv)
generate_messages(DEPENDENCIES std_msgs geometry_msgs)

catkin_package(
  CATKIN_DEPENDS roscpp rospy std_msgs std_srvs sensor_msgs geometry_msgs visualization_msgs
                 diagnostic_msgs message_runtime
)

# ---- C++ nodelets (dense stereo cloud, constraint cloud) ---------------------------------------
# One library for every softtrack nodelet (nodelet_plugins.xml); the ROS-free stereo core
# (disparity_to_cloud) is its own small library so that gtests and tools link it without ROS.
find_package(OpenCV REQUIRED COMPONENTS core imgproc calib3d imgcodecs)
find_package(PCL 1.10 REQUIRED COMPONENTS common)
include_directories(include ${catkin_INCLUDE_DIRS} ${OpenCV_INCLUDE_DIRS})

add_library(softtrack_stereo_core src/nodelets/disparity_to_cloud.cpp)
target_link_libraries(softtrack_stereo_core ${OpenCV_LIBRARIES})

# The constraint cloud (the AC's points of the dense cloud) and its ROS-free selection core.
add_library(softtrack_polygon_select src/nodelets/polygon_select.cpp)
target_link_libraries(softtrack_polygon_select ${OpenCV_LIBRARIES})

# Checks of the dense cloud's input messages (camera_info, image layout), gtested without a master.
add_library(softtrack_input_checks src/nodelets/input_checks.cpp)
target_link_libraries(softtrack_input_checks ${catkin_LIBRARIES})

# Stereo matching in a child process with a scheduling group of its own (matching_process.h says
# why): the client and server library, and the child's executable.
add_library(softtrack_matching_process src/nodelets/matching_process.cpp)
target_link_libraries(softtrack_matching_process softtrack_stereo_core ${OpenCV_LIBRARIES} ${CMAKE_DL_LIBS})
add_executable(softtrack_stereo_matcher src/nodelets/stereo_matcher_main.cpp)
target_link_libraries(softtrack_stereo_matcher softtrack_matching_process ${OpenCV_LIBRARIES})

add_library(softtrack_nodelets src/nodelets/dense_cloud_nodelet.cpp src/nodelets/constraint_cloud_nodelet.cpp)
add_dependencies(softtrack_nodelets softtrack_stereo_matcher)
add_dependencies(softtrack_nodelets ${PROJECT_NAME}_gencfg ${PROJECT_NAME}_generate_messages_cpp
                 ${catkin_EXPORTED_TARGETS})
target_link_libraries(softtrack_nodelets softtrack_stereo_core softtrack_matching_process softtrack_polygon_select softtrack_input_checks ${catkin_LIBRARIES} ${OpenCV_LIBRARIES})

# Disparity/depth of one rectified pair through the same core (accuracy evaluation, docs/dense_cloud.md).
add_executable(softtrack_stereo_eval src/nodelets/stereo_eval_main.cpp)
target_link_libraries(softtrack_stereo_eval softtrack_stereo_core ${OpenCV_LIBRARIES})

# Per-frame cost of the constraint cloud (issue target: <= 5 ms at half resolution).
add_executable(softtrack_bench_constraint_cloud tools/bench_constraint_cloud.cpp)
target_link_libraries(softtrack_bench_constraint_cloud softtrack_polygon_select ${catkin_LIBRARIES})

install(TARGETS softtrack_stereo_core softtrack_matching_process softtrack_stereo_matcher softtrack_polygon_select
                softtrack_input_checks softtrack_nodelets softtrack_stereo_eval
  ARCHIVE DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  LIBRARY DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  RUNTIME DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
install(DIRECTORY include/softtrack DESTINATION ${CATKIN_PACKAGE_INCLUDE_DESTINATION})
install(FILES nodelet_plugins.xml DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})

# ---- Python nodes and tools -----------------------------------------------------------------------
# catkin_install_python also writes devel-space relays whose interpreter is PYTHON_EXECUTABLE
# (the venv's python), so `rosrun softtrack <script>` sees the venv's numpy/OpenCV/scikit.
file(GLOB SOFTTRACK_SCRIPTS RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} scripts/*)
if(SOFTTRACK_SCRIPTS)
  catkin_install_python(PROGRAMS ${SOFTTRACK_SCRIPTS} DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
endif()

install(DIRECTORY launch rviz DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})

# ---- tests ---------------------------------------------------------------------------------------
if(CATKIN_ENABLE_TESTING)
  find_package(rostest REQUIRED)
  # rostests and gtests are added next to the code they test.
  # Dense cloud: the stereo core against known geometry and the real SurgT pair; the nodelet on a
  # synthetic plane and on bad inputs (real master and nodelet manager).
  catkin_add_gtest(test_disparity_to_cloud test/cpp/test_disparity_to_cloud.cpp)
  target_include_directories(test_disparity_to_cloud PRIVATE ${PCL_INCLUDE_DIRS})
  target_link_libraries(test_disparity_to_cloud softtrack_stereo_core ${catkin_LIBRARIES} ${OpenCV_LIBRARIES})
  add_dependencies(test_disparity_to_cloud ${PROJECT_NAME}_gencfg)
  target_compile_definitions(test_disparity_to_cloud PRIVATE
                             SOFTTRACK_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  catkin_install_python(PROGRAMS test/rostest/dense_cloud_plane_test.py test/rostest/dense_cloud_sim_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/dense_cloud_plane.test DEPENDENCIES softtrack_nodelets)
  add_rostest(test/rostest/dense_cloud_exact.test DEPENDENCIES softtrack_nodelets)
  add_rostest(test/rostest/dense_cloud_sim.test DEPENDENCIES softtrack_nodelets)
  catkin_add_gtest(test_matching_process test/cpp/test_matching_process.cpp)
  target_link_libraries(test_matching_process softtrack_matching_process ${catkin_LIBRARIES} ${OpenCV_LIBRARIES})
  add_dependencies(test_matching_process softtrack_stereo_matcher)
  target_compile_definitions(test_matching_process PRIVATE
                             SOFTTRACK_MATCHER="$<TARGET_FILE:softtrack_stereo_matcher>")
  catkin_add_gtest(test_polygon_select test/cpp/test_polygon_select.cpp)
  target_link_libraries(test_polygon_select softtrack_polygon_select ${catkin_LIBRARIES})
  catkin_add_gtest(test_input_checks test/cpp/test_input_checks.cpp)
  target_link_libraries(test_input_checks softtrack_input_checks ${catkin_LIBRARIES})
  # Both nodelets in one manager: malformed input on every topic, stamps going back.
  catkin_install_python(PROGRAMS test/rostest/nodelet_faults_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/nodelet_faults.test DEPENDENCIES softtrack_nodelets ${PROJECT_NAME}_generate_messages)
  # Tracker node: real tissue under a known motion, services, malformed images.
  catkin_install_python(PROGRAMS test/rostest/tracker_node_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/tracker_node.test DEPENDENCIES ${PROJECT_NAME}_generate_messages)
  # Tracker node, both modes: no valid constraint on frames that show nothing (softtrack.visibility).
  catkin_install_python(PROGRAMS test/rostest/visibility_dark_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/visibility_dark.test DEPENDENCIES ${PROJECT_NAME}_generate_messages)
  # Replay of a simulator bag through dvrk.launch. The bag is made by the build, once.
  set(SOFTTRACK_TEST_SCENE ${CMAKE_CURRENT_BINARY_DIR}/test_scene_exp2)
  add_custom_command(OUTPUT ${SOFTTRACK_TEST_SCENE}/scene.bag
    COMMAND ${PYTHON_EXECUTABLE} -m softtrack simulate exp2 --frames 120 --seed 3 --bag
            --out ${SOFTTRACK_TEST_SCENE}
    WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
    COMMENT "softtrack simulate: the replay test's bag")
  add_custom_target(softtrack_test_bag DEPENDS ${SOFTTRACK_TEST_SCENE}/scene.bag)
  add_dependencies(tests softtrack_test_bag)
  catkin_install_python(PROGRAMS test/rostest/dvrk_replay_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/dvrk_replay.test
              ARGS bag:=${SOFTTRACK_TEST_SCENE}/scene.bag polygon:=${SOFTTRACK_TEST_SCENE}/polygon.json
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  # The README's bag command as typed (1x, no --delay) on a panning 1280x720 bag with dVRK topics.
  set(SOFTTRACK_TEST_SCENE_EXP1 ${CMAKE_CURRENT_BINARY_DIR}/test_scene_exp1)
  add_custom_command(OUTPUT ${SOFTTRACK_TEST_SCENE_EXP1}/scene.bag
    COMMAND ${PYTHON_EXECUTABLE} -m softtrack simulate exp1 --size 1280x720 --frames 200 --bag --quiet
            --out ${SOFTTRACK_TEST_SCENE_EXP1}
    WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
    COMMENT "softtrack simulate: the bag command test's bag")
  add_custom_target(softtrack_test_bag_exp1 DEPENDS ${SOFTTRACK_TEST_SCENE_EXP1}/scene.bag)
  add_dependencies(tests softtrack_test_bag_exp1)
  catkin_install_python(PROGRAMS test/rostest/bag_command_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/bag_command.test ARGS scene:=${SOFTTRACK_TEST_SCENE_EXP1}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag_exp1)
  catkin_install_python(PROGRAMS test/rostest/tool_distance_replay_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/tool_distance_replay.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  # The tool-distance node alone, driven by the test: late points and time going back; a fresh start.
  catkin_install_python(PROGRAMS test/rostest/tool_distance_stale_test.py test/rostest/tool_distance_start_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/tool_distance_stale.test DEPENDENCIES ${PROJECT_NAME}_generate_messages)
  add_rostest(test/rostest/tool_distance_start.test DEPENDENCIES ${PROJECT_NAME}_generate_messages)
  # The whole pipeline (dvrk.launch, no respawn) under random malformed input on every input topic.
  catkin_install_python(PROGRAMS test/rostest/fuzz_pipeline_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/fuzz_pipeline.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  # The nodelets on the test bag played with --loop (stamps and /clock jump back) and paused.
  catkin_install_python(PROGRAMS test/rostest/bag_loop_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/bag_loop.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  catkin_install_python(PROGRAMS test/rostest/rviz_screenshot_test.py test/rostest/xvfb_display.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/rviz_screenshot.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  catkin_install_python(PROGRAMS test/rostest/define_constraint_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/define_constraint.test DEPENDENCIES ${PROJECT_NAME}_generate_messages)
  # Restarts and time jumps: dvrk.launch on the exp2 bag in a loop; the tracker node and the nodelet
  # manager SIGKILLed and respawned, the AC restored from its persisted definition; a paused bag.
  catkin_install_python(PROGRAMS test/rostest/restart_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/restart.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  # A set_constraint answered success survives a SIGKILL 0-50 ms after the answer.
  catkin_install_python(PROGRAMS test/rostest/set_constraint_durable_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/set_constraint_durable.test DEPENDENCIES ${PROJECT_NAME}_generate_messages)
  catkin_install_python(PROGRAMS test/rostest/time_jump_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/time_jump.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  # Overload and the short soak of the whole pipeline, driven by softtrack.drivers.soak (`make soak`
  # is the hour-long one).
  catkin_install_python(PROGRAMS test/rostest/overload_test.py
                        DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
  add_rostest(test/rostest/overload.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
  add_rostest(test/rostest/soak_short.test ARGS scene:=${SOFTTRACK_TEST_SCENE}
              DEPENDENCIES softtrack_nodelets softtrack_test_bag)
endif()
