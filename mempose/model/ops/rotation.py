"""Rotation ops: the AG-Pose 6D -> 3x3 mapping and a geodesic angle, each with a NumPy twin.

Conventions
-----------
* Rotation matrices act on **column** vectors: ``p_cam = R @ p_obj``. The columns of ``R`` are the
  object's x, y and z axes expressed in the camera frame.
* The 6D vector is ``(a, b)`` with ``a = rot6d[..., 0:3]`` and ``b = rot6d[..., 3:6]``. Unlike Zhou et
  al. (who normalise the *first* vector), AG-Pose takes the **second** vector ``b`` as the object
  y-axis, which is the symmetry axis of the NOCS categories (bottle, bowl, can, mug):

      y = b / |b|,   z = normalise(a x y),   x = y x z,   R = [x | y | z]  (columns)

  so ``R`` is orthonormal with det +1, and ``a`` only fixes the roll about ``y``.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "ortho6d_to_rotation",
    "ortho6d_to_rotation_numpy",
    "rotation_angle_deg",
    "rotation_angle_deg_numpy",
]


def _normalise(vec: torch.Tensor, eps: float) -> torch.Tensor:
    """``vec / max(|vec|, eps)`` over the last axis.

    Clamping the squared norm at ``eps**2`` before the square root gives exactly the same value as
    clamping the norm at ``eps`` but keeps the gradient finite at the zero vector.
    """
    sq_norm = (vec * vec).sum(dim=-1, keepdim=True)
    return vec / sq_norm.clamp_min(eps * eps).sqrt()


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Cross product over the last axis (size 3), written out so that it exports to any opset."""
    ux, uy, uz = u.unbind(dim=-1)
    vx, vy, vz = v.unbind(dim=-1)
    return torch.stack((uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx), dim=-1)


def ortho6d_to_rotation(rot6d: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Map a 6D rotation representation to a rotation matrix (AG-Pose ``Ortho6d2Mat``).

    Args:
        rot6d: (..., 6) raw network output ``(a, b)``; ``b = rot6d[..., 3:]`` becomes the y-axis.
        eps: lower bound on the vector norms (AG-Pose uses 1e-8).

    Returns:
        (..., 3, 3) rotation matrices with **columns** ``x, y, z`` (column-vector convention,
        ``p_cam = R @ p_obj``), orthonormal with det +1 whenever ``a`` and ``b`` are not parallel.
    """
    a = rot6d[..., 0:3]
    b = rot6d[..., 3:6]
    y_axis = _normalise(b, eps)
    z_axis = _normalise(_cross(a, y_axis), eps)
    # y and z are unit and orthogonal, so x needs no normalisation.
    x_axis = _cross(y_axis, z_axis)
    return torch.stack((x_axis, y_axis, z_axis), dim=-1)


def ortho6d_to_rotation_numpy(rot6d: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """Naive reference twin of :func:`ortho6d_to_rotation`: one sample at a time in float64.

    Args:
        rot6d: (..., 6) array.

    Returns:
        (..., 3, 3) float64 array, columns ``x, y, z``.
    """
    rot6d = np.asarray(rot6d, dtype=np.float64)
    flat = rot6d.reshape(-1, 6)
    out = np.zeros((flat.shape[0], 3, 3), dtype=np.float64)
    for i in range(flat.shape[0]):
        a, b = flat[i, :3], flat[i, 3:]
        y_axis = b / max(np.linalg.norm(b), eps)
        z_raw = np.cross(a, y_axis)
        z_axis = z_raw / max(np.linalg.norm(z_raw), eps)
        x_axis = np.cross(y_axis, z_axis)
        out[i, :, 0] = x_axis
        out[i, :, 1] = y_axis
        out[i, :, 2] = z_axis
    return out.reshape(rot6d.shape[:-1] + (3, 3))


def rotation_angle_deg(rot_a: torch.Tensor, rot_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between two rotations, in degrees.

    Args:
        rot_a: (..., 3, 3) rotation matrices.
        rot_b: (..., 3, 3) rotation matrices (broadcastable with ``rot_a``).

    Returns:
        (...,) angle of ``rot_a^T @ rot_b`` in [0, 180] degrees. No symmetry handling: this is the
        plain angle; symmetric categories must be handled by the caller.
    """
    # trace(A^T B) = sum_ij A_ij B_ij, cheaper than the matrix product.
    trace = (rot_a * rot_b).sum(dim=(-2, -1))
    cos = ((trace - 1.0) * 0.5).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos))


def rotation_angle_deg_numpy(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Naive reference twin of :func:`rotation_angle_deg` (explicit ``R_a^T R_b`` per sample)."""
    rot_a = np.asarray(rot_a, dtype=np.float64)
    rot_b = np.asarray(rot_b, dtype=np.float64)
    rot_a, rot_b = np.broadcast_arrays(rot_a, rot_b)
    flat_a = rot_a.reshape(-1, 3, 3)
    flat_b = rot_b.reshape(-1, 3, 3)
    out = np.zeros(flat_a.shape[0], dtype=np.float64)
    for i in range(flat_a.shape[0]):
        relative = flat_a[i].T @ flat_b[i]
        cos = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
        out[i] = np.degrees(np.arccos(cos))
    return out.reshape(rot_a.shape[:-2])
