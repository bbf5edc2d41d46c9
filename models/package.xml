<?xml version="1.0"?>
<package format="2">
  <name>mulsa_drake_models</name>
  <version>0.1.0</version>
  <description>Models for mulsa_drake: Panda with GelSight fingertips, dense-packing and pouring scenes.</description>
  <maintainer email="mulsa@example.org">mulsa_drake</maintainer>
  <license>BSD-3-Clause</license>
</package>
