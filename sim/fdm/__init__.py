"""The SITL world's flight dynamics: the hex-rotor on JSBSim (see :mod:`sim.fdm.hexfdm`)."""

from .hexfdm import HexFDM, TruthState
from .rotors import PX4_MOTOR_INDEX, RotorTable
from .wind import WindConfig, WindModel

__all__ = ["PX4_MOTOR_INDEX", "HexFDM", "RotorTable", "TruthState", "WindConfig", "WindModel"]
