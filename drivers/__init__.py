"""Device drivers behind small async interfaces (vehicle, arm, mocap), chosen by name in config."""
