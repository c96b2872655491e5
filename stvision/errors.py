"""Exceptions that carry a message meant for the user.

The CLI turns a :class:`UserError` into a one-line message on stderr and exit status 2
(no traceback unless ``--debug``). Library callers can catch them like any exception.
"""

from __future__ import annotations

__all__ = ["UserError", "InputError", "ConfigError"]


class UserError(Exception):
    """An error caused by the user's input or usage; the message says what to fix."""

    exit_code: int = 2


class InputError(UserError, ValueError):
    """A file or stream given by the user is missing, unreadable or malformed."""


class ConfigError(UserError, ValueError):
    """A configuration file (targets, board, camera) has a bad key or value."""
