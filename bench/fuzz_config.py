"""Garbage configs against the loader: count every exception that is not a ConfigError.

Each case is TOML-ish bytes from one of three generators: schema-aware (real section and key
names, hostile values: huge and negative integers, NaN/inf, long and control-character strings,
deep nesting, dates, wrong types), mutations of a shipped config (byte flips, insertions,
deletions, spliced tokens), and raw random bytes. Each goes through
``bridge.app.config.from_bytes``, the path ``aerograsp run --config`` takes. The loader must
answer every case with a valid Config or a one-line ConfigError.

    PYTHONPATH=. python bench/fuzz_config.py --cases 1000000 [--seed 1]

Prints the number of cases, accepted configs, ConfigErrors and untyped exceptions (by type);
exits 1 if there was any untyped exception or multi-line message.
"""

from __future__ import annotations

import argparse
import dataclasses
import random
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from bridge.app import config as C
from bridge.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
SEEDS = [p.read_bytes() for p in sorted((ROOT / "deploy").glob("*.toml"))]

_KEYS: dict[str, list[str]] = {
    name: [f.name for f in dataclasses.fields(cls)] for name, cls in C.sections()
}

_NUMBERS = [
    "0", "-0", "1", "-1", "7", "252", "253", "999", "-5", "3", "0.0", "-0.0", "1e-320", "1e308",
    "-1e308", "1e309", "inf", "-inf", "nan", "+nan", "0.5", "1.5", "0x7fffffffffffffff",
    "9223372036854775807", "-9223372036854775808", "0o777", "0b1", "1_000", "4000000",
    "1e9", "-1e9", "1e400",
]  # fmt: skip
_STRINGS = [
    '""', '"x"', '"udpin:127.0.0.1:14540"', '"tcp/127.0.0.1:7447"', '"/dev/ttyUSB0"',
    '"\\u0000"', '"\\n"', '"a\\tb"', "'literal'", '"""multi\nline"""', '"*"', '"**/x"',
    '"aerograsp/cmd"', '"aerograsp/telemetry"', '"udpin:1.2.3.4:99999"', '"tls/h:1"',
]  # fmt: skip
_OTHER = ["true", "false", "1979-05-27T07:32:00Z", "07:32:00", "1979-05-27", "{}", "[]", "{a=1}"]


def _value(r: random.Random, depth: int = 0) -> str:
    k = r.random()
    if k < 0.30:
        return r.choice(_NUMBERS)
    if k < 0.40:
        d = r.choice((20, 300, 320, 4000, 4299, 4301, 5000))
        return r.choice(("", "-")) + "9" * d
    if k < 0.55:
        return r.choice(_STRINGS)
    if k < 0.60:
        return '"' + "A" * r.choice((100, 257, 10_000)) + '"'
    if k < 0.66:
        return r.choice(_OTHER)
    if k < 0.72:
        n = r.choice((300, 1000, 3000))
        return "[" * n + "1" + "]" * n
    if k < 0.75:
        n = r.choice((300, 1000))
        return "{a=" * n + "1" + "}" * n
    if depth < 3:
        n = r.choice((0, 1, 2, 3, 3, 3, 7, 7, 8, 100))
        return "[" + ", ".join(_value(r, depth + 1) for _ in range(n)) + "]"
    return "1"


def schema_case(r: random.Random) -> bytes:
    lines: list[str] = []
    for _ in range(r.randint(1, 4)):
        sec = r.choice([*_KEYS, "nonsense", "vehicle.extra", '"quoted\\nkey"'])
        lines.append(f"[{sec}]")
        keys = _KEYS.get(sec, ["x"])
        for _ in range(r.randint(1, 4)):
            key = r.choice(keys) if r.random() < 0.9 else r.choice(("bogus", '"k\\u0007"'))
            lines.append(f"{key} = {_value(r)}")
    return "\n".join(lines).encode()


def mutate_case(r: random.Random) -> bytes:
    b = bytearray(r.choice(SEEDS))
    for _ in range(r.randint(1, 8)):
        op = r.random()
        i = r.randrange(len(b) + 1)
        if op < 0.3 and b:
            b[min(i, len(b) - 1)] = r.randrange(256)
        elif op < 0.5 and b:
            del b[i : i + r.randint(1, 16)]
        elif op < 0.8:
            b[i:i] = r.choice(
                _NUMBERS + _STRINGS + _OTHER + ["[", "]", "=", "\n", '"', "#"]
            ).encode()
        else:
            b[i:i] = _value(r).encode()
    return bytes(b)


def random_case(r: random.Random) -> bytes:
    return r.randbytes(r.randint(0, 200))


def cases(seed: int, n: int) -> Iterator[bytes]:
    r = random.Random(seed)
    for _ in range(n):
        k = r.random()
        yield schema_case(r) if k < 0.6 else mutate_case(r) if k < 0.95 else random_case(r)


@dataclasses.dataclass
class Tally:
    cases: int = 0
    accepted: int = 0
    config_errors: int = 0
    multiline: int = 0
    untyped: Counter[str] = dataclasses.field(default_factory=Counter)
    first_untyped: bytes | None = None


def run(seed: int, n: int) -> Tally:
    t = Tally()
    for raw in cases(seed, n):
        t.cases += 1
        try:
            C.from_bytes(raw, "fuzz.toml")
            t.accepted += 1
        except ConfigError as e:
            t.config_errors += 1
            if "\n" in str(e):
                t.multiline += 1
        except BaseException as e:  # counting exactly these is the point
            if isinstance(e, KeyboardInterrupt):
                raise
            t.untyped[type(e).__name__] += 1
            if t.first_untyped is None:
                t.first_untyped = raw
    return t


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    sys.setrecursionlimit(1000)  # the interpreter's default, as in `aerograsp run`
    t0 = time.perf_counter()
    t = run(a.seed, a.cases)
    dt = time.perf_counter() - t0
    print(
        f"{t.cases} cases in {dt:.0f} s: {t.accepted} accepted, {t.config_errors} ConfigError, "
        f"{sum(t.untyped.values())} untyped {dict(t.untyped)}, {t.multiline} multi-line messages"
    )
    if t.first_untyped is not None:
        print(f"first untyped case: {t.first_untyped[:300]!r}")
    return 1 if t.untyped or t.multiline else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
