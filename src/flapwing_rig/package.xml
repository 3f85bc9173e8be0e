<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flapwing_rig</name>
  <version>0.1.0</version>
  <description>
    Bench side of flapwing: the rig device protocol and drivers (serial and a virtual rig behind a
    pseudo-terminal), the lifecycle rig node, and bag recording, playback and recovery on rosbags.
  </description>
  <maintainer email="flapwing@example.org">flapwing developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>flapwing_msgs</exec_depend>
  <exec_depend>flapwing_sim</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
