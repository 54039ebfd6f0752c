"""The learning core: GMM (EM, BIC), GMR, SEDS, and the origin-constrained GMM.

Pure numpy/scipy: no transport, no simulation, no file opened behind your back
(model files are read and written only by the explicit ``save_model`` /
``load_model`` calls).
"""

from .constrained import fit_origin_gmm
from .gmm import EMResult, GaussianMixture, fit_gmm, kmeans_plusplus, select_gmm_bic
from .gmr import GMR
from .metrics import direction_error, dtw_distance, velocity_rmse
from .seds import OBJECTIVES, StabilityReport, StableDS, fit_seds
from .serialization import LabeledGMM, load_model, model_from_dict, model_to_dict, save_model

__all__ = [
    "GMR",
    "OBJECTIVES",
    "EMResult",
    "GaussianMixture",
    "LabeledGMM",
    "StabilityReport",
    "StableDS",
    "direction_error",
    "dtw_distance",
    "fit_gmm",
    "fit_origin_gmm",
    "fit_seds",
    "kmeans_plusplus",
    "load_model",
    "model_from_dict",
    "model_to_dict",
    "save_model",
    "select_gmm_bic",
    "velocity_rmse",
]
