import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    from cds_service.service.transport import free_loopback_port

    return free_loopback_port()


@pytest.fixture(scope="session")
def small_grasp_set_path(tmp_path_factory):
    """A small grasp set (power_palm_down, pinch, power_palm_up) learned once per test session, as a file."""
    from cds_service.cds.grasp_set import learn_grasp_set
    from cds_service.demos.generator import generate_trial

    trials = [
        generate_trial(g, random_state=300 + i, name=f"{g}_{i}")
        for g in ("power_palm_down", "pinch", "power_palm_up")
        for i in range(6)
    ]
    gs = learn_grasp_set(trials, random_state=0, fit_alpha_beta=False, stability_margin=1.0)
    path = tmp_path_factory.mktemp("models") / "grasp_set.json"
    gs.save(path)
    return path


@pytest.fixture(scope="session")
def small_grasp_set(small_grasp_set_path):
    from cds_service.cds.grasp_set import GraspSet

    return GraspSet.load(small_grasp_set_path)
