"""cds_service: Coupled Dynamical Systems for reach-and-grasp under perturbations.

An implementation of Shukla & Billard, "Coupled dynamical system based hand-arm
grasp planning under real-time perturbations" (RSS 2011). The package follows
the data's path, and each layer imports only the layers below it
(``tests/test_layers.py`` fails on an upward or circular import):

    learning, datasets -> cds -> kinematics -> demos -> service -> sim -> experiments, bench, cli
    (gmm, gmr, seds,      (CDS, grasp   (robot, IK)  (format,    (loop, Zenoh,  (PyBullet  (demo, rig,
     constrained)          set, alpha/beta)           generator)  ROS 2, MCAP,   world and  showcase,
                                                                  live view)     scenarios) figures)

The core (``learning``, ``cds``, ``kinematics``) is pure Python/numpy and never
imports transport or simulation packages.

Frames. ``world`` is the robot's root frame (targets and commands are in it);
``task`` is the frame the demonstrations were recorded in (the world turned by
``[service] task_frame_yaw_deg`` about z); ``goal`` is a CDS's goal frame (centred on
the target, :mod:`cds_service.cds.goal_frame`). A name says which frame a quantity
is in and what it is of: ``p_world_target`` (a position in the world), ``R_world_task``
(the task frame's axes in the world: ``p_world = R_world_task @ p_task``),
``p_task_hand``. Names carry their frame where frames meet (the service loop, between
world and task); a module that works in one frame says which at its top and keeps
plain names (the CDS in its goal frame uses the paper's ``xi_m``, ``xi_s``,
``R_goal``; the simulation and the IK work in the world), and public arguments keep
plain names (``position``, ``rotation``) with their frame in the docstring. The robot's URDF ships as package data
(``cds robot --urdf-out FILE`` exports it with absolute mesh paths).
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
