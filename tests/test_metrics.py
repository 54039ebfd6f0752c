import numpy as np

from cds_service.learning.metrics import direction_error, dtw_distance, velocity_rmse


def brute_dtw(a, b):
    n, m = len(a), len(b)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            D[i, j] = np.linalg.norm(a[i - 1] - b[j - 1]) + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    return D[n, m]


def test_dtw_matches_the_textbook_recurrence(rng):
    for n, m in [(1, 1), (5, 9), (13, 4), (20, 20)]:
        a, b = rng.normal(size=(n, 2)), rng.normal(size=(m, 2))
        assert np.isclose(dtw_distance(a, b), brute_dtw(a, b))


def test_dtw_of_a_path_with_itself_and_with_a_resampled_copy():
    t = np.linspace(0, 1, 50)
    path = np.column_stack([t, t**2])
    assert dtw_distance(path, path) == 0.0
    assert dtw_distance(path, np.repeat(path, 2, axis=0)) == 0.0


def test_rmse_and_direction_error():
    v = np.array([[1.0, 0.0], [0.0, 2.0]])
    assert velocity_rmse(v, v) == 0.0
    assert np.isclose(velocity_rmse(v + [[1.0, 1.0], [0.0, 0.0]], v), 0.5)
    assert direction_error(v, v) == 0.0
    assert np.isclose(direction_error(-v, v), 2.0)
    assert np.isclose(direction_error(np.array([[0.0, 1.0]]), np.array([[1.0, 0.0]])), 1.0)
    assert direction_error(np.zeros((1, 2)), np.array([[1.0, 0.0]])) == 0.0
