"""Whole-system experiments, the top layer: what the project runs to show and measure the CDS.

- :mod:`.demo`: ``cds demo``, every scenario in every mode in PyBullet, with results, plots and GIFs;
- :mod:`.rig`: a service and a PyBullet client in one process (the demo's and the tests' set-up);
- :mod:`.showcase`: the learning showcase (LASA) and the CDS showcase of ``cds demo --lasa``;
- :mod:`.figures`, :mod:`.robot_figures`: the paper's figures (``cds figures``).

They use every layer below (learning, cds, kinematics, demos, service, sim); nothing
below imports them.
"""
