import json

from cds_service.cli import main


def test_demo_runs_end_to_end_in_a_reduced_mode(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--shapes", "Line", "--jobs", "1", "--cds-trials", "6", "--cds-perturbed", "2"]
    assert main(args) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["lasa_streamlines.png", "streamlines_Line.png", "target_jump.png"]
    assert all((out / p).stat().st_size > 10_000 for p in pngs)
    assert (out / "models" / "Line.json").exists()
    metrics = json.loads((out / "lasa_metrics.json").read_text())
    assert metrics[0]["shape"] == "Line" and metrics[0]["stable"] is True
    assert len(list((out / "figures").glob("fig*.png"))) == 5
    summary = json.loads((out / "cds_summary.json").read_text())
    assert summary["target_jump"]["coupled"]["reopening_deg"] > summary["target_jump"]["uncoupled"]["reopening_deg"]
    assert summary["target_jump"]["coupled"]["final_distance_m"] < 0.005
    printed = capsys.readouterr().out
    assert "mean: SEDS (ours)" in printed and "target jump, coupled" in printed
