"""DYNAMIXEL X-series arm: Protocol 2.0 codec, control table, bridge backend."""
