"""Locating robot description files of installed packages (explicit file access only).

example-robot-data ships its URDFs with mesh references of the form
``package://example-robot-data/robots/...``; the package's share folder sits in
site-packages under ``cmeel.prefix/share``. PyBullet needs absolute paths, and
users must not have to set ROS_PACKAGE_PATH, so the references are resolved here.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import CDSError

__all__ = ["example_robot_data_share", "resolve_package_uris"]

_PACKAGE = "example-robot-data"


def example_robot_data_share() -> Path:
    """The installed ``.../cmeel.prefix/share`` folder holding ``example-robot-data``.

    Raises:
        CDSError: the package is not installed (with the install command).
    """
    for entry in sys.path:
        candidate = Path(entry) / "cmeel.prefix" / "share"
        if (candidate / _PACKAGE / "robots").is_dir():
            return candidate
    raise CDSError("example-robot-data is not installed: pip install 'cds_service[robot]' (or example-robot-data)")


def resolve_package_uris(urdf_text: str, share: Path | None = None) -> str:
    """Replace ``package://example-robot-data/`` mesh references by absolute paths."""
    share = example_robot_data_share() if share is None else Path(share)
    return urdf_text.replace(f"package://{_PACKAGE}/", f"{(share / _PACKAGE).as_posix()}/")
