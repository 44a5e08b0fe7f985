"""Dynamixel ``PacketParser.feed`` throughput on valid and adversarial byte streams.

Streams (each ~1 MB unless ``--mbytes``), fed in 4 KiB chunks as a pty read delivers them:

* ``valid``: status packets of a 7-servo sync read (10 data bytes each);
* ``len1024``: headers back to back, each claiming LEN = 1024 (the parser must not wait for or
  checksum 1 KiB behind every one);
* ``len1024+noise``: one such header every 64 bytes of random noise;
* ``random``: uniform random bytes.

    PYTHONPATH=. python bench/bench_dxl_parser.py [--mbytes 1]

Prints MB/s per stream and the packets/errors found. A 4 Mbaud bus delivers 0.4 MB/s.
"""

from __future__ import annotations

import argparse
import random
import time

from drivers.arm.dynamixel import protocol as dxl


def streams(nbytes: int, seed: int = 1) -> dict[str, bytes]:
    r = random.Random(seed)
    valid = bytearray()
    k = 0
    while len(valid) < nbytes:
        valid += dxl.encode_status(1 + k % 7, 0, bytes(r.randrange(256) for _ in range(10)))
        k += 1
    false_hdr = dxl.HEADER + bytes((1, 0x00, 0x04))  # id 1, LEN = 0x0400
    noisy = bytearray()
    while len(noisy) < nbytes:
        noisy += false_hdr + r.randbytes(57)
    return {
        "valid": bytes(valid),
        "len1024": false_hdr * (nbytes // len(false_hdr)),
        "len1024+noise": bytes(noisy),
        "random": r.randbytes(nbytes),
    }


def measure(data: bytes, chunk: int = 4096) -> tuple[float, int, int]:
    p = dxl.PacketParser()
    t0 = time.perf_counter()
    for i in range(0, len(data), chunk):
        p.feed(data[i : i + chunk])
    dt = time.perf_counter() - t0
    return len(data) / dt / 1e6, p.packets, p.errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mbytes", type=float, default=1.0)
    a = ap.parse_args()
    for name, data in streams(int(a.mbytes * 1e6)).items():
        mbs, pk, err = measure(data)
        print(f"{name:<14} {len(data) / 1e6:5.2f} MB  {mbs:7.3f} MB/s  {pk} packets  {err} errors")


if __name__ == "__main__":
    main()
