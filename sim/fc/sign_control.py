"""MAVLink 2 signing of the FC (PX4's ``mavlink_sign_control``): key storage, SETUP_SIGNING, the
accept/drop decision for every incoming frame, and signing what the FC sends.

As PX4 does it:

* The key lives in a storage file (PX4: on the SD card, mode 0600), read at boot; without one
  (or with no file) the FC does not sign and accepts everything, as a fresh PX4 does.
* SETUP_SIGNING (256) to this system sets a new key and the initial timestamp and writes the
  storage file; a blank key with timestamp 0 turns signing off. Once a key is active, only a
  SETUP_SIGNING signed with the current key gets through (the check below drops the rest), so a
  provisioned FC can be re-keyed only by whoever holds its key. The key crosses the link in
  the clear: provision over USB or a cable (``aerograsp keys provision``).
* With a key: unsigned frames (except RADIO_STATUS, ADSB_VEHICLE and COLLISION, PX4's list),
  frames signed with another key and replays (a timestamp not newer than the last of its
  stream) are dropped and counted; everything the FC sends is signed.

The checks themselves are :class:`drivers.vehicle.signing.SignatureVerifier` (pure). Signing
timestamps follow the wall clock (PX4 takes them from its RTC): they are wire metadata, never
read by the control path, so a lockstep run stays a function of its seed.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as M

from drivers.vehicle import signing
from drivers.vehicle.signing import SignatureVerifier, Verdict

# Accepted unsigned even while signing (PX4 mavlink_sign_control.cpp): they come from radios
# and traffic receivers that cannot sign.
UNSIGNED_ALLOWED = frozenset(
    {M.MAVLINK_MSG_ID_RADIO_STATUS, M.MAVLINK_MSG_ID_ADSB_VEHICLE, M.MAVLINK_MSG_ID_COLLISION}
)


@dataclass
class SignCounters:
    """What the signing check let through or dropped (frames)."""

    rx_signed_ok: int = 0
    rx_unsigned: int = 0  # dropped: unsigned while a key is active
    rx_unsigned_allowed: int = 0  # unsigned, on UNSIGNED_ALLOWED
    rx_bad_signature: int = 0  # dropped: another key, or altered
    rx_replayed: int = 0  # dropped: timestamp not newer than its stream's last (or a stale stream)
    key_changes: int = 0  # SETUP_SIGNING messages that set or cleared the key


class SignControl:
    """Signing state of one FC link: ``key`` (or the one in ``key_file``) and ``link_id``."""

    def __init__(
        self, key: bytes | None = None, key_file: str | Path | None = None, link_id: int = 0
    ) -> None:
        self.key_file = Path(key_file) if key_file is not None else None
        self.link_id = link_id
        self.counters = SignCounters()
        self.verifier: SignatureVerifier | None = None
        if key is None and self.key_file is not None and self.key_file.exists():
            # a storage file that group or others can read is refused (ConfigError)
            key = signing.read_key_file(self.key_file)
        if key is not None:
            self.verifier = SignatureVerifier(key, signing.signing_timestamp())

    @property
    def active(self) -> bool:
        """A key is set: the FC signs, and drops unsigned input."""
        return self.verifier is not None

    @property
    def key(self) -> bytes | None:
        return self.verifier.key if self.verifier is not None else None

    # ---------------------------------------------------------------- input
    def accept(self, msg: Any) -> bool:
        """Whether ``msg`` (decoded from a CRC-valid frame, its bytes in ``get_msgbuf()``) may
        be handled; counts what it drops."""
        v = self.verifier
        if v is None:
            return True
        c = self.counters
        verdict = v.check(msg.get_msgbuf())
        if verdict is Verdict.OK:
            c.rx_signed_ok += 1
            return True
        if verdict is Verdict.UNSIGNED:
            if msg.get_msgId() in UNSIGNED_ALLOWED:
                c.rx_unsigned_allowed += 1
                return True
            c.rx_unsigned += 1
        elif verdict is Verdict.BAD_SIGNATURE:
            c.rx_bad_signature += 1
        else:
            c.rx_replayed += 1
        return False

    def setup_signing(self, msg: Any) -> bool:
        """Apply a SETUP_SIGNING that passed :meth:`accept` (so: signed with the current key,
        or no key was set). True when the key changed."""
        key = bytes(msg.secret_key)
        ts = int(msg.initial_timestamp)
        if len(key) != signing.KEY_BYTES:
            return False
        blank = ts == 0 and not any(key)
        if blank:
            self.verifier = None
            if self.key_file is not None:
                with contextlib.suppress(FileNotFoundError):
                    self.key_file.unlink()
        else:
            self.verifier = SignatureVerifier(key, max(ts, signing.signing_timestamp()))
            if self.key_file is not None:
                signing.write_key_file(self.key_file, key, overwrite=True)
        self.counters.key_changes += 1
        return True

    # ---------------------------------------------------------------- output
    def apply_to(self, mav: Any) -> None:
        """Make pymavlink's encoder ``mav`` sign (or not) as this state says, its timestamp
        at least the local signing time and the wall clock."""
        s = mav.signing
        v = self.verifier
        if v is None:
            s.secret_key, s.sign_outgoing = None, False
            return
        v.advance(max(s.timestamp, signing.signing_timestamp(time.time())))
        s.secret_key, s.link_id, s.sign_outgoing = v.key, self.link_id, True
        s.timestamp = v.timestamp

    def sent(self, mav: Any) -> None:
        """After ``mav`` signed frames: its timestamp moved on, and ours with it."""
        if self.verifier is not None:
            self.verifier.advance(mav.signing.timestamp)


__all__ = ["UNSIGNED_ALLOWED", "SignControl", "SignCounters"]
