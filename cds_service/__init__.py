"""cds_service: Coupled Dynamical Systems for reach-and-grasp under perturbations.

An implementation of Shukla & Billard, "Coupled dynamical system based hand-arm
grasp planning under real-time perturbations" (RSS 2011). The package follows
the data's path:

    datasets -> learning (gmm, gmr, seds, constrained) -> cds -> kinematics -> service -> clients

The core (``learning``, ``cds``, ``kinematics``) is pure Python/numpy and never
imports transport or simulation packages.
"""

from .errors import (
    CDSError,
    DataError,
    ModelFormatError,
    ObjectiveError,
    ParameterError,
    ShapeError,
    StabilityError,
)

__version__ = "0.1.0"

__all__ = [
    "CDSError",
    "DataError",
    "ModelFormatError",
    "ObjectiveError",
    "ParameterError",
    "ShapeError",
    "StabilityError",
    "__version__",
]
