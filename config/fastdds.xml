<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS 2.14 (ROS 2 Jazzy) profile for the node's large messages (~/mesh is 1-3 MB for a
  30k-triangle surface, at 30 Hz). Without it a sample is cut into 64 kB UDP fragments and
  the loss of any one (default socket buffers) loses the whole marker.
  - shared memory between processes on one host, with a 16 MiB segment (the default 512 KiB is
    smaller than one mesh) and messages up to 4 MiB;
  - UDPv4 for other hosts (and discovery) with 8 MiB socket buffers. The kernel caps them at
    net.core.rmem_max / wmem_max: raise those too, e.g.
      sudo sysctl -w net.core.rmem_max=8388608 net.core.wmem_max=8388608
  Use it with: export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix tet_adaptive_ros)/share/tet_adaptive_ros/config/fastdds.xml
  (the launch file sets it for the node; set it in every process that subscribes, RViz included).
  Leave RMW_FASTRTPS_USE_QOS_FROM_XML unset: this profile sets transports only.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>shm_big</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
        <port_queue_capacity>512</port_queue_capacity>
        <maxMessageSize>4194304</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>udp_big</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>8388608</sendBufferSize>
        <receiveBufferSize>8388608</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="tet_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>shm_big</transport_id>
          <transport_id>udp_big</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <sendSocketBufferSize>8388608</sendSocketBufferSize>
        <listenSocketBufferSize>8388608</listenSocketBufferSize>
      </rtps>
    </participant>
  </profiles>
</dds>
