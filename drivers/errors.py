"""Typed errors of the driver layer.

Configuration errors are raised at load time, before anything moves. Frame errors are *never*
raised into the sample loop: the :class:`~drivers.dispatch.FrameDispatcher` catches them, counts
them per driver and per reason, logs the first of each kind, and drops the frame.
"""
from __future__ import annotations

from hilconf.settings import SettingsError


class DriverError(Exception):
    """Base of every error raised by :mod:`drivers`."""


class ConfigError(DriverError, SettingsError):
    """A rig-description value is missing, unknown, of the wrong type, or out of its range.

    ``key`` is the dotted path of the offending value (``drivers.x.resolution_mm``).
    """

    def __init__(self, key: str, message: str):
        SettingsError.__init__(self, key, message)


class SchemaError(DriverError):
    """The wire schema (DBC) cannot be used: a message or signal is missing or unsupported."""


class EncodeError(DriverError, ValueError):
    """A value cannot be put on the wire (outside its signal's range, or not a number)."""


#: Reasons a received frame is dropped; the keys of every rejection counter. ``implausible``: a
#: well-formed frame no physical device could send (an encoder step beyond the axis's speed, a
#: force step beyond the rig's rate, a second answer of one message to one SYNC, a heartbeat of a
#: node the rig does not declare); ``intrusion``: a frame on an id only the gateway sends (SYNC, a
#: command) that the gateway did not send.
REJECT_REASONS = ("unknown_id", "bad_length", "out_of_range", "undecodable", "implausible", "intrusion")


class FrameError(DriverError):
    """A received frame cannot be used.

    ``reason`` is one of :data:`REJECT_REASONS`; ``detail`` says what was wrong and what is allowed.
    """

    def __init__(self, reason: str, detail: str):
        if reason not in REJECT_REASONS:
            raise ValueError(f"unknown frame-error reason {reason!r}; allowed: {REJECT_REASONS}")
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


class TransportError(DriverError):
    """A transport cannot be opened or has failed (the carrier, not one frame)."""
