"""The library's one error for bad input from a user: a one-line message, no traceback.

The programs (``warp_sp.app.cli.run_main``) print it as ``<prog>: error: <message>`` and exit with
status 2; ``warp_sp.app.cli.CliError`` is this class.
"""
from __future__ import annotations


class UsageError(Exception):
    """A one-line message for the user (a bad argument, file or setting)."""


__all__ = ["UsageError"]
