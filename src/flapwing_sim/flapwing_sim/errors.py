"""Exceptions of flapwing_sim (builtin-derived so callers can catch them generically)."""

from __future__ import annotations

__all__ = ['ParameterError', 'SolverError']


class ParameterError(ValueError):
    """Raised when a model parameter is unknown, mistyped or outside its valid range.

    The message names the dotted key, the offending value and the valid range or choices.
    """


class SolverError(RuntimeError):
    """Raised when the torsion solver produces a non-finite state (divergence)."""
