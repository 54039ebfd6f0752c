import json

import numpy as np
import pytest

from cds_service.errors import ModelFormatError
from cds_service.learning.constrained import fit_origin_gmm
from cds_service.learning.seds import StableDS, fit_seds
from cds_service.learning.serialization import LabeledGMM, load_model, model_to_dict, save_model


@pytest.fixture(scope="module")
def seds_model():
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, size=(300, 3))
    V = -X @ np.array([[1.0, 0.5, 0.0], [-0.5, 1.0, 0.0], [0.0, 0.0, 2.0]]).T
    return fit_seds(X + 0.1, V, 2, attractor=[0.1, 0.1, 0.1], max_iter=60)


def test_seds_round_trip_is_exact(tmp_path, seds_model):
    path = save_model(tmp_path / "m.json", seds_model)
    loaded = load_model(path)
    assert isinstance(loaded, StableDS)
    for name in ("priors", "means", "covariances", "A", "attractor", "noise"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(seds_model, name))
    X = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_array_equal(loaded.velocity(X), seds_model.velocity(X))
    assert save_model(tmp_path / "again.json", loaded).read_text() == path.read_text()


def test_file_has_the_documented_fields(tmp_path, seds_model):
    data = json.loads(save_model(tmp_path / "m.json", seds_model).read_text())
    assert data["format"] == "cds-gmm" and data["version"] == 1 and data["kind"] == "seds"
    assert np.shape(data["priors"]) == (2,)
    assert np.shape(data["means"]) == (2, 6)
    assert np.shape(data["covariances"]) == (2, 6, 6)
    assert data["input_dims"] == [0, 1, 2] and data["output_dims"] == [3, 4, 5]
    assert data["attractor"] == [0.1, 0.1, 0.1]
    assert data["stability"]["stable"] is True


def test_gmm_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (200, 1))
    model = fit_origin_gmm(x, np.hstack([x**2, -x]), 2, random_state=0)
    loaded = load_model(save_model(tmp_path / "g.json", model))
    assert isinstance(loaded, LabeledGMM)
    np.testing.assert_array_equal(loaded.gmm.covariances, model.gmm.covariances)
    np.testing.assert_array_equal(loaded.gmm.means, model.gmm.means)
    assert loaded.input_dims == [0] and loaded.output_dims == [1, 2]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format="other"), "format must be 'cds-gmm'"),
        (lambda d: d.update(version=2), "unsupported version 2"),
        (lambda d: d.pop("priors"), "missing field 'priors'"),
        (lambda d: d.update(means="x"), "'means' is not a numeric array"),
        (lambda d: d["covariances"][0][0].__setitem__(0, float("nan")), "NaN or inf"),
        (lambda d: d["dynamics"]["A"][0][0].__setitem__(0, 5.0), "disagree with dynamics.A"),
        (lambda d: d.update(kind="spline"), "unknown kind 'spline'"),
    ],
)
def test_bad_files_are_refused_with_the_reason(tmp_path, seds_model, edit, message):
    data = model_to_dict(seds_model)
    edit(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFormatError, match=message):
        load_model(path)


def test_not_json(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{nope")
    with pytest.raises(ModelFormatError, match="not valid JSON"):
        load_model(path)
