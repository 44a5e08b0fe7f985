"""MAVLink 2 signing keys: the key file, and the SETUP_SIGNING message that provisions a FC.

Key file: the 32-byte secret as 64 hex digits and a newline, mode 0600. :func:`read_key_file`
refuses a file that group or others may read or write (the key signs every command the vehicle
obeys), a symlink's target is checked the same way. :func:`write_key_file` creates the file
with mode 0600 from the start (``O_EXCL``: never over an existing key unless asked).

MAVLink signing timestamps count 10 µs since 2015-01-01 00:00 UTC (:func:`signing_timestamp`);
a receiver rejects a frame whose timestamp is not newer than the last one of its stream, which
is what stops replays.
"""

from __future__ import annotations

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
