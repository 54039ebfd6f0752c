import json

from cds_service.cli import main


def test_demo_runs_end_to_end_in_a_reduced_mode(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--shapes", "Line", "--jobs", "1"]) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["lasa_streamlines.png", "streamlines_Line.png"]
    assert all((out / p).stat().st_size > 10_000 for p in pngs)
    assert (out / "models" / "Line.json").exists()
    metrics = json.loads((out / "lasa_metrics.json").read_text())
    assert metrics[0]["shape"] == "Line" and metrics[0]["stable"] is True
    assert "mean: SEDS (ours)" in capsys.readouterr().out
