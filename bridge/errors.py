"""Typed errors shared by the core, the drivers and the service."""

from __future__ import annotations


class AerograspError(Exception):
    """Base of every error the project raises on purpose."""


class ConfigError(AerograspError):
    """A configuration value is missing, of the wrong type or out of range (names the key)."""


class InvalidInputError(AerograspError, ValueError):
    """A law or estimator was handed a NaN/Inf, a wrong shape or a physically impossible value."""


class ProtocolError(AerograspError):
    """A wire codec rejected bytes (bad CRC, bad length, unknown instruction...)."""


class LinkError(AerograspError):
    """A transport is down or a device stopped answering."""


class CommandRejected(AerograspError):
    """A device answered a command with a refusal (e.g. MAVLink COMMAND_ACK != ACCEPTED)."""


class DeviceTimeout(LinkError, TimeoutError):
    """A request got no answer in time (after retries)."""


class IdentificationError(AerograspError):
    """System identification could not produce a trustworthy model (too little excitation, a
    fit that explains too little of the data, inconsistent sample times)."""


class TuningError(AerograspError):
    """No controller meets the stated design rule on the identified model (e.g. a wrong-sign
    plant, or a crossover the plant's lag and delay cannot support with the required margins)."""


class PhaseTransitionError(AerograspError):
    """The mission tried a phase change its phase table does not list (a bug, never input)."""
