"""Exceptions shared by the whole project."""

from __future__ import annotations


class InputError(ValueError):
    """Bad input from a user: a value, a file or a flag.

    The message names the offending argument or field; the CLI prints it as
    one line and exits with status 2.
    """
