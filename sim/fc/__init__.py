"""PX4-like SITL flight controller behind real MAVLink 2 over UDP.

World-loop contract (``sim/world.py`` owns time and physics)::

    fc = FlightController(profile="px4" | "px4-com", params=HexParams(), mav_port=14580,
                          peer=("127.0.0.1", 14540), clock=FcClock(offset_s, drift_ppm),
                          seed=0)              # clock: anything with .device_time(t_world)
    every physics tick (or every k-th, as long as the FC runs at ≥ 250 Hz of world time):
        fc.poll_io(t_world)                    # non-blocking: read/answer MAVLink, due streams
        u = fc.step(t_world, truth)            # truth: .omega_B .acc_B .q_IB .p_I → u (6,) ∈ [0,1]
        fdm.step(u)
    fc.close()

``u[i]`` drives rotor i of :class:`sim.fdm.rotors.RotorTable` (the mixer builds its effectiveness
from it) through t = f u² + (1 − f) u, f = THR_MDL_FAC. The FC reads the truth only as its sensors
would: IMU (BMI055 noise density, turn-on bias, random walk), barometer, and the tilt that a
vision-aided EKF2 would hold (see :class:`sim.fc.estimator.AttitudeFilter`); its yaw and its
local position come only from the forwarded vision (``VISION_POSITION_ESTIMATE`` or
``ODOMETRY`` with frame LOCAL_NED/LOCAL_FRD and estimator VISION/VIO; MOCAP-typed odometry is
dropped as EKF2 does). Without vision it dead-reckons (SYS_STATUS health bit cleared after
0.2 s), and after EKF2_NOAID_TOUT (5 s) the position is invalid: LOCAL_POSITION_NED stops and a
position mode falls back to Land (descend). Vision ``usec`` is mapped to FC time through the
FC's own TIMESYNC with the sender once that has an answer (PX4's ``sync_stamp``), else arrival.

Link: MAVLink 2 (common dialect), sysid 1 / compid 1, binds ``127.0.0.1:mav_port`` (0 = any
free port, read ``fc.port``), sends to ``peer`` and to every address whose frames it took.
Signing (:mod:`sim.fc.sign_control`, as PX4): a key from ``signing_key`` (32 bytes) or the key
storage ``signing_key_file`` (read at boot), or set later by SETUP_SIGNING; with a key the FC
signs what it sends (``signing_link_id``) and drops unsigned, badly signed and replayed input,
counted in ``fc.link.sign.counters``. Controller pin (:class:`sim.fc.mavlink_io.ControllerPin`):
the first command or setpoint pins its system id and address; commands, setpoints, COM_OFS,
PARAM_SET and SETUP_SIGNING from anyone else are ignored (``fc.io.pin.foreign``).

Streams (Hz, PX4 onboard-link defaults; SET_MESSAGE_INTERVAL / REQUEST_MESSAGE honoured):
HEARTBEAT 1, ATTITUDE 100, ATTITUDE_QUATERNION 50, HIGHRES_IMU 50, LOCAL_POSITION_NED 30,
ATTITUDE_TARGET 10, TIMESYNC 10 (own requests, tc1 = 0), SYS_STATUS 5, EXTENDED_SYS_STATE 5,
BATTERY_STATUS 0.5, HOME_POSITION 0.5 (after arming with a position); AUTOPILOT_VERSION on
request. All time_boot_ms / time_usec / TIMESYNC tc1 are FC time (``clock``).

Commands (COMMAND_LONG and COMMAND_INT, always ACKed): ARM_DISARM 400 (force 21196; in-air
disarm needs force), NAV_TAKEOFF 22 (MIS_TAKEOFF_ALT above home), NAV_LAND 21, RTL 20,
DO_SET_MODE 176 (OFFBOARD refused with TEMPORARILY_REJECTED unless a setpoint arrived within
0.5 s and no RC override is active), SET_MESSAGE_INTERVAL 511, REQUEST_MESSAGE 512,
REQUEST_AUTOPILOT_CAPABILITIES 520, DO_AUTOTUNE_ENABLE 212 (:mod:`sim.fc.autotune`: an
excitation on the rate controller's torque output, each cycle streamed as DEBUG_FLOAT_ARRAY
"ATUNE"); others UNSUPPORTED. Parameters: PARAM_REQUEST_LIST / READ /
SET → PARAM_VALUE (PX4 bytewise int32), see ``fc.params``.

Offboard: SET_ATTITUDE_TARGET (q + normalised collective thrust; bit 128 → body rates; bit 64
keeps the last thrust; yaw-rate feed-forward when bit 4 is clear) and
SET_POSITION_TARGET_LOCAL_NED (position and/or velocity). Profiles: ``px4`` = stock PX4
(attitude P → rate PID, COM_OFS ignored); ``px4-com`` = the paper's rate PD + ΔM with the CoM
offset from ``DEBUG_VECT`` "COM_OFS" (x, y, z = r_OC^B [m], FRD; dropped after 0.2 s of
silence).
Both are :mod:`bridge.core.attitude_control`, gains from the MC_* parameters.

Failsafes (each with a STATUSTEXT): offboard loss after COM_OF_LOSS_T → COM_OBL_RC_ACT
(default 4 = Land); battery below BAT_LOW/CRIT/EMERGEN_THR → warning / COM_LOW_BAT_ACT (default
2: Land at critical; 3: RTL at critical, Land at emergency); :meth:`FlightController.rc_override` → POSCTL.
Parameter defaults (:mod:`sim.fc.params`) equal ``deploy/px4-params.txt`` wherever both name
a parameter, except MPC_THR_HOVER (derived from the simulated airframe) and EKF2_EVP_NOISE
(see :mod:`sim.fc.params`).
Battery: coulomb-counted from the rotor thrusts, or PX4 SITL's SIM_BAT_DRAIN / SIM_BAT_MIN_PCT;
``fc.battery.voltage_V`` is there for a world that wants thrust sag.

:class:`sim.fc.rig.FcRig` runs the FC on :class:`RigidHex` (or the JSBSim ``HexFDM``) with a
loopback vision forwarder, for tests and demos.
"""

from sim.fc.clock import ClockLike, FcClock
from sim.fc.fc import DEFAULT_RATES_HZ, PROFILES, FlightController
from sim.fc.mixer import HexMixer, command_to_thrust, thrust_to_command
from sim.fc.standin import RigidHex, RigidHexState

__all__ = [
    "DEFAULT_RATES_HZ",
    "PROFILES",
    "ClockLike",
    "FcClock",
    "FlightController",
    "HexMixer",
    "RigidHex",
    "RigidHexState",
    "command_to_thrust",
    "thrust_to_command",
]
