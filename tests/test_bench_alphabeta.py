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
