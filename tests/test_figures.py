from cds_service.cli import main


def test_figures_are_written(tmp_path, capsys):
    assert main(["figures", "--out", str(tmp_path)]) == 0
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == [
        "fig3_gmms.png",
        "fig4_reproductions.png",
        "fig5_alpha_beta.png",
        "fig6_streamlines.png",
        "fig7_coupled_vs_uncoupled.png",
    ]
    assert all((tmp_path / n).stat().st_size > 20_000 for n in names)
    assert "wrote 5 figure(s)" in capsys.readouterr().out
