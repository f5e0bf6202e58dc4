<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for 640x480 depth and label images (about 600 KB each) on one machine.

  With Fast DDS's built-in transports the shared-memory segment (about 512 KB) is smaller than one
  image, so images go over UDP in fragments; with the default 208 KB socket buffers fragments are
  lost: reliable readers then wait for the 3 s heartbeat (3 s latency spikes), best-effort readers
  lose frames (on this machine every frame after the first few). This profile gives shared memory
  a 16 MB segment and UDP 4 MB buffers. Use it in EVERY process of the pipeline (camera driver,
  segmenter, node, recorders): the publisher's segment bounds the message size.

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix gpv_pose)/share/gpv_pose/config/fastdds_large_data.xml
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
      <maxMessageSize>4194304</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_large</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_large</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
