"""The one exception hierarchy of cltune (shared by ``plant`` and ``tuner``).

Every message says what was expected, what was received and, where useful, what to try.
"""

from __future__ import annotations

__all__ = [
    "CltuneError",
    "ConfigError",
    "GainsError",
    "GainsFileError",
    "RigError",
    "RigUnavailableError",
    "SolverError",
]


class CltuneError(Exception):
    """Base class of every error cltune raises on purpose."""


class ConfigError(CltuneError, ValueError):
    """A parameter, option, flag or configuration field is invalid."""


class GainsError(ConfigError):
    """Controller gains break the positivity inequalities (40) or c0 > 0."""


class GainsFileError(ConfigError):
    """A gains file is missing, malformed, of an unknown schema or inconsistent."""


class SolverError(CltuneError, RuntimeError):
    """A numerical solver failed (integration, optimisation, certificate)."""


class RigError(CltuneError, RuntimeError):
    """A rig could not be opened, read, written or closed (hardware or driver fault)."""


class RigUnavailableError(RigError):
    """The backend's driver package is not installed."""
