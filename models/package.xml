<?xml version="1.0"?>
<!-- Registers models/ as the ROS-style package "sono_drake", so scenario files and
     SDF includes can say package://sono_drake/iiwa7/iiwa7.sdf. -->
<package format="2">
  <name>sono_drake</name>
  <version>0.1.0</version>
  <description>Robot, probe and scene models of sono_drake.</description>
  <maintainer email="sono_drake@example.invalid">sono_drake</maintainer>
  <license>BSD-3-Clause</license>
</package>
