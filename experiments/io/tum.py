"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, for planar poses.

A planar pose ``[x, y, phi]`` is written with ``tz = 0`` and the quaternion of a rotation by
``phi`` about +z: ``(qx, qy, qz, qw) = (0, 0, sin(phi/2), cos(phi/2))``. Reading accepts any
unit quaternion and keeps its yaw, ``phi = atan2(2 (qw qz + qx qy), 1 - 2 (qy^2 + qz^2))``;
lines starting with ``#`` are comments. Tools such as ``evo`` read these files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.errors import UserError
from experiments.io.text import finite_numbers, read_text

__all__ = ["read_tum", "write_tum"]


def write_tum(path, timestamps, poses, header: str = "") -> None:
    """Write planar poses as a TUM file.

    Args:
        path: output file.
        timestamps: ``(T,)`` seconds (or step indices).
        poses: ``(T, 3)`` ``[x, y, phi]``.
        header: optional comment lines.
    """
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != t.shape[0]:
        raise ValueError(f"need timestamps (T,) and poses (T, 3), got {t.shape} and {p.shape}")
    half = 0.5 * p[:, 2]
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    lines.append("# timestamp tx ty tz qx qy qz qw")
    for ti, (x, y, _), qz, qw in zip(t, p, np.sin(half), np.cos(half)):
        lines.append(f"{ti:.6f} {x:.9f} {y:.9f} 0 0 0 {qz:.12f} {qw:.12f}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file as planar poses.

    Returns:
        ``(timestamps (T,), poses (T, 3))`` float64, phi in (-pi, pi].

    Raises:
        UserError: a missing file, a line without 8 numbers, a quaternion far from unit norm.
    """
    path = Path(path)
    rows = []
    for lineno, line in enumerate(read_text(path, "trajectory file").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        values = finite_numbers(line.replace(",", " ").split(), 8)
        if values is None:
            raise UserError(f"{path}: line {lineno}: expected 8 numbers "
                            f"'timestamp tx ty tz qx qy qz qw', got {line!r}")
        rows.append(values)
    if not rows:
        raise UserError(f"{path}: no poses")
    a = np.asarray(rows)
    qx, qy, qz, qw = a[:, 4], a[:, 5], a[:, 6], a[:, 7]
    norm = np.sqrt(qx**2 + qy**2 + qz**2 + qw**2)
    bad = np.abs(norm - 1.0) > 1e-3
    if np.any(bad):
        i = int(np.argmax(bad))
        raise UserError(f"{path}: pose {i + 1}: quaternion norm {norm[i]:.4f} is not 1")
    phi = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy**2 + qz**2))
    phi = np.where(phi <= -np.pi, phi + 2 * np.pi, phi)
    return a[:, 0], np.stack([a[:, 1], a[:, 2], phi], axis=1)
