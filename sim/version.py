"""The installed version of this software, recorded in every MCAP file and model file."""

from __future__ import annotations

from importlib import metadata

PACKAGE = "lfd-panda"


def package_version() -> str | None:
    """The installed version, or None when running from a source tree that is not installed."""
    try:
        return metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:
        return None
