"""aerograsp bridge: the service between flight controller, arm and motion capture.

``bridge.core`` holds the pure laws (no asyncio, no sockets, no clock reads); ``bridge.app`` is the
asyncio service that owns time, I/O and failsafes.
"""

__version__ = "0.1.0"
