"""The recovery study of the alpha/beta fit (``cds bench alphabeta``), small."""

import json

import pytest

from cds_service.bench.alphabeta import TRUTH, format_report, run
from cds_service.cds.alpha_beta import LinearFit
from cds_service.cli import main


@pytest.fixture(scope="module")
def report():
    return run(trials=10, seed=7, progress=lambda _m: None)


def test_the_gain_relation_handed_to_the_trials_is_recovered(report):
    assert set(report) >= {"truth", "recovered", "ci95", "at_bounds", "null_slope_ci95", "trials"}
    assert len(report["trials"]) == 20
    # On 10 trials the drawn c's own slope wanders from the truth's (-3.45 to -3.52 over the BLAS
    # kernels): the fit must give back the slope of what it was handed, inside a sensible interval.
    # Whether the truth lies inside is a 95 % event, counted by `cds bench alphabeta --seeds`.
    related = [r for r in report["trials"] if r["trial"].startswith("related")]
    handed = LinearFit.fit([r["mean_speed"] for r in related], [r["truth"]["gain"] for r in related]).slope
    recovered = report["recovered"]["gain"]["slope"]
    lo, hi = report["ci95"]["gain"]["slope"]
    assert abs(recovered - handed) < 0.3 and lo < recovered < hi and hi - lo < 2.0
    assert abs(recovered - TRUTH["gain"]["slope"]) < 1.0
    assert report["gain_log_error_median"] < 0.1  # each trial's c within about 10 %
    assert report["recovered"]["gain"]["slope"] < 0 and report["recovered"]["gain"]["p_value"] < 0.05
    # A jump away re-opens: the fingers start more closed than xi_s~ asks, on the side of the
    # attractor opposite to the one every demonstration closed from.
    assert report["error_alignment_median"] < -0.5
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

    from cds_service.bench.alphabeta import learn_models, make_trial
    from cds_service.cds.model import EXPLICIT_STEP_LIMIT

    gm = learn_models(7, "power_palm_down")["power_palm_down"]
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


def test_the_intervals_cover_a_zero_slope_about_95_percent_of_the_time():
    """The studentised bootstrap on the null's design: 40 trials, c drawn independently of the speed.

    Coverage over 300 independent draws; a 95 % interval covers 0 on 95 % of them
    (binomial sd 1.3 %), the percentile interval on about 93 %.
    """
    import numpy as np

    from cds_service.bench.alphabeta import bootstrap_ci

    rng = np.random.default_rng(2024)
    covered = 0
    for _ in range(300):
        speed, gain = rng.uniform(0.25, 0.65, 40), rng.uniform(0.4, 2.6, 40)
        lo, hi = bootstrap_ci(speed, gain, rng, n=500)["slope"]
        covered += lo <= 0.0 <= hi
    assert 0.91 <= covered / 300 <= 0.99


def test_an_exact_line_gives_a_point_interval_and_too_few_trials_an_error():
    import numpy as np

    from cds_service.bench.alphabeta import bootstrap_ci
    from cds_service.errors import ParameterError

    rng = np.random.default_rng(0)
    x = np.linspace(0.2, 0.6, 10)
    ci = bootstrap_ci(x, 3.0 - 3.0 * x, rng)
    assert np.allclose(ci["slope"], [-3.0, -3.0]) and np.allclose(ci["intercept"], [3.0, 3.0])
    with pytest.raises(ParameterError, match="at least 3 trials"):
        bootstrap_ci([0.3, 0.3, 0.3], [1.0, 2.0, 3.0], rng)
