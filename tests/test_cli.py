import json
import subprocess
import sys

import pytest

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


def test_cds_robot_lists_the_shipped_profiles_and_checks_one(capsys, tmp_path):
    pytest.importorskip("placo")
    assert main(["robot", "--list"]) == 0
    listed = capsys.readouterr().out
    assert [line.split()[0] for line in listed.splitlines()] == ["g1", "icub", "panda", "so101"]
    assert main(["robot", "--check", "panda"]) == 0
    printed = capsys.readouterr().out
    assert "panda: every check passed" in printed and "FAIL" not in printed
    from cds_service.kinematics.profile import load_profile

    far = tmp_path / "far.toml"  # objects 3 m away: the arm cannot reach them
    far.write_text(load_profile("panda").path.read_text().replace("object_x = [0.45, 0.55]", "object_x = [3.0, 3.1]"))
    assert main(["robot", "--check", str(far)]) == 1
    printed = capsys.readouterr().out
    assert "FAIL reach" in printed and "a check failed" in printed


def test_demonstrations_are_made_and_learned_in_a_robots_motor_space(tmp_path, capsys):
    from cds_service.cds.grasp_set import GraspSet

    demos, model = tmp_path / "demos", tmp_path / "panda.json"
    assert main(["generate-demos", "--robot", "panda", "-o", str(demos), "--unperturbed", "3", "--perturbed", "0"]) == 0
    assert main(["learn", "--robot", "panda", str(demos), "-o", str(model), "--no-alpha-beta", "--jobs", "1"]) == 0
    gs = GraspSet.load(model)
    assert set(gs.names) == {"power_palm_down", "power_palm_up", "pinch"}
    assert all(len(gs[g].final_fingers) == 1 for g in gs.names)  # the gripper's one motor
    # the iCub's checks refuse them by the motor count, naming the file and the field
    assert main(["learn", str(demos), "-o", str(tmp_path / "icub.json"), "--no-alpha-beta", "--jobs", "1"]) == 2
    assert "fingers: wrong shape" in capsys.readouterr().err
