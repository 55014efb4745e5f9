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


def read_text(path: object, what: str = "") -> str:
    """A text input (manifest, labels CSV, classes.json, YAML, a JSON record) as UTF-8, with or
    without a byte-order mark; anything else is a :class:`DataError` naming the file, the line,
    the column and the byte (``what`` says which input it is, e.g. ``"--data.labels "``)."""
    from pathlib import Path

    p = Path(str(path))
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise MissingFileError(f"{what}{p}: no such file") from None
    except IsADirectoryError:
        raise DataError(f"{what}{p}: is a directory, expected a text file") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        column = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise DataError(
            f"{what}{p}: not UTF-8 text: byte 0x{data[e.start]:02x} at line {line}, column "
            f"{column} (byte offset {e.start}); save the file as UTF-8"
        ) from None


def read_json(path: object, what: str = "") -> object:
    """:func:`read_text`, parsed as JSON; a syntax error names the file, line and column."""
    import json

    text = read_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(
            f"{what}{path}: not valid JSON at line {e.lineno}, column {e.colno}: {e.msg}"
        ) from None
