"""The project's exception tree.

StationError
├── ConfigError          a fleet file or option is wrong (names file, field, reason)
├── InfeasibleError      a problem or reference cannot be satisfied (names what and by how much)
├── SynthesisError       the explicit law could not be computed or failed a certificate
└── MessageError         a wire message is malformed (dropped and counted, never fatal)
"""

from __future__ import annotations

from collections.abc import Sequence


class StationError(Exception):
    """Root of every error raised on purpose by this project."""


class ConfigError(StationError):
    """Bad configuration: the message names the file, the field path and the reason."""


class InfeasibleError(StationError):
    """A control problem or a reference that cannot be satisfied."""


class SynthesisError(StationError):
    """The explicit law could not be synthesized or failed verification."""


class MessageError(StationError):
    """A malformed or unsupported wire message."""


def names(ids: Sequence[str], most: int = 6) -> str:
    """``a, b, c`` or ``a, b, ... and 4 more``: a list of drones or workers for one line of a
    message (an error about 1,000 drones names a few and counts the rest)."""
    if len(ids) <= most:
        return ", ".join(ids)
    return ", ".join(ids[:most]) + f" and {len(ids) - most} more"
