"""The error a user can fix: a bad option, file, label or run directory.

The CLI prints a :class:`UserError` as one line and exits with code 2; any other exception is a
bug in ``convitac`` (or its environment) and keeps its traceback. ``convitac --debug ...`` shows the
traceback for both. Subclassing ``ValueError`` keeps ``except ValueError`` in user code working.
"""

from __future__ import annotations


class UserError(ValueError):
    """A mistake in the user's input; the message says what was given and what was expected."""


class MissingFileError(UserError, FileNotFoundError):
    """A file or directory the user named does not exist."""


class DataError(UserError):
    """Bad input data; the message names the file (and row) at fault."""
