"""Errors of the wire layer, named for whose fault they are (h11 style).

A peer's bad frame or payload is a :class:`RemoteProtocolError`: the receiving side counts it,
reports it as an event and keeps running. Something we were about to send that breaks the
contract is a :class:`LocalProtocolError`: a bug or a bad setpoint on our side.
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Base of every error raised by :mod:`protocols`."""


class LocalProtocolError(ProtocolError):
    """We did something the protocol forbids (e.g. tried to encode a non-finite setpoint)."""


class RemoteProtocolError(ProtocolError):
    """The peer sent something the protocol forbids (undecodable, non-finite, wrong type).

    ``key`` names where it came from (a Zenoh key expression, a MAVLink message name) and
    ``reason`` what was wrong, so a counter can be kept per kind.
    """

    def __init__(self, reason: str, *, key: str = "") -> None:
        super().__init__(f"{key}: {reason}" if key else reason)
        self.key = key
        self.reason = reason
