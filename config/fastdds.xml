<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the spore refiner (and of whatever publishes its images: the launch file sets it for every
  process it starts; start a separate camera driver with FASTRTPS_DEFAULT_PROFILES_FILE pointing here).

  Why: Fast DDS's default shared-memory segment is 512 KiB. A 640 x 480 32FC1 depth image is 1.2 MB, a
  1280 x 720 one 3.7 MB (its mask 0.9 to 3.7 MB); with the default segment a large best-effort sample is lost
  whenever the segment is full, which happened to 20 to 60 % of the images at 30 Hz here (docs/ros_interface.md).
  The segment belongs to the *sending* participant: the publisher of the images needs this profile.

  32 MiB holds about four 1280 x 720 frames (32FC1 depth + 32SC1 mask, 7.4 MB) in flight; the segment lives in
  /dev/shm and only the pages used are backed by memory. UDPv4 stays for discovery and for other hosts.
  The node sets FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the user set it (or
  FASTDDS_DEFAULT_PROFILES_FILE / FASTDDS_BUILTIN_TRANSPORTS) themselves; set it empty for Fast DDS's defaults.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>spore_shm</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>spore_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="spore_large_images" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>spore_shm</transport_id>
          <transport_id>spore_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
