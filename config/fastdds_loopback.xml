<?xml version="1.0" encoding="UTF-8"?>
<!--
  piezoworm_ros's default Fast DDS profile (Fast DDS 2.14, rmw_fastrtps of ROS 2 Jazzy):
  DDS over UDP on the loopback interface only, no shared memory.

  Used when ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT (under LOCALHOST or SUBNET
  rmw_fastrtps replaces the transports below with its own). Every process of the package
  points FASTRTPS_DEFAULT_PROFILES_FILE here unless the user names a profile of their own
  (piezoworm_ros/ros/network.py; docs/network.md tells how to override it).

  Shared memory is left out on purpose: a process killed while writing into a shared-memory
  port leaves its lock held and every other writer waits about a second (docs/network.md).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>piezoworm_loopback_udpv4</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <!-- Discovery announces to the well-known ports of participant ids 0..N-1 on
             127.0.0.1: every participant of a domain on this machine (nodes, clients,
             recorder, test observers) needs an id below N, or two above it never meet.
             The default of 4 is far too few. -->
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <!-- socket buffers of 2 MiB (the kernel caps them at net.core.[rw]mem_max): with
             the default 208 KiB a reader descheduled for some tens of ms overflowed and
             the kernel dropped datagrams (about 100 a minute in make bench-axis), each
             a lost state or a reliable message resent late -->
        <sendBufferSize>2097152</sendBufferSize>
        <receiveBufferSize>2097152</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="piezoworm_loopback" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>piezoworm_loopback_udpv4</transport_id>
        </userTransports>
        <builtin>
          <discovery_config>
            <!-- a participant answers a newcomer only with its next announcement: every
                 0.5 s rather than the default 3 s, a client or command that joins running
                 nodes sees them within about half a second (a few dozen datagrams a second
                 on loopback) -->
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>500000000</nanosec>
            </leaseAnnouncement>
          </discovery_config>
          <!-- unicast only: no multicast discovery locator, so nothing is sent to
               239.255.0.1 -->
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
        <defaultUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </defaultUnicastLocatorList>
      </rtps>
    </participant>
  </profiles>
</dds>
