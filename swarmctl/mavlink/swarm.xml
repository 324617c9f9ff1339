<?xml version="1.0"?>
<!--
swarmctl MAVLink dialect.

Range of IDs (MAVLink-2-only, unallocated in pymavlink's all.xml, below storm32's 60000):
  messages: 59010 - 59049
    59010 UWB_RANGE            vehicle -> swarm stack
    59011 TARGET_DETECTION     vehicle -> swarm stack
    59012 SWARM_STEP           emulator -> client (lockstep tick)
    59013 SWARM_STEP_ACK       client -> emulator (lockstep acknowledgement)
    59014 - 59019              reserved for the swarm agent-state message(s) (added by the swarm side)
    59020 - 59049              free for later swarmctl messages
These messages travel only on links the swarm stack owns (the emulator's API link, the swarm
radio); PX4 and QGroundControl do not know their CRC extra and drop them.
-->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>59</dialect>
  <enums>
    <enum name="SWARM_UWB_RANGE_FLAGS" bitmask="true">
      <description>Flags of UWB_RANGE.</description>
      <entry value="1" name="SWARM_UWB_RANGE_FLAGS_VALID">
        <description>The range is a valid measurement.</description>
      </entry>
      <entry value="2" name="SWARM_UWB_RANGE_FLAGS_NLOS">
        <description>The measurement is flagged as non-line-of-sight.</description>
      </entry>
    </enum>
    <enum name="SWARM_TARGET_DETECTION_FLAGS" bitmask="true">
      <description>Flags of TARGET_DETECTION.</description>
      <entry value="1" name="SWARM_TARGET_DETECTION_FLAGS_VALID">
        <description>The relative position is a valid detection.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="59010" name="UWB_RANGE">
      <description>Ultra-wideband range from the sending vehicle to one peer vehicle.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the measurement (time since system boot).</field>
      <field type="uint8_t" name="peer_sysid">MAVLink system id of the peer vehicle.</field>
      <field type="uint16_t" name="peer_node_id">UWB node id of the peer's radio.</field>
      <field type="float" name="range" units="m">Measured distance between the two radios.</field>
      <field type="float" name="range_std" units="m">Standard deviation of the range, NaN if unknown.</field>
      <field type="int8_t" name="rssi" units="dBm">Received signal strength, INT8_MAX if unknown.</field>
      <field type="uint8_t" name="flags" enum="SWARM_UWB_RANGE_FLAGS" display="bitmask">Measurement flags.</field>
    </message>
    <message id="59011" name="TARGET_DETECTION">
      <description>Position of the tracked target relative to the sending vehicle, in NED axes.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the detection (time since system boot).</field>
      <field type="float" name="x" units="m">North offset from the vehicle to the target.</field>
      <field type="float" name="y" units="m">East offset from the vehicle to the target.</field>
      <field type="float" name="z" units="m">Down offset from the vehicle to the target.</field>
      <field type="float" name="position_std" units="m">Standard deviation of each axis, NaN if unknown.</field>
      <field type="uint8_t" name="flags" enum="SWARM_TARGET_DETECTION_FLAGS" display="bitmask">Detection flags.</field>
    </message>
    <message id="59012" name="SWARM_STEP">
      <description>Lockstep tick: the simulator has reached step `step` and waits for SWARM_STEP_ACK from every registered client before advancing.</description>
      <field type="uint32_t" name="step">Step counter, step k ends at simulated time k times the step period.</field>
      <field type="uint64_t" name="time_usec" units="us">Simulated time of this step (time since simulator start).</field>
    </message>
    <message id="59013" name="SWARM_STEP_ACK">
      <description>Lockstep acknowledgement: the client has processed everything up to step `step`. Sending any SWARM_STEP_ACK registers the client for lockstep.</description>
      <field type="uint32_t" name="step">Last step the client has processed.</field>
      <field type="uint8_t" name="target_system">System id of the vehicle this acknowledgement is for (0: the vehicle of the link).</field>
      <field type="uint8_t" name="target_component">Component id (1 or 0).</field>
    </message>
    <message id="59020" name="UWB_RANGE_SET">
      <description>Ultra-wideband ranges from the sending vehicle to up to 20 peers, measured in one ranging round (what a module that ranges all its peers in turn reports; one message instead of one UWB_RANGE per peer).</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the ranging round (time since system boot).</field>
      <field type="uint8_t" name="count">Number of entries used, from the start of the arrays.</field>
      <field type="uint8_t[20]" name="peer_sysid">MAVLink system id of each peer vehicle.</field>
      <field type="float[20]" name="range" units="m">Measured distance to each peer, NaN if it was not measured.</field>
      <field type="float" name="range_std" units="m">Standard deviation of every range, NaN if unknown.</field>
      <field type="uint8_t" name="flags" enum="SWARM_UWB_RANGE_FLAGS" display="bitmask">Measurement flags (of the whole round).</field>
    </message>
  </messages>
</mavlink>
