"""MAVLink 2 signing keys: the key file, and the SETUP_SIGNING message that provisions a FC.

Key file: the 32-byte secret as 64 hex digits and a newline, mode 0600. :func:`read_key_file`
refuses a file that group or others may read or write (the key signs every command the vehicle
obeys), a symlink's target is checked the same way. :func:`write_key_file` creates the file
with mode 0600 from the start (``O_EXCL``: never over an existing key unless asked).

MAVLink signing timestamps count 10 µs since 2015-01-01 00:00 UTC (:func:`signing_timestamp`);
a receiver rejects a frame whose timestamp is not newer than the last one of its stream, which
is what stops replays. :class:`SignatureVerifier` applies those rules to raw frames (sans-IO; the
SITL FC checks its input with it, ``sim/fc/sign_control.py``).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import os
import secrets
import stat
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from bridge.errors import ConfigError

KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1420070400.0  # 2015-01-01T00:00:00Z


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def signing_timestamp(unix_s: float | None = None) -> int:
    """Now (or ``unix_s``) in MAVLink signing units: 10 µs since 2015-01-01."""
    t = time.time() if unix_s is None else unix_s
    return int(max(t - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)


def parse_key(text: str, where: str = "key") -> bytes:
    s = text.strip()
    if len(s) != 2 * KEY_BYTES:
        raise ConfigError(f"{where}: a signing key is {2 * KEY_BYTES} hex digits, got {len(s)}")
    try:
        return bytes.fromhex(s)
    except ValueError:
        raise ConfigError(f"{where}: a signing key is {2 * KEY_BYTES} hex digits") from None


def read_key_file(path: str | Path) -> bytes:
    """The key in ``path``; ConfigError if missing, not a regular file, readable or writable by
    group or others, or not 64 hex digits."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as e:
        raise ConfigError(
            f"signing key file {p}: {e.strerror or e} (create one: aerograsp keys new --out {p})"
        ) from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"signing key file {p}: not a regular file")
    if st.st_mode & 0o077:
        raise ConfigError(
            f"signing key file {p}: mode {stat.S_IMODE(st.st_mode):04o} lets group or others "
            f"read it; refused (chmod 600 {p})"
        )
    try:
        with p.open("rb") as f:
            raw = f.read(4 * KEY_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"signing key file {p}: {e.strerror or e}") from None
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise ConfigError(f"signing key file {p}: not a hex key") from None
    return parse_key(text, f"signing key file {p}")


def write_key_file(path: str | Path, key: bytes, overwrite: bool = False) -> None:
    if len(key) != KEY_BYTES:
        raise ConfigError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise ConfigError(f"{p} exists: not replacing a key (use --force)") from None
    except OSError as e:
        raise ConfigError(f"cannot write {p}: {e.strerror or e}") from None
    try:
        os.fchmod(fd, 0o600)  # O_TRUNC keeps an existing file's mode
        os.write(fd, (key.hex() + "\n").encode())
    finally:
        os.close(fd)


def setup_signing_message(
    key: bytes, target_system: int, target_component: int, unix_s: float | None = None
) -> Any:
    """SETUP_SIGNING (256): the FC stores ``key`` and signs from ``initial_timestamp`` on."""
    if len(key) != KEY_BYTES:
        raise ConfigError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
    return mavlink2.MAVLink_setup_signing_message(
        target_system, target_component, list(key), signing_timestamp(unix_s)
    )


# --- verifying signed frames (sans-IO) --------------------------------------------------------

SIGNATURE_BLOCK_LEN = 13  # link id (1) + timestamp (6) + signature (6)
MAVLINK2_MAGIC = 0xFD
IFLAG_SIGNED = 0x01
# A stream not seen before is taken only if its timestamp is at most one minute behind ours
# (MAVLink signing spec), in 10 µs units.
NEW_STREAM_WINDOW = 60 * 100_000


class Verdict(enum.Enum):
    """What :meth:`SignatureVerifier.check` says of one frame."""

    OK = "ok"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"  # another key, or altered in transit
    REPLAYED = "replayed"  # timestamp not newer than the last one of its stream
    STALE_STREAM = "stale stream"  # a new stream more than a minute behind our time


def frame_signature(key: bytes, frame: bytes | bytearray) -> bytes:
    """The 6-byte signature of a signed MAVLink 2 ``frame`` (header … link id, timestamp):
    the first 48 bits of SHA-256(key ‖ frame without its last 6 bytes)."""
    return hashlib.sha256(bytes(key) + bytes(frame[:-6])).digest()[:6]


class SignatureVerifier:
    """MAVLink 2 signature checks over raw frames: no sockets, no clocks.

    A signing stream is (link id, system id, component id); within a stream each accepted
    timestamp must be newer than the last, which refuses replays. ``timestamp`` is the local
    signing time (10 µs since 2015-01-01), raised to every accepted timestamp; the owner also
    raises it from its clock (:meth:`advance`). A stream's timestamp is recorded only once its
    signature holds, so a forged frame stamped far ahead cannot make a real stream look old.
    """

    def __init__(self, key: bytes, timestamp: int = 0) -> None:
        if len(key) != KEY_BYTES:
            raise ConfigError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        self.key = bytes(key)
        self.timestamp = timestamp
        self.streams: dict[tuple[int, int, int], int] = {}

    def advance(self, timestamp: int) -> None:
        """Local signing time is at least ``timestamp`` from now on (never goes back)."""
        self.timestamp = max(self.timestamp, timestamp)

    def check(self, frame: bytes | bytearray) -> Verdict:
        """The verdict on one whole frame (CRC already checked by the framer)."""
        if len(frame) < 12 + SIGNATURE_BLOCK_LEN or frame[0] != MAVLINK2_MAGIC:
            return Verdict.UNSIGNED  # MAVLink 1 cannot be signed
        if not frame[2] & IFLAG_SIGNED:
            return Verdict.UNSIGNED
        if not hmac.compare_digest(frame_signature(self.key, frame), bytes(frame[-6:])):
            return Verdict.BAD_SIGNATURE
        block = frame[-SIGNATURE_BLOCK_LEN:]
        ts = int.from_bytes(bytes(block[1:7]), "little")
        stream = (block[0], frame[5], frame[6])
        last = self.streams.get(stream)
        if last is None:
            if ts + NEW_STREAM_WINDOW < self.timestamp:
                return Verdict.STALE_STREAM
        elif ts <= last:
            return Verdict.REPLAYED
        self.streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return Verdict.OK
