"""Arm drivers: Dynamixel Protocol 2.0 over serial, CAN servo actuators via python-can."""
