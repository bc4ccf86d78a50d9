"""One error hierarchy: the CLI turns each into a single line and a non-zero exit."""

from __future__ import annotations


class GmldError(Exception):
    """Base of every error that is the user's to fix (bad input, bad configuration)."""

    exit_code = 2


class LogReadError(GmldError):
    """A log cannot be opened or read: missing, not a log, truncated, corrupted."""


class LogContentError(GmldError):
    """A log reads fine but lacks what is needed (no clouds, no poses, ambiguous topics)."""


class SchemaError(GmldError):
    """A table or file does not match its schema."""


class ConfigError(GmldError):
    """A command-line option or configuration value is invalid."""


class OutputError(GmldError):
    """An output cannot be written."""


class StageError(GmldError):
    """A pipeline stage cannot run on the work directory it was given."""
