"""Vehicle (flight controller) drivers: MAVLink 2 via pymavlink or mavsdk."""
