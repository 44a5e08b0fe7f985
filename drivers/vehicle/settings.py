"""The vehicle link's settings as the backends read them: the defaults both backends share and
the shape of the config section they build themselves from. Light on purpose (no MAVLink
import): the config schema imports it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class LinkDefaults:
    """The link settings both backends share, one table: the config schema (``[vehicle]`` in
    ``bridge/app/config.py``, with units, ranges and sources) takes its defaults from here, and so
    do the backends' keyword arguments, so a backend built directly (tests, tools) behaves as the
    service's. Drivers do not import the app, hence the table lives on this side."""

    url: str = "udpin:127.0.0.1:14540"
    baud: int = 921600  # [Bd] PX4 SER_TEL2_BAUD
    setpoint_rate_hz: float = 100.0
    vision_rate_hz: float = 30.0
    heartbeat_timeout_s: float = 2.5  # PX4 beats at 1 Hz: one lost heartbeat is not a dead link
    hover_thrust: float = 0.37  # normalised, without a thrust curve
    signing_link_id: int = 0


LINK_DEFAULTS = LinkDefaults()


class VehicleSection(Protocol):
    """What a backend reads of its config section (``[vehicle]``)."""

    @property
    def url(self) -> str: ...
    @property
    def baud(self) -> int: ...
    @property
    def setpoint_rate_hz(self) -> float: ...
    @property
    def vision_rate_hz(self) -> float: ...
    @property
    def heartbeat_timeout_s(self) -> float: ...
    @property
    def signing(self) -> bool: ...
    @property
    def signing_key_file(self) -> str: ...
    @property
    def signing_link_id(self) -> int: ...
