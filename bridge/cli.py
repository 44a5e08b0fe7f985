"""The ``aerograsp`` console script: a thin dispatcher.

Each subcommand lives in its own module as ``main(argv: list[str]) -> int`` with its own argparse
(so ``aerograsp CMD --help`` works and modules load lazily: ``aerograsp bench`` never imports zenoh).
"""

from __future__ import annotations

import sys
from importlib import import_module

COMMANDS: dict[str, tuple[str, str]] = {
    "sim": (
        "bridge.app.sim_demo",
        "start the SITL world and the bridge, grasp a moving target, write a report",
    ),
    "campaign": (
        "bridge.app.campaign",
        "sweep sim missions over scenarios, speeds, profiles and seeds in parallel (or on Ray)",
    ),
    "tune": (
        "bridge.app.tune",
        "identify the rate-loop plant from an autotune flight, derive and apply FC gains",
    ),
    "run": ("bridge.app.service", "run the bridge service with a config file (hardware or SITL)"),
    "doctor": (
        "bridge.app.doctor",
        "props-off bring-up checklist: servos, FC link/params/EV fusion, mocap bodies and rates",
    ),
    "calibrate": (
        "bridge.app.calibrate",
        "calibrate pivot: measure the mocap pivot → O offset from a rotation about O",
    ),
    "cmd": (
        "bridge.app.cmd",
        "send start / pause / resume / abort to a running service and wait for its ack",
    ),
    "keys": ("bridge.app.keys", "MAVLink signing keys: create one, provision it to the FC"),
    "px4-params": (
        "bridge.app.px4params",
        "check or apply the PX4 parameter file (QGC .params) against the FC over MAVLink",
    ),
    "world": ("sim.world", "start the SITL world standalone and print its endpoints"),
    "bench": (
        "bridge.bench",
        "benchmark one full control cycle (estimator + Ω + outer + inner + IK)",
    ),
    "natnet-relay": ("drivers.mocap.relay", "relay OptiTrack NatNet frames onto Zenoh"),
    "plot": ("bridge.app.report", "plot a run log into PNG figures"),
    "replay": ("bridge.app.replay", "replay a run log (print or republish)"),
}


def _usage() -> str:
    lines = ["usage: aerograsp COMMAND [ARGS...]   (aerograsp COMMAND --help)", "", "commands:"]
    for name, (_, help_) in COMMANDS.items():
        lines.append(f"  {name:<14}{help_}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        from bridge import __version__

        print(__version__)
        return 0
    cmd = args[0]
    if cmd not in COMMANDS:
        print(f"aerograsp: unknown command {cmd!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = import_module(COMMANDS[cmd][0])
    rc: int = module.main(args[1:])
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
