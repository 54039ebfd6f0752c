"""Reach-and-grasp demonstrations: the on-disk format, its loader, and a synthetic generator."""

from .format import (
    DEFAULT_GRASPS,
    DemonstrationError,
    Trial,
    load_demonstrations,
    load_trial,
    save_trial,
    scan_demonstrations,
)

__all__ = [
    "DEFAULT_GRASPS",
    "DemonstrationError",
    "Trial",
    "load_demonstrations",
    "scan_demonstrations",
    "load_trial",
    "save_trial",
]
