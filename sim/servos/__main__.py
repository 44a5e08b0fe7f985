"""Run the simulated DYNAMIXEL chain standalone: ``python -m sim.servos [--link PATH]``.

Prints the pty path to open (any baud rate) with the ROBOTIS SDK/tools or the bridge, and runs
until Ctrl-C. ``--link`` also makes a symlink to it (e.g. /tmp/ttyDXL).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import time

from sim.servos import ServoChain, ServoChainThread


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--link", help="symlink to create to the pty slave")
    ap.add_argument("--rate", type=float, default=1000.0, help="physics rate [Hz]")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # clean up on kill, too
    with ServoChainThread(ServoChain(), step_hz=args.rate) as r:
        if args.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(args.link)
            os.symlink(r.port, args.link)
        print(f"servo chain (IDs 1-7 joints, 8 gripper) on {r.port}", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            if args.link:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(args.link)


if __name__ == "__main__":
    main()
