<library path="lib/libsofttrack_nodelets">
  <class name="softtrack/DenseCloudNodelet" type="softtrack::DenseCloudNodelet"
         base_class_type="nodelet::Nodelet">
    <description>
      Stereo pair (raw or rectified) to an organized XYZRGB point cloud (points2) in the left optical
      frame, with the rectified left image at the cloud's resolution (left/image_rect_color).
    </description>
  </class>
  <class name="softtrack/ConstraintCloudNodelet" type="softtrack::ConstraintCloudNodelet"
         base_class_type="nodelet::Nodelet">
    <description>
      The points of an organized cloud (points2) whose pixel lies inside the tracked active
      constraint (constraint): constraint_points, and the AC boundary on the surface as a marker.
    </description>
  </class>
</library>
