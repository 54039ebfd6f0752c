import numpy as np
from scipy.spatial.transform import Rotation

from cds_service.cds.rotations import exp_so3, log_so3, matrix_to_quat, project_to_so3, quat_to_matrix


def test_against_scipy():
    r = Rotation.random(100, random_state=1)
    M = r.as_matrix()
    q = r.as_quat()
    q *= np.sign(q[:, 3:4])
    np.testing.assert_allclose(matrix_to_quat(M), q, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(q), M, atol=1e-12)
    for m, v in zip(M, r.as_rotvec(), strict=True):
        np.testing.assert_allclose(log_so3(m), v, atol=1e-9)
        np.testing.assert_allclose(exp_so3(v), m, atol=1e-12)


def test_small_and_near_pi_angles():
    for v in [np.zeros(3), np.array([1e-9, 0, 0]), np.array([0, 0, np.pi - 1e-6]), np.array([0, np.pi, 0])]:
        back = log_so3(exp_so3(v))
        np.testing.assert_allclose(exp_so3(back), exp_so3(v), atol=1e-9)


def test_projection_gives_the_nearest_rotation():
    R = exp_so3(np.array([0.3, -0.2, 0.5]))
    noisy = R + 1e-3 * np.random.default_rng(0).normal(size=(3, 3))
    P = project_to_so3(noisy)
    np.testing.assert_allclose(P @ P.T, np.eye(3), atol=1e-12)
    assert np.linalg.norm(P - R) < 3e-3
