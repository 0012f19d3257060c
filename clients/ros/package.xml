<?xml version="1.0"?>
<package format="2">
  <name>rice_ros</name>
  <version>0.1.0</version>
  <description>ROS 1 node in front of the RICE instance-mask refinement service (gRPC, through rice-client)</description>
  <maintainer email="rice@example.invalid">RICE as a service</maintainer>
  <license>Apache-2.0</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>message_filters</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <!-- rice-client (pip install ./clients/python) is a Python dependency outside rosdep -->
</package>
