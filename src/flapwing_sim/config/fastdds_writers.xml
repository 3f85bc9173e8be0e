<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS writer profile that every flapwing executable loads (flapwing_sim.ros_common.
  use_writer_profile), unless FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE
  already names a profile file (then add the setting below to yours to keep its effect).

  nackSupressionDuration: Fast DDS's default is 0. A reliable writer then re-arms its NACK
  suppression timer after every sample, which wakes the participant's event thread once per
  sample and makes it contend for the writer's lock with the publishing thread. At 10 Hz x 64
  samples (three topics, 1,920 samples/s) that cost the simulator about 2.5 percentage points
  of a core (benchmarks/simulator_rate.py, dds-profile option none against the default, nine
  interleaved pairs of 10-15 s runs on the 2-core VM: 7.6-14.2 % without, 8.2-10.3 % with this
  profile; it saved 1.2-4.3 points in eight pairs and cost 1.3 in one). With 10 ms the timer is
  still pending when the next sample goes out, so it is armed at most 100 times a second. The
  cost: a NACK for a sample sent less than 10 ms ago is ignored (the sample is assumed in
  flight) and answered at the reader's next ACKNACK, that is, a lost sample is repaired up to
  10 ms later. Nothing else differs from Fast DDS's and
  rmw_fastrtps's defaults; the ROS QoS of each publisher still applies on top.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="flapwing_writer" is_default_profile="true">
      <times>
        <nackSupressionDuration>
          <sec>0</sec>
          <nanosec>10000000</nanosec>
        </nackSupressionDuration>
      </times>
    </data_writer>
  </profiles>
</dds>
