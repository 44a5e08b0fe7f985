"""SITL OptiTrack: an emulator of Motive's NatNet output and of the Zenoh mocap stream."""

from sim.mocap.emulator import DEFAULT_LATENCY_S, EmulatedBody, EmulatorCounters, OptiTrackEmulator

__all__ = ["DEFAULT_LATENCY_S", "EmulatedBody", "EmulatorCounters", "OptiTrackEmulator"]
