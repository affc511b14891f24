"""A virtual MAVLink multirotor: speaks MAVLink 2 over UDP as ArduPilot Copter does (or, optionally, PX4).

It flies the realistic altitude plant (``sim.plants.crazyflie_realistic``,
parametrised by a calibration: by default ``quad250_plant.json``, a 450 g
quadrotor) in real time, and answers as the autopilot does, so the code that
flies a real vehicle through pymavlink flies this one unchanged::

    with VirtualMavlinkVehicle(port=0, duration_s=30) as vehicle:     # port 0: any free port
        ... cfdeploy fly --uri vehicle.uri                            # mavlink:udpout:127.0.0.1:PORT

    cfdeploy emulate --mavlink --port 14555 --gcs-port 14550 --no-origin --duration 60

It binds 127.0.0.1:PORT and answers whoever talks to it (``mavlink:udpout:...``);
with ``gcs`` it also streams to that address until someone does, as SITL and a
telemetry bridge stream to 14550 (``mavlink:udpin:127.0.0.1:14550``).

What it does, as ArduPilot Copter 4.5 does (``autopilot="ardupilot"``, the default):

- HEARTBEAT at 1 Hz (type quadrotor, autopilot ArduPilot, the armed flag and
  custom_mode), and on request (MAV_CMD_REQUEST_MESSAGE).
- Modes STABILIZE (boot; no RC, so zero throttle), ALT_HOLD, GUIDED_NOGPS, LAND
  through MAV_CMD_DO_SET_MODE or SET_MODE, and GUIDED once the origin is set
  (it holds altitude); others are refused.
- Arming with MAV_CMD_COMPONENT_ARM_DISARM: armable without any altitude; a
  disarm is refused until the land detector says landed (about 1 s of rest on the
  floor at low throttle) unless forced (21196). Disarms itself on landing in
  LAND, after DISARM_DELAY on the floor otherwise.
- The take-off: from the floor the motors spool up at idle for MOT_SPOOL_TIME
  (0.5 s), then, while the land detector still says landed, the throttle slews
  up at 1 / TKOFF_SLEW_TIME (2 s) per second, at most TKOFF_THR_MAX (0.9), until
  the vehicle lifts; only then does the demand go through as it is. The vehicle
  sits still for about a second after the throttle rises.
- SET_ATTITUDE_TARGET in GUIDED_NOGPS: with GUID_OPTIONS bit 3 (8) the thrust
  is raw throttle 0..1; without it, a climb rate ((thrust - 0.5) x 2 x
  WPNAV_SPEED_UP or _DN). After GUID_TIMEOUT (3 s) without one: level, climb
  rate 0 (altitude hold on its own estimate).
- No LOCAL_POSITION_NED until its EKF origin is set (``origin_at_s``: None is
  never), and zeros in GLOBAL_POSITION_INT before that; both at the interval
  asked with MAV_CMD_SET_MESSAGE_INTERVAL (ACK'd), as are SYS_STATUS (battery:
  cells x the plant's per-cell voltage), ATTITUDE and EXTENDED_SYS_STATE.
- Parameters: PARAM_REQUEST_READ / _LIST, PARAM_SET answered with PARAM_VALUE
  (the stored value; a read-only one keeps its value and says so in a
  STATUSTEXT). MOT_THST_HOVER is the plant's hover throttle.
- COMMAND_ACK for every COMMAND_LONG, TIMESYNC answers, AUTOPILOT_VERSION
  (4.5.7, custom version "virtual"), STATUSTEXT for what it refuses.
- ArduCopter's GCS failsafe where FS_GCS_ENABLE is set (any value; RTL,
  SmartRTL and Brake need a position it has not, so all land): no GCS HEARTBEAT
  for FS_GCS_TIMEOUT while armed, once per loss: disarm if landed, carry on if
  already in LAND, else LAND after a 4 s hold (LAND_WITH_DELAY_MS).

With ``autopilot="px4"``: PX4's custom_mode encoding (main << 16 | sub << 24),
OFFBOARD accepted only after a second of setpoints above 2 Hz, thrust always
normalised, COM_OF_LOSS_T (1 s) without a setpoint: its COM_OBL_RC_ACT (1:
ALTCTL, 4: AUTO.LAND), its data link loss failsafe (NAV_DLL_ACT after
COM_DL_LOSS_T without a GCS HEARTBEAT: 1 Hold, 2 and 3 Land, 5 and 6 motors off),
MPC_THR_HOVER, disarm COM_DISARM_LAND after landing, integer parameters encoded
bytewise.

Link faults and the UDP server are those of every virtual vehicle
(``sim.devices.udp``; ``LinkFaults``, ``sim.devices.link_faults``): loss each datagram each way from
``loss_from_s``, latency and jitter (order kept), mute at a time (socket open,
nothing in or out), die at a time (socket closed). It binds 127.0.0.1 only,
stops by itself after ``duration_s``, and never imports ``cfdeploy``.

The package, one module per concern: ``autopilot`` (the autopilot without
I/O: modes, arming, setpoints, parameters, failsafes, the vertical
controller), ``vehicle`` (``VirtualMavlinkVehicle``: the UDP device, the
plant, and the MAVLink messages it sends and handles, and
``serve_in_foreground`` for ``cfdeploy emulate --mavlink``, its one command line).
"""

from sim.devices.link_faults import LinkFaults
from sim.devices.mavlink.autopilot import Autopilot
from sim.devices.mavlink.vehicle import (
    DEFAULT_CALIBRATION,
    DEFAULT_GCS_PORT,
    DEFAULT_PORT,
    MavlinkVehicleState,
    VirtualMavlinkVehicle,
    serve_in_foreground,
)
from sim.devices.udp import HOST, TICK_S

__all__ = [
    "DEFAULT_CALIBRATION", "DEFAULT_GCS_PORT", "DEFAULT_PORT", "HOST", "TICK_S", "Autopilot", "LinkFaults", "MavlinkVehicleState",
    "VirtualMavlinkVehicle", "serve_in_foreground",
]
