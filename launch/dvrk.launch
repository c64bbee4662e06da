<!-- softtrack on a dVRK stereo endoscope (live, or a recorded bag with bag:=/path/to.bag).

     Inputs: /$(arg stereo_rig_name)/{left,right}/{image_raw,camera_info}.
     Outputs: /$(arg stereo_rig_name)/points2 (dense cloud), /$(arg stereo_rig_name)/left/image_rect_color,
              /softtrack/constraint, /softtrack/polygon, /softtrack/overlay,
              /softtrack/constraint_points, /softtrack/constraint_marker,
              /softtrack/tool_distance, /softtrack/tool_distance_markers. -->
<launch>
  <arg name="stereo_rig_name" default="jhu_daVinci" doc="the dVRK camera namespace: inputs /NAME/{left,right}/{image_raw,camera_info}"/>
  <arg name="rviz" default="true" doc="start rviz with rviz/softtrack.rviz"/>
  <arg name="initial_polygon" default="" doc="a polygon.json path, or an inline [[x, y], ...] list, in pixels of the full-resolution left image"/>
  <arg name="bag" default="" doc="a recorded bag to play instead of live cameras (played with --clock; use_sim_time is set)"/>
  <arg name="bag_rate" default="1.0" doc="rosbag play --rate"/>
  <arg name="bag_args" default="" doc="more rosbag play arguments (e.g. --loop)"/>
  <arg name="bag_gate_timeout" default="120" doc="how long (s) the bag is held for the pipeline to be ready before the gate gives up (one error line)"/>
  <arg name="rectified" default="false" doc="true when the images are already rectified (softtrack's simulator bags are)"/>
  <arg name="downsampling_factor" default="2" doc="the cloud, the rectified image and so the tracker work at 1/downsampling_factor resolution"/>
  <arg name="mode" default="realtime" doc="tracker preset: realtime or thesis"/>
  <arg name="camera_frame" default="left_frame" doc="rviz's fixed frame: the left camera's optical frame, as in camera_info (without a leading '/')"/>
  <arg name="rviz_args" default="" doc="more rviz arguments (e.g. --opengl 210 under Xvfb)"/>
  <arg name="rviz_launch_prefix" default="" doc="a command rviz runs under, e.g. one that sets DISPLAY (the rostests' on_test_display.sh)"/>
  <arg name="respawn" default="true" doc="killed nodes come back (the nodelets reload into a respawned manager once their bond to the dead one times out, ~4 s); the tracker node restores its persisted AC from state_dir"/>
  <arg name="state_dir" default="" doc="where the tracker node persists the AC definition ('' = $ROS_HOME/softtrack)"/>
  <arg name="restore" default="session" doc="which persisted AC a starting tracker node restores: session (same roscore's run_id), always, never"/>
  <arg name="tool_frames" default="[psm1_tool_tip, psm2_tool_tip]" doc="instrument tips (tf frames) whose distance to the constraint is published"/>
  <arg name="warn_distance" default="0.015" doc="tool distance (m) at or below which a tip is WARN"/>
  <arg name="stop_distance" default="0.006" doc="tool distance (m) at or below which a tip is STOP"/>
  <arg name="tool_distance" default="true" doc="start the tool-distance node"/>
  <arg name="matching_threads" default="2" doc="the stereo matcher's threads (lower priority than the tracker: they split the image in stripes)"/>
  <arg name="opencv_threads" default="0" doc="OpenCV's own thread pool in the matcher's process (0 = 1 thread when matching_threads &gt; 1)"/>
  <arg name="matching_process" default="true" doc="stereo matching in a child process of the manager, in a scheduling group of its own (true: the tracker's latency does not pay for matching), or in the manager's process (false: more clouds when the cores are contended): see docs/ros.md, &quot;Latency and overload&quot;"/>
  <arg name="matching_nice" default="10" doc="how far matching yields to the tracker (0-19): the nice of the child's scheduling group, or of the matching thread in the manager"/>
  <arg name="sync_lower_bound" default="0.02" doc="the shortest interval between two frames of one camera that ApproximateTime may assume (s): 0.02 suits cameras up to 50 Hz; faster input (the soak's 2x-overload run) needs less"/>
  <arg name="max_stamp_difference" default="0.02" doc="the most the four stamps of a stereo set may differ (s): the dVRK stamps its cameras apart by a few ms; it must stay below one frame period, or a lost image is replaced by its neighbour"/>
  <arg name="memory_report_dir" default="" doc="diagnosis of memory over hours: a folder where the Python nodes append tracemalloc reports every memory_report_period s ('' = off: tracing slows every allocation)"/>
  <arg name="memory_report_period" default="60.0" doc="seconds between two tracemalloc reports (with memory_report_dir)"/>

  <param name="use_sim_time" value="true" if="$(eval bag != '')"/>
  <!-- the bag starts paused and bag_gate resumes it once the tracker node (warm) and the dense cloud
       are connected to their inputs: initial_polygon, drawn on the bag's first image, is placed on
       that image (played while the nodes started, its first ~40 frames went unseen) -->
  <node pkg="rosbag" type="play" name="bag_player" if="$(eval bag != '')" required="false"
        args="--clock --quiet --pause --rate $(arg bag_rate) $(arg bag_args) $(arg bag)"/>
  <node pkg="softtrack" type="bag_gate" name="bag_gate" if="$(eval bag != '')" output="screen">
    <param name="player" value="/bag_player"/>
    <param name="stereo_rig_name" value="$(arg stereo_rig_name)"/>
    <param name="timeout" value="$(arg bag_gate_timeout)"/>
  </node>

  <group ns="$(arg stereo_rig_name)">
    <node pkg="nodelet" type="nodelet" name="softtrack_manager" args="manager" output="screen"
          respawn="$(arg respawn)">
      <!-- as for the tracker node: the manager's callback, matcher and stripe threads each got an
           arena, and its RSS floor crept up 3-6 % an hour with 2.7 MB images freed across threads -->
      <env name="MALLOC_ARENA_MAX" value="2"/>
    </node>
    <node pkg="nodelet" type="nodelet" name="dense_cloud" output="screen" respawn="$(arg respawn)"
          args="load softtrack/DenseCloudNodelet softtrack_manager">
      <param name="rectified" value="$(arg rectified)"/>
      <param name="downsampling_factor" value="$(arg downsampling_factor)"/>
      <param name="opencv_threads" value="$(arg opencv_threads)"/>
      <param name="matching_threads" value="$(arg matching_threads)"/>
      <param name="matching_process" value="$(arg matching_process)"/>
      <param name="matching_nice" value="$(arg matching_nice)"/>
      <param name="inter_message_lower_bound" value="$(arg sync_lower_bound)"/>
      <param name="max_stamp_difference" value="$(arg max_stamp_difference)"/>
    </node>
    <node pkg="nodelet" type="nodelet" name="constraint_cloud" output="screen" respawn="$(arg respawn)"
          args="load softtrack/ConstraintCloudNodelet softtrack_manager">
      <remap from="constraint" to="/softtrack/constraint"/>
      <remap from="constraint_points" to="/softtrack/constraint_points"/>
      <remap from="constraint_marker" to="/softtrack/constraint_marker"/>
    </node>
  </group>

  <node pkg="softtrack" type="tracker_node" name="softtrack" output="screen" respawn="$(arg respawn)">
    <remap from="image" to="/$(arg stereo_rig_name)/left/image_rect_color"/>
    <!-- two malloc arenas instead of one per thread (up to 16 here): buffers freed in one thread's
         arena are not reused by another's, and the node's RSS crept up 7-9 % in the hour-long soak -->
    <env name="MALLOC_ARENA_MAX" value="2"/>
    <param name="mode" value="$(arg mode)"/>
    <!-- the tracker works at half the camera's resolution (its parameters are the thesis's, for
         640x360): its input is already reduced by the dense cloud's downsampling_factor, so it
         processes a half-resolution image as it comes and halves a full-resolution one (factor 1) -->
    <param name="scale" value="$(eval 1.0 if float(arg('downsampling_factor')) >= 2 else 0.5 * float(arg('downsampling_factor')))"/>
    <param name="initial_polygon" value="$(arg initial_polygon)"/>
    <param name="initial_polygon_scale" value="$(eval 1.0 / float(arg('downsampling_factor')))"/>
    <param name="state_dir" value="$(arg state_dir)"/>
    <param name="restore" value="$(arg restore)"/>
    <param name="memory_report" value="$(arg memory_report_dir)/softtrack.txt" if="$(eval memory_report_dir != '')"/>
    <param name="memory_report_period" value="$(arg memory_report_period)"/>
  </node>

  <node pkg="softtrack" type="tool_distance_node" name="softtrack_tool_distance" output="screen"
        respawn="$(arg respawn)" if="$(arg tool_distance)">
    <rosparam param="tool_frames" subst_value="true">$(arg tool_frames)</rosparam>
    <env name="MALLOC_ARENA_MAX" value="2"/>  <!-- as for the tracker node -->
    <param name="warn_distance" value="$(arg warn_distance)"/>
    <param name="stop_distance" value="$(arg stop_distance)"/>
    <param name="memory_report" value="$(arg memory_report_dir)/softtrack_tool_distance.txt"
           if="$(eval memory_report_dir != '')"/>
    <param name="memory_report_period" value="$(arg memory_report_period)"/>
  </node>

  <node pkg="rviz" type="rviz" name="rviz" if="$(arg rviz)" launch-prefix="$(arg rviz_launch_prefix)"
        args="-d $(find softtrack)/rviz/softtrack.rviz -f $(arg camera_frame) $(arg rviz_args)"/>
</launch>
