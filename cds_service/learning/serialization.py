"""JSON model files (format ``cds-gmm``, version 1), documented in docs/model-format.md.

Floats are written with Python's shortest round-trip representation, so
``load(save(model))`` reproduces every array bit for bit.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import ModelFormatError
from .gmm import GaussianMixture
from .seds import StableDS

__all__ = ["FORMAT", "VERSION", "model_to_dict", "model_from_dict", "save_model", "load_model", "LabeledGMM"]

FORMAT = "cds-gmm"
VERSION = 1


class LabeledGMM:
    """A joint GMM with the input/output split used to regress it.

    Attributes:
        gmm: The mixture.
        input_dims: Conditioning dimensions.
        output_dims: Regressed dimensions.
        attractor: Where E[y | x] vanishes by construction (or None).
        meta: Free-form JSON-ready information (fit statistics, names).
    """

    def __init__(self, gmm: GaussianMixture, input_dims, output_dims, attractor=None, meta=None):
        self.gmm = gmm
        self.input_dims = [int(i) for i in input_dims]
        self.output_dims = [int(i) for i in output_dims]
        self.attractor = None if attractor is None else np.asarray(attractor, float)
        self.meta = dict(meta or {})


def _nested(a: np.ndarray):
    return np.asarray(a, float).tolist()


def model_to_dict(model) -> dict:
    """The JSON-ready dict of a :class:`StableDS` or :class:`LabeledGMM`."""
    if isinstance(model, StableDS):
        gmm = model.to_gmm()
        d = model.n_dims
        return {
            "format": FORMAT,
            "version": VERSION,
            "kind": "seds",
            "priors": _nested(gmm.priors),
            "means": _nested(gmm.means),
            "covariances": _nested(gmm.covariances),
            "input_dims": list(range(d)),
            "output_dims": list(range(d, 2 * d)),
            "attractor": _nested(model.attractor),
            "dynamics": {"A": _nested(model.A), "noise": _nested(model.noise)},
            "stability": model.stability().as_dict(),
            "fit_info": _json_safe(model.fit_info),
        }
    if isinstance(model, LabeledGMM):
        return {
            "format": FORMAT,
            "version": VERSION,
            "kind": "gmm",
            "priors": _nested(model.gmm.priors),
            "means": _nested(model.gmm.means),
            "covariances": _nested(model.gmm.covariances),
            "input_dims": model.input_dims,
            "output_dims": model.output_dims,
            "attractor": None if model.attractor is None else _nested(model.attractor),
            "meta": _json_safe(model.meta),
        }
    raise ModelFormatError(f"cannot serialise a {type(model).__name__}; expected StableDS or LabeledGMM")


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


def _array(data: dict, key: str, ndim: int, where: str) -> np.ndarray:
    if key not in data:
        raise ModelFormatError(f"{where}: missing field {key!r}")
    try:
        arr = np.asarray(data[key], dtype=float)
    except (TypeError, ValueError):
        raise ModelFormatError(f"{where}: field {key!r} is not a numeric array") from None
    if arr.ndim != ndim:
        raise ModelFormatError(f"{where}: field {key!r} must be a {ndim}-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelFormatError(f"{where}: field {key!r} holds NaN or inf")
    return arr


def model_from_dict(data: dict, where: str = "model"):
    """Rebuild a model from :func:`model_to_dict` output, validating every field.

    Raises:
        ModelFormatError: wrong format/version, missing or malformed fields, or a
            SEDS model whose covariances disagree with its gains.
    """
    if not isinstance(data, dict):
        raise ModelFormatError(f"{where}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise ModelFormatError(f"{where}: format must be {FORMAT!r}, got {data.get('format')!r}")
    if data.get("version") != VERSION:
        raise ModelFormatError(
            f"{where}: unsupported version {data.get('version')!r}; this build reads version {VERSION}"
        )
    priors = _array(data, "priors", 1, where)
    means = _array(data, "means", 2, where)
    covs = _array(data, "covariances", 3, where)
    try:
        gmm = GaussianMixture(priors, means, covs)
    except Exception as exc:  # noqa: BLE001 - re-raised as a format error with context
        raise ModelFormatError(f"{where}: invalid mixture: {exc}") from None
    inp = [int(i) for i in data.get("input_dims", [])]
    out = [int(i) for i in data.get("output_dims", [])]
    kind = data.get("kind", "gmm")
    if kind == "seds":
        dyn = data.get("dynamics")
        if not isinstance(dyn, dict):
            raise ModelFormatError(f"{where}: a seds model needs a 'dynamics' object with 'A' and 'noise'")
        A = _array(dyn, "A", 3, where + ".dynamics")
        noise = _array(dyn, "noise", 3, where + ".dynamics")
        d = A.shape[1]
        if inp != list(range(d)) or out != list(range(d, 2 * d)):
            raise ModelFormatError(f"{where}: a seds model has input_dims 0..{d - 1} and output_dims {d}..{2 * d - 1}")
        att = _array(data, "attractor", 1, where)
        k = gmm.n_components
        model = StableDS(
            priors=priors,
            means=means[:, :d],
            covariances=covs[:, :d, :d],
            A=A,
            attractor=att,
            noise=noise,
            fit_info=dict(data.get("fit_info") or {}),
        )
        rebuilt = model.to_gmm()
        tol = 1e-8 * (1.0 + np.abs(covs).max())
        if np.abs(rebuilt.covariances - covs).max() > tol or np.abs(rebuilt.means - means).max() > 1e-8 * (
            1.0 + np.abs(means).max()
        ):
            raise ModelFormatError(f"{where}: covariances or means disagree with dynamics.A ({k} components)")
        return model
    if kind == "gmm":
        attractor = None if data.get("attractor") is None else _array(data, "attractor", 1, where)
        return LabeledGMM(gmm, inp, out, attractor, data.get("meta"))
    raise ModelFormatError(f"{where}: unknown kind {kind!r}; expected 'seds' or 'gmm'")


def save_model(path, model) -> Path:
    """Write a model file; returns the path."""
    path = Path(path)
    path.write_text(json.dumps(model_to_dict(model), indent=1) + "\n")
    return path


def load_model(path):
    """Read a model file written by :func:`save_model`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ModelFormatError(f"{path}: not valid JSON: {exc}") from None
    return model_from_dict(data, where=str(path))
