"""Errors a user can act on, and the one warning channel library code uses.

Library code never prints or exits: it raises a :class:`ScanmapError` whose message is one line naming
the bad value, or calls :func:`warn` for something it skips. Only the CLI turns these into output.
"""
from __future__ import annotations

import logging

logger = logging.getLogger("scanmap")


class ScanmapError(Exception):
    """An error with a one-line message meant for the user (the CLI prints it and exits 2)."""


class SessionError(ScanmapError):
    """A session (or imported folder) that cannot be read or used."""


class DeviceError(ScanmapError):
    """A device that cannot be reached or that speaks its protocol wrongly."""


class ConfigError(ScanmapError):
    """A configuration file or option with an unknown key or a bad value."""


def warn(msg: str) -> None:
    """Report something that was skipped or repaired; the CLI shows it as ``warning: msg``."""
    if "\n" in msg:      # a wrapped library message (OpenCV's carry a matrix): the warning stays one line
        msg = " ".join(msg.split())
    logger.warning(msg)
