"""The SITL vehicle's MAVLink face: an ArduSub-like submarine over MAVLink 2 / UDP.

What it does, as ArduSub does it (see docs/mavlink.md for the full mapping):

- HEARTBEAT at 1 Hz (wall clock) as MAV_TYPE_SUBMARINE / MAV_AUTOPILOT_INVALID (a vehicle without an
  autopilot) with ArduSub's
  mode numbers; arming by MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arms, 0 disarms, anything else is
  UNSUPPORTED, as ArduSub answers it), modes by MAV_CMD_DO_SET_MODE or SET_MODE (custom modes only),
  each answered by COMMAND_ACK. Only MANUAL (19) is simulated: its thrust path is direct.
- State out on the vehicle's clock: ATTITUDE, LOCAL_POSITION_NED, ODOMETRY (BODY_FRD velocities),
  SYS_STATUS, SERVO_OUTPUT_RAW, ESC_INFO (failure flags) and ESC_STATUS, at the rates of
  MAV_CMD_SET_MESSAGE_INTERVAL; MAV_CMD_REQUEST_MESSAGE sends one at once.
- Thrust in: RC_CHANNELS_OVERRIDE and MANUAL_CONTROL (and DroneCAN commands when a CAN bus is
  given), taken only when armed, in MANUAL, addressed to this system and sent from a system id in
  [MAV_GCS_SYSID, MAV_GCS_SYSID_HI]; a demand not refreshed within RC_OVERRIDE_TIME falls back to
  neutral.
- The plant (accurate model, disturbance, faults) and run-time fault injection through SIM_*
  parameters over the parameter protocol.
- Routing: a message from one peer that is not addressed to this vehicle alone is forwarded to the
  other peers, as ArduPilot routes between its links, so a ground station sees the companion: one for
  another system, for another component of this one (the companion beside it as 1/191), or for every
  component of this system (also handled here).

Clocks. Real time: the vehicle's clock follows the wall clock times SIM_SPEEDUP. Lockstep: after each
state sample (ODOMETRY, or LOCAL_POSITION_NED when ODOMETRY is off) the clock stops until one thrust
command arrives; that command is applied and the plant advances to the next state sample. So the
controller sees every sample, answers each with one command, and a run gives the same result every
time, as fast as the two processes go. A lost sample or command does not stall it: once the controller
has answered at all, a sample left unanswered for ``lockstep_wait_s`` of wall clock is passed with the
last demand (counted), as a real vehicle keeps its last override; while nobody has answered yet, the
sample is said again instead. During a link outage it runs in real time (nobody can answer).

Link faults (SIM_LINK_*; ``sitl/link_faults.py``, docs/reliability.md) apply to every datagram on the
UDP socket. In lockstep the latency is applied on the vehicle's clock: a demand takes effect two
one-way latencies after the sample it answers.

Modules: options (SitlOptions, the modes, the streams and their rates), core (SitlVehicle: clock, plant,
streams out, thrust in, the loop), parameters (its parameters), commands (its commands), streams (each
stream's message). Every name is importable from here.
"""

from sitl.vehicle.core import SitlVehicle
from sitl.vehicle.options import (
    AXIS_NAMES,
    DEFAULT_RATES,
    FAULT_CODES,
    FLT_EPSILON,
    IDS_TO_NAME,
    LOCKSTEP_FRAME_S,
    MANUAL,
    MODES,
    MSG_IDS,
    SIMULATED_MODES,
    SitlOptions,
)

__all__ = ["AXIS_NAMES", "DEFAULT_RATES", "FAULT_CODES", "FLT_EPSILON", "IDS_TO_NAME", "LOCKSTEP_FRAME_S",
           "MANUAL", "MODES", "MSG_IDS", "SIMULATED_MODES", "SitlOptions", "SitlVehicle"]
