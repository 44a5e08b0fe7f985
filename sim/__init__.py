"""The software-in-the-loop world: it exposes only what real hardware exposes (MAVLink over UDP,
Dynamixel bytes over a pty, NatNet and Zenoh mocap) and never reads the bridge's memory."""
