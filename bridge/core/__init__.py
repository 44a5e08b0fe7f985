"""Pure control core: frames, models, kinematics, path generator, controllers, IK, estimator.

Nothing here imports asyncio, sockets, ``time`` or the drivers: time and state come in as arguments.
"""
