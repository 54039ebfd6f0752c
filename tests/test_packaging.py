"""A wheel of the package carries the robot: a plain (not editable) install finds and exports its URDF."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_wheel_install_loads_and_exports_the_robot(tmp_path):
    wheels, site = tmp_path / "wheels", tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "-w", str(wheels), str(ROOT)], check=True)
    (wheel,) = wheels.glob("cds_service-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True)
    env = dict(os.environ, PYTHONPATH=str(site))
    probe = (
        "import sys\n"
        "from cds_service.kinematics.robot_model import load_description, robot_urdf_path\n"
        "path = robot_urdf_path()\n"
        "assert str(path).startswith(sys.argv[1]), path\n"
        "print(load_description().n_joints)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe, str(site)], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "60"
    urdf = tmp_path / "icub.urdf"
    subprocess.run(
        [sys.executable, "-m", "cds_service", "robot", "--urdf-out", str(urdf)], cwd=tmp_path, env=env, check=True
    )
    text = urdf.read_text()
    assert "package://" not in text and text.count("<joint ") > 60
