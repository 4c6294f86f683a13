"""The package's own error types: what a user or operator gets instead of a library's traceback.

Both derive from ValueError, so ``except ValueError`` keeps catching them.
  DataError:   an input file or prepared dataset is unusable; the message names the file and, where it
               can, the line or element and the field.
  ConfigError: an option or argument is out of its range; the message names the option.
"""
from __future__ import annotations


class GstcnError(Exception):
    """Base of the package's errors."""


class DataError(GstcnError, ValueError):
    """Bad input data (file, line/element, field named in the message)."""


class ConfigError(GstcnError, ValueError):
    """An option out of range (the option named in the message)."""
