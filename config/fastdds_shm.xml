<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile for vpc_ros on one machine: shared memory with a
  16 MiB segment (the default 512 KiB is smaller than one 640 x 480 32FC1 depth
  image, 1.2 MB, which then travels as UDP fragments and, best effort, mostly
  never arrives), UDPv4 kept for discovery and other hosts.
  Use:  export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>  (vpc_demo and the
  benchmarks set it for the nodes they start unless it is already set).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>vpc_ros_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>vpc_ros_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="vpc_ros_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>vpc_ros_shm</transport_id>
        <transport_id>vpc_ros_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
