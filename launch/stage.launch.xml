<?xml version="1.0"?>
<!-- The two axis nodes x and y and the stage node, with the installed parameters, for a full
     ROS 2 install:  ros2 launch piezoworm_ros stage.launch.xml [backend:=sim|device]
     (on a plain machine without launch: piezoworm up, with the option backend) -->
<launch>
  <arg name="backend" default="sim" description="axis backend: sim (simulated plant) or device"/>
  <arg name="config" default="$(find-pkg-share piezoworm_ros)/config/stage.yaml"
       description="parameters file, one section per node (x, y, stage)"/>
  <!-- DDS on loopback UDP only, no shared memory (the package's Fast DDS profile), unless
       the environment names a profile or a discovery range of its own (docs/network.md) -->
  <set_env name="FASTRTPS_DEFAULT_PROFILES_FILE"
           value="$(env FASTRTPS_DEFAULT_PROFILES_FILE $(find-pkg-share piezoworm_ros)/config/fastdds_loopback.xml)"/>
  <set_env name="ROS_AUTOMATIC_DISCOVERY_RANGE"
           value="$(env ROS_AUTOMATIC_DISCOVERY_RANGE SYSTEM_DEFAULT)"/>
  <node pkg="piezoworm_ros" exec="axis_node" name="x" output="screen">
    <param from="$(var config)"/>
    <param name="backend" value="$(var backend)"/>
  </node>
  <node pkg="piezoworm_ros" exec="axis_node" name="y" output="screen">
    <param from="$(var config)"/>
    <param name="backend" value="$(var backend)"/>
  </node>
  <node pkg="piezoworm_ros" exec="stage_node" name="stage" output="screen">
    <param from="$(var config)"/>
  </node>
</launch>
