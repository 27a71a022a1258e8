<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of GeoCond-ROS: loopback-only transports with large buffers.
     UDPv4 is whitelisted to 127.0.0.1, shared memory carries large messages (8 MiB segments),
     and the builtin transports (which bind every interface) are disabled. Nothing leaves the host.
     To run on a real robot network, see README "Opening DDS to a robot network". -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>udp_loopback</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>8388608</segment_size>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="geocond_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <!-- Reliable writers ask for acknowledgements every 100 ms (default 3 s), so a publisher that
       waits for its tail to be acknowledged (bag player, wait_for_all_acked) exits promptly. -->
  <data_writer profile_name="geocond_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
