"""The recovery study of the alpha/beta fit (``cds bench alphabeta``), small."""

import json

import pytest

from cds_service.bench.alphabeta import TRUTH, format_report, run
from cds_service.cli import main


@pytest.fixture(scope="module")
def report():
    return run(trials=10, seed=7, jobs=1, progress=lambda _m: None)


def test_the_gain_relation_handed_to_the_trials_is_recovered(report):
    assert set(report) >= {"truth", "recovered", "ci95", "at_bounds", "null_slope_ci95", "trials"}
    assert len(report["trials"]) == 20
    lo, hi = report["ci95"]["gain"]["slope"]
    assert lo <= TRUTH["gain"]["slope"] <= hi
    assert report["gain_log_error_median"] < 0.1  # each trial's c within about 10 %
    assert report["recovered"]["gain"]["slope"] < 0 and report["recovered"]["gain"]["p_value"] < 0.05
    text = format_report(report)
    assert "c = alpha beta vs speed slope" in text and "null" in text


def test_the_cli_writes_the_json(tmp_path, capsys):
    path = tmp_path / "ab.json"
    assert main(["bench", "alphabeta", "--trials", "4", "--jobs", "1", "--json", str(path)]) == 0
    rep = json.loads(path.read_text())
    assert len(rep["trials"]) == 8 and "wrote" in capsys.readouterr().out


def test_the_trials_are_made_with_the_explicit_step_of_the_slave_they_run_on():
    """Algorithm 1's explicit step, c dt L <= 0.5, as the service runs it: a truth above it is clipped, and said so."""
    import numpy as np

    from cds_service.bench.alphabeta import _learn, make_trial
    from cds_service.cds.model import EXPLICIT_STEP_LIMIT

    gm = _learn(7, "power_palm_down")["power_palm_down"]
    limit = EXPLICIT_STEP_LIMIT / (0.01 * gm.cds.slave("fingers").lipschitz)
    for k in range(6):
        _, truth = make_trial(gm, np.random.default_rng(100 + k), related=k % 2 == 0, name=f"t{k}")
        assert truth["gain"] <= limit * (1 + 1e-12)
        assert truth["clipped"] in (True, False)


def test_several_seeds_give_one_line_each(tmp_path, capsys):
    path = tmp_path / "ab.json"
    assert (
        main(["bench", "alphabeta", "--trials", "4", "--seeds", "2", "--seed", "7", "--jobs", "1", "--json", str(path)])
        == 0
    )
    rep = json.loads(path.read_text())
    assert [r["seed"] for r in rep["repeats"]] == [7, 8]
    assert set(rep["repeats"][0]["inside"]) == {"gain_slope", "gain_intercept", "beta_slope", "beta_intercept"}
    out = capsys.readouterr().out
    assert "inside on 2 seeds" in out
    assert main(["bench", "alphabeta", "--seeds", "0"]) == 2
