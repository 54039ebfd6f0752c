import json

from cds_service.experiments.showcase import run_cds_showcase, run_learning_showcase


def test_learning_and_cds_showcases_write_their_outputs(tmp_path, capsys):
    out = tmp_path / "demo"
    run_learning_showcase(out, shapes=("Line",))
    run_cds_showcase(out, n_unperturbed=6, n_perturbed=2)
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["lasa_streamlines.png", "streamlines_Line.png", "target_jump.png"]
    assert all((out / p).stat().st_size > 10_000 for p in pngs)
    assert (out / "models" / "Line.json").exists()
    metrics = json.loads((out / "lasa_metrics.json").read_text())
    assert metrics[0]["shape"] == "Line" and metrics[0]["stable"] is True
    names = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert len(names) == 9 and {"fig5_robot.png", "fig8_robot.png", "fig9_robot.png", "alpha_beta_profile.png"} <= set(
        names
    )
    assert "gain_vs_speed" in json.loads((out / "cds_summary.json").read_text())["alpha_beta"]
    assert (out / "grasp_set.json").is_file()
    summary = json.loads((out / "cds_summary.json").read_text())
    assert summary["target_jump"]["coupled"]["reopening_deg"] > summary["target_jump"]["uncoupled"]["reopening_deg"]
    assert summary["target_jump"]["coupled"]["final_distance_m"] < 0.005
    printed = capsys.readouterr().out
    assert "mean: SEDS (ours)" in printed and "target jump, coupled" in printed
