"""Rigid-transform helpers on numpy arrays (the Euler rotation on torch tensors too).

Conventions used everywhere in spore:
- poses are (..., 4, 4) homogeneous matrices named by their frames: ``T_a_b`` maps frame-b coordinates to
  frame a, ``p_a = T_a_b @ p_b`` (so ``T_cam_obj`` is camera-from-object and ``T_a_c = T_a_b @ T_b_c``);
  translations and points in metres; the camera frame is the optical frame (x right, y down, z forward);
- points ``p_a`` are (..., N, 3) row vectors in frame a, metres; directions (normals) ``n_a`` likewise, unitless;
- rotations are (..., 3, 3) orthonormal matrices; Euler angles are extrinsic XYZ, i.e.
  ``R = Rz(c) @ Ry(b) @ Rx(a)`` for angles ``(a, b, c)`` in radians (the policy's ``R <- dR R`` update);
- quaternions are (..., 4) in ROS order ``(x, y, z, w)``.
"""

from __future__ import annotations

import sys
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


def _check_last(a: np.ndarray, shape: tuple[int, ...], name: str) -> None:
    if a.shape[a.ndim - len(shape) :] != shape:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape))}), got {a.shape}")


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble a pose ``T_a_b`` from its rotation and translation.

    Args:
        R: (..., 3, 3) rotation ``R_a_b`` (frame-b axes in frame a).
        t: (..., 3) translation ``t_a_b`` (frame b's origin in frame a), metres; broadcast against ``R``.
    Returns:
        (..., 4, 4) float64 ``T_a_b``.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    _check_last(R, (3, 3), "R")
    _check_last(t, (3,), "t")
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms, without a general matrix inverse.

    Args:
        T: (..., 4, 4) ``T_a_b``, translation in metres.
    Returns:
        (..., 4, 4) float64 ``T_b_a`` (e.g. ``T_obj_cam`` from ``T_cam_obj``).
    """
    T = np.asarray(T, dtype=np.float64)
    _check_last(T, (4, 4), "T")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Map points from frame b to frame a: ``p_a = R_a_b p_b + t_a_b``.

    Args:
        T_a_b: (..., 4, 4) poses (e.g. ``T_cam_obj``), metres.
        p_b: (..., N, 3) points in frame b (e.g. model samples ``p_obj``), metres; the batch dimensions
            broadcast against those of ``T_a_b``.
    Returns:
        (..., N, 3) points ``p_a`` (e.g. ``p_cam``), metres, in the dtype numpy promotes the inputs to.
    """
    T = np.asarray(T_a_b)
    p = np.asarray(p_b)
    _check_last(T, (4, 4), "T_a_b")
    _check_last(p, (3,), "p_b")
    return p @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def rotate_vectors(T_a_b: np.ndarray, v_b: np.ndarray) -> np.ndarray:
    """Map directions (e.g. normals) from frame b to frame a: ``v_a = R_a_b v_b`` (no translation).

    Args:
        T_a_b: (..., 4, 4) pose or (..., 3, 3) rotation ``R_a_b``; only the rotation part is used.
        v_b: (..., N, 3) vectors in frame b (unit normals stay unit).
    Returns:
        (..., N, 3) vectors ``v_a``, in the units of ``v_b``.
    """
    R = np.asarray(T_a_b)[..., :3, :3]
    return np.asarray(v_b) @ np.swapaxes(R, -1, -2)


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation about an axis (Rodrigues), right-handed.

    Args:
        axis: (..., 3) rotation axis in the frame the rotation acts in (need not be unit; zero raises).
        angle: (...) or scalar angle, radians, broadcast against the axis batch.
    Returns:
        (..., 3, 3) float64 rotation matrices.
    """
    axis = np.asarray(axis, dtype=np.float64)
    _check_last(axis, (3,), "axis")
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("rotation axis must be non-zero")
    k = axis / n
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    K = np.zeros(k.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def euler_xyz_to_matrix(angles: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Rotation of extrinsic XYZ Euler angles: first about x, then the fixed y, then the fixed z axis.

    One definition for both array kinds: a numpy array (or anything ``np.asarray`` takes) gives a float64 numpy
    array; a torch tensor gives a tensor of its dtype and device (the policy's step, autograd included).

    Args:
        angles: (..., 3) angles (a, b, c) about x, y, z, radians.
    Returns:
        (..., 3, 3) ``Rz(c) @ Ry(b) @ Rx(a)``.
    """
    torch_module = _torch_of(angles)
    if torch_module is not None:
        _check_last(angles, (3,), "angles")
        cx, cy, cz = torch_module.cos(angles).unbind(-1)
        sx, sy, sz = torch_module.sin(angles).unbind(-1)
    else:
        angles = np.asarray(angles, dtype=np.float64)
        _check_last(angles, (3,), "angles")
        cx, cy, cz = np.cos(angles[..., 0]), np.cos(angles[..., 1]), np.cos(angles[..., 2])
        sx, sy, sz = np.sin(angles[..., 0]), np.sin(angles[..., 1]), np.sin(angles[..., 2])
    rows = [
        cy * cz,
        cz * sx * sy - cx * sz,
        cx * cz * sy + sx * sz,
        cy * sz,
        cx * cz + sx * sy * sz,
        cx * sy * sz - cz * sx,
        -sy,
        cy * sx,
        cx * cy,
    ]
    stacked = torch_module.stack(rows, dim=-1) if torch_module is not None else np.stack(rows, axis=-1)
    return stacked.reshape(*angles.shape[:-1], 3, 3)


def _torch_of(a: object) -> ModuleType | None:
    """The torch module when ``a`` is a torch tensor, else None (torch is never imported here: a tensor exists
    only once its caller has imported torch)."""
    torch = sys.modules.get("torch")
    return torch if torch is not None and isinstance(a, torch.Tensor) else None


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Extrinsic XYZ Euler angles of rotations, the inverse of :func:`euler_xyz_to_matrix`.

    Args:
        R: (..., 3, 3) rotation matrices.
    Returns:
        (..., 3) float64 angles (a, b, c) in radians, b in [-pi/2, pi/2], a and c in (-pi, pi]. At gimbal lock
        (|R[2, 0]| = 1) the x angle is set to 0 and z absorbs the rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    _check_last(R, (3, 3), "R")
    sy = np.clip(-R[..., 2, 0], -1.0, 1.0)
    b = np.arcsin(sy)
    cy = np.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    regular = cy > 1e-9
    a = np.where(regular, np.arctan2(R[..., 2, 1], R[..., 2, 2]), 0.0)
    c = np.where(regular, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(-R[..., 0, 1], R[..., 1, 1]))
    return np.stack([a, b, c], axis=-1)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle of rotation matrices (e.g. of ``R_a_b`` relative to identity, or of ``R1.T @ R2``).

    Args:
        R: (..., 3, 3) rotation matrices.
    Returns:
        (...) float64 angles in radians, in [0, pi] (the acos input is clamped).
    """
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def pose_change(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 4, 4) camera-from-object poses before (``T_a``) and after (``T_b``) -> translation change (M,) metres
    and rotation change (M,) degrees (the angle of ``R_b R_a^T``)."""
    T_a, T_b = np.asarray(T_a, dtype=np.float64), np.asarray(T_b, dtype=np.float64)
    dt = np.linalg.norm(T_b[..., :3, 3] - T_a[..., :3, 3], axis=-1)
    dR = T_b[..., :3, :3] @ np.swapaxes(T_a[..., :3, :3], -1, -2)
    return dt, np.degrees(rotation_angle(dR))


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions in ROS order.

    Args:
        q: (..., 4) quaternions (x, y, z, w), normalised here; non-finite or zero-norm ones raise ValueError.
    Returns:
        (..., 3, 3) float64 rotations (a quaternion of a pose ``T_a_b`` gives ``R_a_b``).
    """
    q = np.asarray(q, dtype=np.float64)
    _check_last(q, (4,), "q")
    if not np.all(np.isfinite(q)):
        raise ValueError("quaternion has non-finite components")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("quaternion has zero norm")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Quaternions of rotation matrices (Shepperd's method), the inverse of :func:`quaternion_to_matrix`.

    Args:
        R: (..., 3, 3) rotation matrices (e.g. ``R_a_b``).
    Returns:
        (..., 4) float64 unit quaternions (x, y, z, w) in ROS order, sign chosen so that w >= 0.
    """
    R = np.asarray(R, dtype=np.float64)
    _check_last(R, (3, 3), "R")
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack(
        [
            np.stack(
                [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + tr], -1
            ),
            np.stack(
                [
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 2, 1] - m[..., 1, 2],
                ],
                -1,
            ),
            np.stack(
                [
                    m[..., 0, 1] + m[..., 1, 0],
                    1 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                    m[..., 0, 2] - m[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4); pick the numerically largest, as in Shepperd's method
    diag = np.stack(
        [
            1 + tr,
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2],
            1 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1],
        ],
        -1,
    )
    idx = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, idx[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def project_to_so3(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest rotation (in the Frobenius norm) of 3 x 3 matrices that are almost rotations, e.g. read from files.

    ``R = U S V^T`` (SVD) gives ``R_proj = U diag(1, 1, det(U V^T)) V^T``: orthonormal with det +1, the nearest
    rotation of ``R`` whenever ``det R > 0``; a rotation maps to itself (to float64 rounding), so projecting twice
    changes nothing.

    Args:
        R: (..., 3, 3) finite matrices (e.g. ``R_cam_obj`` printed with 6 decimals); non-finite ones raise.
    Returns:
        ``(R_proj, deviation)``: (..., 3, 3) float64 rotations and (...) float64 ``max |R_proj - R|`` over the
        nine entries (unitless; about the ``max |R R^T - I|`` of ``R`` for small errors, >= 1 for reflections).
    """
    R = np.asarray(R, dtype=np.float64)
    _check_last(R, (3, 3), "R")
    if not np.all(np.isfinite(R)):
        raise ValueError("rotation matrix has non-finite entries")
    U, _, Vt = np.linalg.svd(R)
    sign = np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)
    U = U.copy()
    U[..., :, 2] *= sign[..., None]
    R_proj = U @ Vt
    return R_proj, np.abs(R_proj - R).max(axis=(-2, -1))
