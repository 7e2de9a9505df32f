<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of every drivirl process (ros2_ws/drivirl.py runtime_env sets
     FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the environment names one): every
     reliable writer heartbeats every
     0.1 s instead of Fast DDS's 3 s default. A writer learns that a reader has its samples
     from the reader's ACKNACK, which answers a heartbeat: wait_for_all_acked (the replay's
     end and stop, bag play at rate 0) waited up to 3 s for the next one. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="drivirl_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
