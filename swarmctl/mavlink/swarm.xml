<?xml version="1.0"?>
<!--
swarmctl MAVLink dialect.

Range of IDs (MAVLink-2-only, unallocated in pymavlink's all.xml, below storm32's 60000):
  messages: 59010 - 59049
    59010 UWB_RANGE            vehicle -> swarm stack
    59011 TARGET_DETECTION     vehicle -> swarm stack
    59012 SWARM_STEP           emulator -> client (lockstep tick)
    59013 SWARM_STEP_ACK       client -> emulator (lockstep acknowledgement)
    59014 AGENT_STATE          agent -> neighbour agents (swarm radio): one step's estimates
    59015 AGENT_PHASES         agent -> neighbour agents: a chunk of its relayed phase table
    59016 AGENT_READY          agent -> neighbour agents: the start barrier
    59017 - 59019              free
    59020 UWB_RANGE_SET        vehicle -> swarm stack
    59021 - 59049              free for later swarmctl messages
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
    <enum name="SWARM_AGENT_STATE_FLAGS" bitmask="true">
      <description>Flags of AGENT_STATE.</description>
      <entry value="1" name="SWARM_AGENT_STATE_FLAGS_TARGET_SEEN">
        <description>q holds this step's target measurement.</description>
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
    <message id="59014" name="AGENT_STATE">
      <description>What an agent tells its neighbours at control step `step` (the paper's z_j0, x_bar_j0, v_hat_j and theta_j). The sender is the MAVLink system id of its vehicle. Values are doubles so that an agent on a companion computer computes exactly what the same agent computes in a ground process.</description>
      <field type="uint32_t" name="step">Control step k of the formation (the message's time stamp).</field>
      <field type="uint32_t" name="seq">Sequence number of the agent's messages.</field>
      <field type="uint16_t" name="n_total">Swarm size N (the width of the phase table, sent in AGENT_PHASES).</field>
      <field type="double[2]" name="delta" units="m">Own odometry displacement delta_j,k (north, east), NaN when missing.</field>
      <field type="double[2]" name="q" units="m">q_j0,k = p_j - p_0 (north, east) from the camera, NaN when not seen.</field>
      <field type="double[6]" name="x_bar">The DKF's prediction x_bar_j0,k: p_bar_j0 (m), v_bar_0 (m/s), v_bar_j (m/s).</field>
      <field type="double[2]" name="v_hat_prev" units="m/s">v_hat_j,k-1 (north, east).</field>
      <field type="double" name="theta" units="rad">Phase theta_j,k of the circular pattern.</field>
      <field type="uint8_t" name="flags" enum="SWARM_AGENT_STATE_FLAGS" display="bitmask">Flags.</field>
    </message>
    <message id="59015" name="AGENT_PHASES">
      <description>Entries first .. first + count - 1 of the sender's relayed phase table at step `step` (a table of N entries takes ceil(N / 16) messages).</description>
      <field type="uint32_t" name="step">Control step k of the table.</field>
      <field type="uint16_t" name="first">Vehicle index (from 0) of the first entry.</field>
      <field type="uint8_t" name="count">Entries used, from the start of the arrays (at most 16).</field>
      <field type="double[16]" name="theta" units="rad">Phase of each vehicle, NaN when unknown.</field>
      <field type="int32_t[16]" name="stamp">Step at which each phase was current, -1 when unknown.</field>
    </message>
    <message id="59016" name="AGENT_READY">
      <description>The start barrier of companion-side agents: which agents are known to be ready for `phase`, and, once all are, when the phase begins.</description>
      <field type="uint8_t" name="phase">1: ready to arm, 2: ready to switch to Offboard (the formation follows).</field>
      <field type="uint8_t[32]" name="ready">Bit i (byte i / 8, bit i mod 8): agent of vehicle index i is ready (own knowledge and relayed).</field>
      <field type="uint64_t" name="go_usec" units="us">Flight time at which every agent begins the phase, 0 while some agent is not ready.</field>
    </message>
  </messages>
</mavlink>
