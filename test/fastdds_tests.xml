<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of the test suite (set by conftest.py unless a profile is set already).
     Timing only, no transport or QoS policy the nodes choose:
     - participants announce themselves every 0.25 s instead of every 3 s: a participant that
       existed before a node process started found the node only at its own next announcement,
       ~3 s later, in most node tests;
     - reliable writers send heartbeats every 0.1 s instead of every 3 s: the acknowledgement
       of the last samples of a burst (wait_for_all_acked) came only with the next heartbeat. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="halo_tests_fast_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement><sec>0</sec><nanosec>250000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="halo_tests_fast_heartbeat" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
