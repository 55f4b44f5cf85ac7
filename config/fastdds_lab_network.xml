<?xml version="1.0" encoding="UTF-8"?>
<!--
  A Fast DDS profile (Fast DDS 2.14, ROS 2 Jazzy) for a lab that runs the stage across
  machines on one lab network. NOT used by default: copy it, put the lab NIC's address and
  the other machines' addresses in, and name the copy in FASTRTPS_DEFAULT_PROFILES_FILE
  with ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT (docs/network.md).

  The example's lab network is 192.168.50.0/24, this machine's lab NIC 192.168.50.10,
  the other machines 192.168.50.11 and 192.168.50.12. Every interface that is not named
  (Wi-Fi, the building network, docker bridges) stays silent; the nodes on this machine
  meet through its own lab address (the kernel loops that traffic back locally). Discovery
  is unicast to the machines listed: add each machine of the lab, and nothing is
  multicast on the lab network.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>lab_udpv4</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>192.168.50.10</address>   <!-- this machine's lab NIC: edit -->
        </interfaceWhiteList>
        <!-- participants per machine announced to (the default, 4, is too few) -->
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <!-- as the loopback profile's: room for a reader that is off the CPU for a while -->
        <sendBufferSize>2097152</sendBufferSize>
        <receiveBufferSize>2097152</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="piezoworm_lab_network" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>lab_udpv4</transport_id>
        </userTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>192.168.50.10</address>   <!-- this machine: edit -->
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>192.168.50.10</address>   <!-- this machine: edit -->
              </udpv4>
            </locator>
            <locator>
              <udpv4>
                <address>192.168.50.11</address>   <!-- another lab machine: edit -->
              </udpv4>
            </locator>
            <locator>
              <udpv4>
                <address>192.168.50.12</address>   <!-- another lab machine: edit -->
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
        <defaultUnicastLocatorList>
          <locator>
            <udpv4>
              <address>192.168.50.10</address>   <!-- this machine: edit -->
            </udpv4>
          </locator>
        </defaultUnicastLocatorList>
      </rtps>
    </participant>
  </profiles>
</dds>
