"""Small rigid-transform functions (4x4 homogeneous matrices, mm)."""

from __future__ import annotations

import numpy as np


def rotation_about(axis: tuple[float, float, float] | np.ndarray, angle_deg: float) -> np.ndarray:
    """3x3 rotation by ``angle_deg`` about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    t = np.radians(angle_deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)


def rigid(rotation: np.ndarray, translation: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def invert(m: np.ndarray) -> np.ndarray:
    r, t = m[:3, :3], m[:3, 3]
    return rigid(r.T, -r.T @ t)


def apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Transform (N, 3) points (or one (3,) point) by the 4x4 ``m``."""
    p = np.asarray(points, dtype=float)
    return p @ m[:3, :3].T + m[:3, 3]


def kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform mapping ``source`` (N, 3) onto ``target`` (N, 3) (Arun/Kabsch)."""
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    h = (source - cs).T @ (target - ct)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rigid(r, ct - r @ cs)


def is_rigid(m: np.ndarray, tol: float = 1e-6) -> bool:
    m = np.asarray(m, dtype=float)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        return False
    r = m[:3, :3]
    return bool(
        np.allclose(r.T @ r, np.eye(3), atol=tol)
        and abs(np.linalg.det(r) - 1) < tol
        and np.allclose(m[3], [0, 0, 0, 1], atol=tol)
    )


def frame_facing(z_axis: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Rotation whose z column is ``z_axis`` and whose x column is ``toward`` projected off z."""
    z = z_axis / np.linalg.norm(z_axis)
    x = toward - np.dot(toward, z) * z
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])
