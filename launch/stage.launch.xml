<?xml version="1.0"?>
<!-- The two axis nodes x and y and the stage node, with the installed parameters, for a full
     ROS 2 install:  ros2 launch piezoworm_ros stage.launch.xml [backend:=sim|device]
     (on a plain machine without launch: piezoworm up, with the option backend) -->
<launch>
  <arg name="backend" default="sim" description="axis backend: sim (simulated plant) or device"/>
  <arg name="config" default="$(find-pkg-share piezoworm_ros)/config/stage.yaml"
       description="parameters file, one section per node (x, y, stage)"/>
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
