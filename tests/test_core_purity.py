import subprocess
import sys


def test_the_core_imports_no_transport_simulation_or_plotting():
    code = (
        "import sys, cds_service.learning, cds_service.cds, cds_service.demos, cds_service.kinematics\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'zenoh', 'pybullet', 'placo', 'pinocchio', 'matplotlib'})\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
