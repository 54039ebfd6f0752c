"""Coupled Dynamical Systems (CDS), Shukla & Billard (RSS 2011).

Notation (followed throughout the package):

- ``xi_m``: state of the master sub-system, the hand position in the goal frame
  (hand minus grasp target) [m], so that it converges to 0.
- ``xi_s``: state of a slave sub-system in its goal frame: the finger motor angles
  minus the grasp's final posture [rad], or the hand orientation relative to the
  grasp orientation as an axis-angle vector [rad]. A CDS has one or more slaves.
- ``Psi``: the coupling function, R^{d_m} -> R^{d_c} with Psi(0) = 0 (eq. 2): the
  norm ||xi_m|| (default, as the paper uses on the robot) or the identity (the 2D
  example) or a user callable.
- Three mixtures per grasp g and slave: the master DS P(xi_m, xi_m_dot) (SEDS), the
  inference model P(Psi(xi_m), xi_s) with E[xi_s | 0] = 0 (eq. 3), and the slave
  DS P(xi_s, xi_s_dot) (SEDS).
- ``alpha``, ``beta`` > 0: speed and amplitude of the slave's reaction to a
  perturbation of the master.

Reproduction (Algorithm 1), one tick of length dt:

    xi_m_dot  = E[xi_m_dot | xi_m]                        increment master
    xi_m     <- xi_m + xi_m_dot dt                        (or measured)
    xi_s~     = E[xi_s | Psi(xi_m)]                       infer slave
    xi_s_dot  = E[xi_s_dot | beta (xi_s - xi_s~)]         increment slave
    xi_s     <- xi_s + alpha xi_s_dot dt

and the run has converged when ||xi_m_dot|| < epsilon and ||xi_s_dot|| < epsilon.
"""

from .alpha_beta import AlphaBetaModel, LinearFit, fit_trial_alpha_beta
from .coupling import Coupling, identity_coupling, norm_coupling
from .grasp_set import CDSController, Command, GraspModel, GraspSet, learn_grasp_set
from .learn import learn_cds
from .model import CDSModel, CDSState, CouplingParams, Slave, rollout, step

__all__ = [
    "AlphaBetaModel",
    "CDSController",
    "CDSModel",
    "CDSState",
    "Command",
    "Coupling",
    "CouplingParams",
    "GraspModel",
    "GraspSet",
    "LinearFit",
    "Slave",
    "fit_trial_alpha_beta",
    "learn_cds",
    "learn_grasp_set",
    "identity_coupling",
    "norm_coupling",
    "rollout",
    "step",
]
