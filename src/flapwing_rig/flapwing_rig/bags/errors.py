"""Exceptions of the bag layer (builtin-derived, so callers may catch the builtin).

``BagConfigError`` is a :class:`flapwing_rig.errors.ConfigError`, so a node catching invalid
configuration in general also catches invalid bag options (they arrive as recorder parameters).
"""

from __future__ import annotations

from flapwing_rig.errors import ConfigError


class BagError(RuntimeError):
    """Raised when a bag cannot be written, read or recovered (I/O or format problem)."""


class BagConfigError(ConfigError):
    """Raised when a bag option or argument is out of its valid range (a ``ValueError``)."""


class MessageDefinitionError(LookupError):
    """Raised when a message definition (.msg file or registered type) cannot be found."""
