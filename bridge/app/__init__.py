"""The asyncio service: config, mission, failsafes, loops, telemetry."""
