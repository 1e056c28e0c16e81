<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile for vpc_ros on one machine: shared memory with a
  256 MiB segment and a port queue of 8192 messages, UDPv4 kept for discovery
  and other hosts.  The default 512 KiB segment is smaller than one 640 x 480
  32FC1 depth image (1.2 MB), which then travels as UDP fragments and, best
  effort, mostly never arrives.  The segment holds what a writer has sent and a
  reader has not yet taken, the port queue what a reader has been sent: a reader
  that stalls (the bag recorder of vpc_demo, whose lockstep run publishes some
  1.5 MB of images every 10 ms) lost everything published meanwhile once either
  was full: with 16 MiB and the default 512 messages a stall of 0.4 s loses
  steps, with these sizes (and the recorder's reader depth of 1000) none
  (test_end_to_end, test_a_recorder_that_stalls_loses_nothing).
  Segments are mapped from /dev/shm and take memory only where written.
  Use:  export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>  (vpc_demo and the
  benchmarks set it for the nodes they start unless it is already set).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>vpc_ros_shm</transport_id>
      <type>SHM</type>
      <segment_size>268435456</segment_size>
      <port_queue_capacity>8192</port_queue_capacity>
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
