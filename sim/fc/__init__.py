"""PX4-like SITL flight controller behind real MAVLink 2 over UDP.

The world loop (``sim/world.py``) owns time and physics and calls, per physics tick::

    fc = FlightController(profile="px4" | "px4-com", params=HexParams(), mav_port=14580,
                          peer=("127.0.0.1", 14540), clock=DeviceClock(offset_s, drift_ppm),
                          seed=0)
    fc.poll_io()                     # non-blocking: read/answer MAVLink, send due streams
    u = fc.step(t_world, truth)      # truth: .omega_B, .acc_B, .q_IB, .p_I  → u (6,) in [0, 1]
    fdm.step(u)
    ...
    fc.close()

``step`` must run at ≥ 250 Hz of world time (it holds its output between calls). ``u[i]`` drives
rotor i of ``HexParams.rotor_positions_B()`` through t = f u² + (1 − f) u (THR_MDL_FAC = f).
The FC reads the truth only as its sensors would (IMU with noise and bias, barometer); its
local position is the forwarded vision (``VISION_POSITION_ESTIMATE`` / ``ODOMETRY``) fused
with the IMU. All its timestamps are on its own clock (``DeviceClock``).
"""

from sim.fc.clock import DeviceClock
from sim.fc.fc import DEFAULT_RATES_HZ, PROFILES, FlightController
from sim.fc.mixer import HexMixer, command_to_thrust, thrust_to_command
from sim.fc.standin import RigidHex, TruthState

__all__ = [
    "DEFAULT_RATES_HZ",
    "PROFILES",
    "DeviceClock",
    "FlightController",
    "HexMixer",
    "RigidHex",
    "TruthState",
    "command_to_thrust",
    "thrust_to_command",
]
