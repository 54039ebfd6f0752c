"""Small rotation helpers (numpy only): quaternions are (x, y, z, w), unit norm."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["quat_to_matrix", "matrix_to_quat", "exp_so3", "log_so3", "project_to_so3"]


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w); batched over leading axes."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix (batched)."""
    R = np.asarray(R, float)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((len(flat), 4))
    for i, m in enumerate(flat):
        tr = np.trace(m)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        else:
            j = int(np.argmax(np.diag(m)))
            k, n = (j + 1) % 3, (j + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[j, j] - m[k, k] - m[n, n])
            q = [0.0, 0.0, 0.0, (m[n, k] - m[k, n]) / s]
            q[j] = 0.25 * s
            q[k] = (m[k, j] + m[j, k]) / s
            q[n] = (m[n, j] + m[j, n]) / s
        qa = np.array(q)
        out[i] = qa if qa[3] >= 0 else -qa
    return out.reshape(R.shape[:-2] + (4,))


def exp_so3(v) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues); shape (3,) -> (3, 3).

    Written on Python floats: it runs every control tick, where numpy's per-call
    overhead on 3x3 arrays costs several times the arithmetic.
    """
    x, y, z = np.asarray(v, float).reshape(3).tolist()
    t2 = x * x + y * y + z * z
    if t2 < 1e-16:  # second-order series: sin(t)/t -> 1, (1 - cos t)/t^2 -> 1/2
        a, b = 1.0, 0.5
    else:
        theta = math.sqrt(t2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / t2
    # I + a K + b K^2 with K = [v]x and K^2 = v v^T - |v|^2 I
    return np.array(
        [
            [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
            [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
            [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
        ]
    )


def log_so3(R) -> np.ndarray:
    """Axis-angle vector of a rotation matrix, angle in [0, pi]; (3, 3) -> (3,)."""
    R = np.asarray(R, float)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()  # floats: see exp_so3
    cos = min(1.0, max(-1.0, 0.5 * (r00 + r11 + r22 - 1.0)))
    theta = math.acos(cos)
    wx, wy, wz = r21 - r12, r02 - r20, r10 - r01
    if theta < 1e-6:
        return np.array([0.5 * wx, 0.5 * wy, 0.5 * wz])
    if np.pi - theta < 1e-4:
        w = np.array([wx, wy, wz])
        # Near pi: axis from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        j = int(np.argmax(axis))
        axis = B[j] / max(axis[j], 1e-12)
        axis /= np.linalg.norm(axis)
        if axis @ w < 0:
            axis = -axis
        return theta * axis
    k = theta / (2.0 * math.sin(theta))
    return np.array([k * wx, k * wy, k * wz])


def project_to_so3(M) -> np.ndarray:
    """The rotation nearest to M in the Frobenius norm (for averaging rotations)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
