"""DYNAMIXEL Protocol 2.0 stream parser throughput [MB/s] on four inputs, fed in 64-byte chunks
(a USB-serial read's size):

* ``valid``      — status packets of a sync read (10 params each), back to back;
* ``garbage``    — uniform random bytes;
* ``len1024``    — headers claiming LEN = 1024 (a valid id, INST = STATUS) followed by random
                   bytes, one every 16 bytes: each must be refuted without re-reading its
                   claimed kilobyte;
* ``len1017``    — the same with LEN = 1017, the largest a master may send (so a servo's
                   parser must wait for and check each one).

Each input goes through the default parser (``max_length`` 1024) and, for the reply side, the
parser as the bridge's transport configures it for a sync read of the state block (``max_length``
= the longest legal status). A 4 Mbaud bus delivers 0.4 MB/s.

    python bench/bench_dxl_parser.py [--mb 1] [--seed 1]
"""

from __future__ import annotations

import argparse
import random
import time

from drivers.arm.dynamixel import control_table as ct
from drivers.arm.dynamixel import protocol as dxl

CHUNK = 64


def _inputs(n_bytes: int, seed: int) -> dict[str, bytes]:
    rng = random.Random(seed)
    status = b"".join(
        dxl.encode_status(i, 0, bytes(rng.randrange(256) for _ in range(ct.STATE_BLOCK_LENGTH)))
        for i in range(1, 9)
    )
    out = {"valid": (status * (n_bytes // len(status) + 1))[:n_bytes]}
    out["garbage"] = rng.randbytes(n_bytes)
    for n in (1024, 1017):
        hdr = dxl.HEADER + bytes((1, n & 0xFF, n >> 8, dxl.STATUS))
        unit = hdr + rng.randbytes(16 - len(hdr))
        out[f"len{n}"] = (unit * (n_bytes // len(unit) + 1))[:n_bytes]
    return out


def _rate(data: bytes, max_length: int) -> tuple[float, int, int]:
    """(MB/s, packets, errors) of one pass over ``data``."""
    p = dxl.PacketParser(max_length)
    t0 = time.perf_counter()
    for k in range(0, len(data), CHUNK):
        p.feed(data[k : k + CHUNK])
    dt = time.perf_counter() - t0
    return len(data) / dt / 1e6, p.packets, p.errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=1.0, help="MB of each input (default 1)")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    reply_max = dxl.status_length(
        dxl.reply_params(dxl.sync_read(ct.STATE_BLOCK_ADDRESS, ct.STATE_BLOCK_LENGTH, [1, 2]))
    )
    inputs = _inputs(int(a.mb * 1e6), a.seed)
    print(f"{'input':<9} {'parser':<22} {'MB/s':>7} {'packets':>8} {'errors':>8}")
    for name, data in inputs.items():
        for label, max_len in (
            (f"default (LEN ≤ {dxl.DEFAULT_MAX_LENGTH})", dxl.DEFAULT_MAX_LENGTH),
            (f"reply (LEN ≤ {reply_max})", reply_max),
        ):
            mbs, n_ok, n_err = _rate(data, max_len)
            print(f"{name:<9} {label:<22} {mbs:7.2f} {n_ok:8d} {n_err:8d}")


if __name__ == "__main__":
    main()
