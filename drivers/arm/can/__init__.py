"""Arms built from MIT-mode CAN actuators: codec and bridge backend."""
