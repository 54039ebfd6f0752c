"""Exceptions raised by cds_service.

Every error the package raises on purpose derives from :class:`CDSError`, so a
caller can catch one class. Each subclass names one kind of failure; messages
name the offending value and, where there is a finite set, the valid choices.
"""

from __future__ import annotations

__all__ = [
    "CDSError",
    "DataError",
    "ShapeError",
    "ParameterError",
    "ObjectiveError",
    "StabilityError",
    "ModelFormatError",
    "ProtocolError",
    "ConfigError",
]


class CDSError(Exception):
    """Root of every exception raised by cds_service."""


class DataError(CDSError, ValueError):
    """Data that cannot be learned from: NaN or inf, too few points, empty."""


class ShapeError(CDSError, ValueError):
    """Arrays whose shapes do not agree with each other or with a model."""


class ParameterError(CDSError, ValueError):
    """A parameter outside its valid range (for example K < 1, alpha <= 0)."""


class ObjectiveError(ParameterError):
    """An unknown learning objective."""


class StabilityError(CDSError):
    """A dynamical system that fails its global-stability check.

    Attributes:
        max_eigenvalues: Largest eigenvalue of each component's symmetric part
            (A_k + A_k^T) / 2; a stable model has every entry < 0.
    """

    def __init__(self, message: str, max_eigenvalues=None):
        super().__init__(message)
        self.max_eigenvalues = max_eigenvalues


class ModelFormatError(CDSError, ValueError):
    """A model file that is not valid for its declared format and version."""


class ProtocolError(CDSError, ValueError):
    """A message that does not follow ``docs/protocol.md``: malformed, wrong type or length, NaN/inf, stale.

    Attributes:
        key: The key expression the message came on ("" when not known).
        seq: The rejected message's ``seq``, when it could be read (else None).
    """

    def __init__(self, message: str, key: str = "", seq: int | None = None):
        super().__init__(message)
        self.key = key
        self.seq = seq


class ConfigError(CDSError, ValueError):
    """An invalid configuration: the message names the offending key and the valid range."""
