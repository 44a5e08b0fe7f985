"""Simulated arm actuators: a DYNAMIXEL chain on a pty and MIT-mode CAN actuators."""

from sim.servos.chain import GRIPPER_ID, JOINT_IDS, ServoChain, ServoChainThread

__all__ = ["GRIPPER_ID", "JOINT_IDS", "ServoChain", "ServoChainThread"]
