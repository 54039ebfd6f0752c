"""`cds demo` end to end in a reduced mode: learning skipped (a small grasp set), one trial per scenario and mode."""

import json
import shutil
import subprocess
import sys

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("zenoh")


def _on(cluster) -> dict:
    """The environment of a command that runs its trials on the session's Ray cluster."""
    return cluster.env | {"RAY_ADDRESS": cluster.address, "MPLBACKEND": "Agg"}


def test_demo_runs_end_to_end_and_writes_its_outputs(tmp_path, small_grasp_set_path, ray_cluster):
    out = tmp_path / "demo"
    out.mkdir()
    shutil.copy(small_grasp_set_path, out / "grasp_set.json")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cds_service",
            "demo",
            "--out",
            str(out),
            "--trials",
            "1",
            "--scenarios",
            "target_jump,held_hand",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=_on(ray_cluster),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "success" in r.stdout and "premature" in r.stdout
    results = json.loads((out / "results.json").read_text())
    trials = json.loads((out / "trials.json").read_text())
    assert set(results) == {"target_jump", "held_hand"}
    assert len(trials) == 6 and {t["mode"] for t in trials} == {"coupled", "uncoupled", "clocked"}
    assert {t["seed"] for t in trials} == {50000}  # the held-out seeds by default
    # Every figure of results.json is what its trials say.
    for scenario, modes in results.items():
        assert set(modes) == {"coupled", "uncoupled", "clocked"}
        for mode, cell in modes.items():
            (t,) = [t for t in trials if t["scenario"] == scenario and t["mode"] == mode]
            assert cell["trials"] == 1
            assert cell["successes"] == int(t["success"]) and cell["premature_closures"] == int(t["premature_closure"])
            assert cell["mean_time_to_grasp_s"] == t["time_to_grasp_s"]
            assert cell["reopen_mm_mean"] == t["reopen_mm"] and cell["reopen_rad_median"] == t["reopen_rad"]
            if t["onset_s"] is None:  # the perturbation never came (the object knocked off before it): said so
                assert t["note"] and t["reopen_rad"] is None and cell["reopened"] == cell["reopened_untouched"] == 0
                continue
            assert t["reopen_at_least"] == 0.05  # the iCub profile's threshold on its index proximal joint [rad]
            assert (
                cell["reopened_untouched"] == int(t["reopen_free_mm"] >= 5.0) and t["reopen_free_mm"] <= t["reopen_mm"]
            )
            assert cell["reopened"] == int(t["reopen_rad"] >= 0.05)
            assert cell["reopened_twice"] == int(t["reopen_rad"] >= 2 * t["reopen_at_least"])
            speed = t["speed_before_m_s"]
            assert cell["speed_before_m_s"] == [speed, speed] and 0.05 < speed < 2.0
            explicit = t["explicit_ticks"] / t["ticks_after_onset"] if mode == "coupled" else None
            assert cell["explicit_step_share"] == explicit
    assert json.loads((out / "run.json").read_text())["tuning_seeds"] == [1000, 29999]
    for name in (
        "fingers_vs_time.png",
        "hand_path_target_jump.png",
        "reopening_target_jump.png",
        "snapshot_target_jump_coupled.png",
        "target_jump.gif",
        "held_hand.gif",
    ):
        assert (out / name).stat().st_size > 1000
    # The animation: a 480 x 360 panel a mode, camera on the hand, the aperture's strip under each.
    from PIL import Image

    from cds_service.experiments.demo import STRIP_PX

    with Image.open(out / "target_jump.gif") as gif:
        assert gif.size == (3 * 480, 360 + STRIP_PX) and gif.n_frames > 20
    # The time to grasp is the physics' in every mode: a trial that held its object has one, one that did not none.
    for t in trials:
        assert (t["time_to_grasp_s"] is not None) == bool(t["success"]), t


def test_the_catch_bench_reports_every_flight_it_ran(tmp_path, small_grasp_set_path, ray_cluster):
    out = tmp_path / "catch"
    r = subprocess.run(
        [sys.executable, "-m", "cds_service", "bench", "catch", "--model", str(small_grasp_set_path), "--out", str(out),
         "--flights", "1.2", "--trials", "1", "--modes", "coupled"],
        capture_output=True, text=True, timeout=600, env=_on(ray_cluster),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    cells = json.loads((out / "catch.json").read_text())["cells"]
    (cell,) = cells.values()
    c = cell["coupled"]
    assert c["scenario"] == "falling_object" and c["params"] == {"flight_s": 1.2} and c["flight_s"] == [1.2, 1.2]
    row = f"| 1.20 s | {c['successes']}/1 | {c['premature_closures']}/1 | {c['palm_up_before_contact']}/1 |"
    assert row in (out / "catch.md").read_text()


def test_a_cell_with_a_bad_parameter_is_refused_before_anything_runs(tmp_path, small_grasp_set_path):
    from cds_service.errors import CDSError
    from cds_service.experiments.demo import Cell, run_cells

    with pytest.raises(CDSError, match="unknown scenario parameter"):
        run_cells(small_grasp_set_path, tmp_path, [Cell("x", "reach", {"speed": 2.0}, 1)])
    assert not list(tmp_path.iterdir())  # no worker started, nothing written
