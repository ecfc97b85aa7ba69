<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for a lossy link (two_hosts.py, profile "fast-repair"; or FASTRTPS_DEFAULT_PROFILES_FILE).
     Lockstep control waits on every sample, and a reliable writer learns of a loss from the
     reader's ACKNACK, which answers a HEARTBEAT: with Fast DDS's default 3 s heartbeat period a
     lost state, feature or action message stalls the loop for seconds. rmw_fastrtps applies a
     profile named after a topic to that topic's writers and readers, so only the dfc topics get
     20 ms heartbeats (they cost wire bytes: see README, "Two hosts"). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
    <profiles>
        <data_writer profile_name="/dfc/sim_state">
            <times>
                <initialHeartbeatDelay><sec>0</sec><nanosec>2000000</nanosec></initialHeartbeatDelay>
                <heartbeatPeriod><sec>0</sec><nanosec>20000000</nanosec></heartbeatPeriod>
                <nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>
            </times>
        </data_writer>
        <data_reader profile_name="/dfc/sim_state">
            <times>
                <heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay>
            </times>
        </data_reader>
        <data_writer profile_name="/dfc/features">
            <times>
                <initialHeartbeatDelay><sec>0</sec><nanosec>2000000</nanosec></initialHeartbeatDelay>
                <heartbeatPeriod><sec>0</sec><nanosec>20000000</nanosec></heartbeatPeriod>
                <nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>
            </times>
        </data_writer>
        <data_reader profile_name="/dfc/features">
            <times>
                <heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay>
            </times>
        </data_reader>
        <data_writer profile_name="/dfc/features_rx">
            <times>
                <initialHeartbeatDelay><sec>0</sec><nanosec>2000000</nanosec></initialHeartbeatDelay>
                <heartbeatPeriod><sec>0</sec><nanosec>20000000</nanosec></heartbeatPeriod>
                <nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>
            </times>
        </data_writer>
        <data_reader profile_name="/dfc/features_rx">
            <times>
                <heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay>
            </times>
        </data_reader>
        <data_writer profile_name="/dfc/action">
            <times>
                <initialHeartbeatDelay><sec>0</sec><nanosec>2000000</nanosec></initialHeartbeatDelay>
                <heartbeatPeriod><sec>0</sec><nanosec>20000000</nanosec></heartbeatPeriod>
                <nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>
            </times>
        </data_writer>
        <data_reader profile_name="/dfc/action">
            <times>
                <heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay>
            </times>
        </data_reader>
    </profiles>
</dds>
