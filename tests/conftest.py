import os

import numpy as np
import pytest

# The session's Ray (ray_cluster) authenticates by token, as a real cluster's nodes do; Ray
# reads the mode when it is imported, so it is set before any test imports it, and every
# driver process a test starts inherits it.
os.environ["RAY_AUTH_MODE"] = "token"
os.environ.pop("RAY_ADDRESS", None)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    from cds_service.service.session import free_loopback_port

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


@pytest.fixture(scope="session")
def ray_cluster():
    """The session's one Ray: two nodes of one CPU each on this machine, as ``ray start`` makes them.

    Every test that runs trials on Ray joins it: in this process (:func:`ray_driver`) or as
    a driver process of its own (``--address``, ``RAY_ADDRESS``), so Ray starts once a session.
    """
    pytest.importorskip("ray")
    from cds_service.parallel import LocalCluster

    with LocalCluster(cpus=1) as cluster:
        cluster.add_node(cpus=1)
        cluster.wait_for(2)
        yield cluster


@pytest.fixture(scope="session")
def ray_driver(ray_cluster):
    """This process joined to the session's cluster as a driver."""
    import ray

    from cds_service import parallel

    parallel.init(address=ray_cluster.address)
    yield ray_cluster
    ray.shutdown()


def pytest_collection_modifyitems(config, items):
    """With ``-n`` (pytest-xdist, ``--dist loadgroup``), every test on the session's Ray runs in one worker.

    So the cluster starts once however many workers there are, and its two CPUs are not
    shared with a second test of its own.
    """
    for item in items:
        if "ray_cluster" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("ray"))
