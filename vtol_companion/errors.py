"""The one exception root of the project.

Every error a user can cause (bad file, bad URL, bad field) is a subclass of :class:`VtolError`, so the
command-line entry points can print one clear line and exit non-zero. Domain errors also subclass the
matching builtin so library callers can catch ``ValueError`` as usual.
"""

from __future__ import annotations


class VtolError(Exception):
    """Root of every error raised on purpose by vtol_companion and sitl_plant."""


class ConfigError(VtolError, ValueError):
    """A configuration or airframe file (or a CLI override) has a missing, unknown or invalid field."""


class ModelError(VtolError, ValueError):
    """The model cannot be built or linearised for the given airframe or trim."""


class ControllerError(VtolError, RuntimeError):
    """A controller could not be designed (e.g. the Riccati equation has no stabilising solution)."""


class LinkError(VtolError, ConnectionError):
    """A MAVLink connection could not be opened or used (bad URL, missing device, timeout)."""


class LogError(VtolError, ValueError):
    """An MCAP log is unreadable, corrupt, or lacks what a tool needs."""
