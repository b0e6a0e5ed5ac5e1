<?xml version="1.0"?>
<!-- ESC_INFO (290) and ESC_STATUS (291) from MAVLink's common.xml, as the MAVLink spec defines them.
     The pymavlink release on PyPI leaves out messages marked work-in-progress, so these two are
     generated here (`make dialect`) and registered beside pymavlink's ardupilotmega dialect by
     companion/link/mavlink.py. Field order, types and ids are those of common.xml. -->
<mavlink>
  <version>3</version>
  <dialect>0</dialect>
  <enums>
    <enum name="ESC_CONNECTION_TYPE">
      <entry value="0" name="ESC_CONNECTION_TYPE_PPM"/>
      <entry value="1" name="ESC_CONNECTION_TYPE_SERIAL"/>
      <entry value="2" name="ESC_CONNECTION_TYPE_ONESHOT"/>
      <entry value="3" name="ESC_CONNECTION_TYPE_I2C"/>
      <entry value="4" name="ESC_CONNECTION_TYPE_CAN"/>
      <entry value="5" name="ESC_CONNECTION_TYPE_DSHOT"/>
    </enum>
    <enum name="ESC_FAILURE_FLAGS" bitmask="true">
      <entry value="0" name="ESC_FAILURE_NONE"/>
      <entry value="1" name="ESC_FAILURE_OVER_CURRENT"/>
      <entry value="2" name="ESC_FAILURE_OVER_VOLTAGE"/>
      <entry value="4" name="ESC_FAILURE_OVER_TEMPERATURE"/>
      <entry value="8" name="ESC_FAILURE_OVER_RPM"/>
      <entry value="16" name="ESC_FAILURE_INCONSISTENT_CMD"/>
      <entry value="32" name="ESC_FAILURE_MOTOR_STUCK"/>
      <entry value="64" name="ESC_FAILURE_GENERIC"/>
    </enum>
  </enums>
  <messages>
    <message id="290" name="ESC_INFO">
      <description>ESC information for lower rate streaming. Recommended streaming rate 1Hz.</description>
      <field type="uint8_t" name="index">Index of the first ESC in this message.</field>
      <field type="uint64_t" name="time_usec" units="us">Timestamp (since system boot here).</field>
      <field type="uint16_t" name="counter">Counter of data packets received.</field>
      <field type="uint8_t" name="count">Total number of ESCs in all messages of this type.</field>
      <field type="uint8_t" name="connection_type" enum="ESC_CONNECTION_TYPE">Connection type protocol for all ESC.</field>
      <field type="uint8_t" name="info" display="bitmask">Online/offline status of each ESC.</field>
      <field type="uint16_t[4]" name="failure_flags" enum="ESC_FAILURE_FLAGS" display="bitmask">Bitmap of ESC failure flags.</field>
      <field type="uint32_t[4]" name="error_count">Number of reported errors by each ESC since boot.</field>
      <field type="int16_t[4]" name="temperature" units="cdegC">Temperature of each ESC. INT16_MAX: not supplied.</field>
    </message>
    <message id="291" name="ESC_STATUS">
      <description>ESC fast changing, dynamic information.</description>
      <field type="uint8_t" name="index">Index of the first ESC in this message.</field>
      <field type="uint64_t" name="time_usec" units="us">Timestamp (since system boot here).</field>
      <field type="int32_t[4]" name="rpm" units="rpm">Reported motor RPM from each ESC (negative for reverse rotation).</field>
      <field type="float[4]" name="voltage" units="V">Voltage measured from each ESC.</field>
      <field type="float[4]" name="current" units="A">Current measured from each ESC.</field>
    </message>
  </messages>
</mavlink>
