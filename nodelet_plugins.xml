<library path="lib/libsofttrack_nodelets">
  <class name="softtrack/DenseCloudNodelet" type="softtrack::DenseCloudNodelet"
         base_class_type="nodelet::Nodelet">
    <description>
      Stereo pair (raw or rectified) to an organized XYZRGB point cloud (points2) in the left optical
      frame, with the rectified left image at the cloud's resolution (left/image_rect_color).
    </description>
  </class>
</library>
