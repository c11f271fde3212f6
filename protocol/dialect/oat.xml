<?xml version="1.0"?>
<!--
  OAT-AUV project dialect: the single source of what has no standard MAVLink form.
  Regenerate protocol/generated/oat.py after any change: see README.md in this folder.

  Message id range of this dialect: 52900 - 52999.
  MAVLink 2 ids are 24 bit; 0..255 are the MAVLink 1 space, common.xml uses 300 - 10000,
  ardupilotmega 11000 - 11999, and the all.xml shipped with pymavlink 2.4.50 lists
  52100 - 59999 as the next unallocated block (csAirLink holds 52000 - 52099, storm32
  60000 - 60049). We take 52900 - 52999, far from the bottom of that block where upstream
  allocates next, and far from storm32.
-->
<mavlink>
  <include>common.xml</include>
  <version>1</version>
  <dialect>52</dialect>
  <enums>
    <enum name="OAT_SETPOINT_FLAGS" bitmask="true">
      <description>Bits of OAT_VECTOR_SETPOINT.flags.</description>
      <entry value="1" name="OAT_SETPOINT_FLAGS_NEUTRAL">
        <description>Command neutral outputs: thrusters off, servos held; force_n and angle_rad are ignored.</description>
      </entry>
      <entry value="2" name="OAT_SETPOINT_FLAGS_LOCKSTEP">
        <description>time_usec is the simulated time of a lockstep plant step (DESIGN section 7), not a wall-clock time.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="52900" name="OAT_VECTOR_SETPOINT">
      <description>Per-thruster vector setpoint of the OAT-AUV: force and tilt angle of each of the four orientation-adjustable thrusters (order left, right, front, rear as in the vehicle description), answering the vehicle state stamped time_usec.</description>
      <field type="uint8_t" name="target_system">System ID of the vehicle.</field>
      <field type="uint8_t" name="target_component">Component ID of the vehicle (0: any).</field>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the vehicle state this setpoint answers (the state's own time, not the send time).</field>
      <field type="uint32_t" name="seq">Setpoint sequence number, incremented by one for each new setpoint.</field>
      <field type="float[4]" name="force_n">Thrust of each thruster in N (signed, along its unit direction e_i).</field>
      <field type="float[4]" name="angle_rad" units="rad">Tilt angle of each thruster in rad (0: thrust along body z).</field>
      <field type="uint8_t" name="flags" enum="OAT_SETPOINT_FLAGS" display="bitmask">Bitmask of OAT_SETPOINT_FLAGS.</field>
    </message>
  </messages>
</mavlink>
