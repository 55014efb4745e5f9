"""The package version, in a module of its own so that any room can read it without importing
the package ``__init__`` (and everything it re-exports)."""

__version__ = "0.1.0"
