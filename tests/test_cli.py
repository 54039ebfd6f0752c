import json
import subprocess
import sys

from cds_service.cli import main


def test_bench_lasa_json_on_one_small_shape(tmp_path, capsys):
    out = tmp_path / "lasa.json"
    models = tmp_path / "models"
    assert main(["bench", "lasa", "--shapes", "Line", "--json", str(out), "--models-out", str(models)]) == 0
    records = json.loads(out.read_text())
    assert len(records) == 1
    rec = records[0]
    for key in (
        "shape",
        "K",
        "rmse_train",
        "rmse_test",
        "edot_train",
        "edot_test",
        "dtw_train",
        "dtw_test",
        "fit_seconds",
        "stable",
    ):
        assert key in rec
    assert rec["shape"] == "Line" and rec["stable"] is True and rec["K"] >= 1
    assert rec["rmse_train"] > 0 and rec["dtw_test"] > 0
    assert (models / "Line.json").exists()
    printed = capsys.readouterr().out
    assert "mean: SEDS reference" in printed and "mean: GMR baseline" in printed


def test_unknown_shape_is_a_clear_error(capsys):
    assert main(["bench", "lasa", "--shapes", "Circle"]) == 2
    assert "unknown LASA shape 'Circle'" in capsys.readouterr().err


def test_module_entry_point_shows_help():
    res = subprocess.run([sys.executable, "-m", "cds_service", "--help"], capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "bench" in res.stdout and "demo" in res.stdout
