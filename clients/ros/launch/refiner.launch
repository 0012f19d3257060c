<!-- The RICE refiner on a RealSense camera (realsense2_camera's rs_camera.launch with align_depth:=true):
     roslaunch rice_ros refiner.launch [camera:=camera] [target:=127.0.0.1:50051] [python:=/path/to/python]
     Publishes /rice_refiner/{labels,uncertainty,overlay,objects,stats}; serves /rice_refiner/refine_frame. -->
<launch>
  <arg name="camera" default="camera"/>
  <arg name="target" default="127.0.0.1:50051"/>
  <arg name="deadline_ms" default="2000"/>
  <arg name="use_initial" default="false"/>
  <arg name="initial_topic" default="/initial_segmentation"/>
  <!-- an interpreter with rice-client installed (a venv); ROS's Python packages are found on dist-packages -->
  <arg name="python" default="python3"/>
  <arg name="node_name" default="rice_refiner"/>

  <node pkg="rice_ros" type="refiner_node" name="$(arg node_name)" output="screen" launch-prefix="$(arg python)"
        required="false" respawn="true" respawn_delay="2">
    <remap from="rgb" to="/$(arg camera)/color/image_raw"/>
    <remap from="depth" to="/$(arg camera)/aligned_depth_to_color/image_raw"/>
    <remap from="camera_info" to="/$(arg camera)/color/camera_info"/>
    <remap from="initial" to="$(arg initial_topic)"/>
    <param name="target" value="$(arg target)"/>
    <param name="deadline_ms" value="$(arg deadline_ms)"/>
    <param name="use_initial" value="$(arg use_initial)"/>
    <param name="seed" value="0"/>
    <param name="segmenter" value="auto"/>
    <param name="sync" value="approximate"/>
    <param name="slop" value="0.05"/>
    <param name="retry_max_s" value="5.0"/>
    <!-- the tree and budget; any of rice_client.TREE_FIELDS and max_nodes, max_edges -->
    <rosparam param="tree">{iterations: 3, branch: 3, max_nodes: 350, max_edges: 1750}</rosparam>
  </node>
</launch>
