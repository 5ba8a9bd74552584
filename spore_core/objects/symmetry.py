"""Symmetry classes and their discrete transform sets.

Canonical frame convention for every class: the symmetry axis (cylinders, bowls) is the object z axis, box
faces are normal to x, y, z, and the front-back flip is 180 degrees about z. Rotations are taken about the
centre of the mesh's axis-aligned bounding box, so a model does not need to be centred on its origin.
Continuous symmetries are sampled every 5 degrees (as the reference code does).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from spore_core.geometry import axis_angle_to_matrix, make_pose, rotation_angle

CONTINUOUS_STEP_DEG = 5.0

#: class -> what maps the object onto itself
SYMMETRY_CLASSES = {
    "none": "no symmetry",
    "cylinder": "continuous about z, plus 180 deg flip about x",
    "rotational": "continuous about z, no flip (e.g. bowl)",
    "box": "180 deg about x, y and z (three distinct side lengths)",
    "cuboid": "90 deg steps about z, plus 180 deg flip about x (square cross-section)",
    "front_back": "180 deg about z",
}

#: YCB-Video class id -> symmetry class (seed facts: the reference code's labels)
YCBV_SYMMETRY = {
    **dict.fromkeys((1, 4, 6, 18), "cylinder"),
    **dict.fromkeys((2, 3, 7, 8, 9), "box"),
    **dict.fromkeys((5, 19, 20), "front_back"),
    **dict.fromkeys((16, 21), "cuboid"),
    13: "rotational",
    **dict.fromkeys((10, 11, 12, 14, 15, 17), "none"),
}


def _rot(axis: tuple[float, float, float], deg: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array(axis, dtype=np.float64), np.deg2rad(deg))


def symmetry_rotations(symmetry: str, step_deg: float = CONTINUOUS_STEP_DEG) -> np.ndarray:
    """(S, 3, 3) rotations of a class about the origin, identity first."""
    if symmetry not in SYMMETRY_CLASSES:
        raise ValueError(f"unknown symmetry class {symmetry!r}")
    z_steps = np.arange(0.0, 360.0, step_deg)
    flip_x = _rot((1, 0, 0), 180)
    if symmetry == "none":
        rots = [np.eye(3)]
    elif symmetry == "rotational":
        rots = [_rot((0, 0, 1), a) for a in z_steps]
    elif symmetry == "cylinder":
        about_z = [_rot((0, 0, 1), a) for a in z_steps]
        rots = about_z + [flip_x @ r for r in about_z]
    elif symmetry == "box":
        rots = [np.eye(3), flip_x, _rot((0, 1, 0), 180), _rot((0, 0, 1), 180)]
    elif symmetry == "cuboid":
        about_z = [_rot((0, 0, 1), a) for a in (0, 90, 180, 270)]
        rots = about_z + [flip_x @ r for r in about_z]
    else:  # front_back
        rots = [np.eye(3), _rot((0, 0, 1), 180)]
    out = np.stack(rots)
    out[0] = np.eye(3)
    return out


def symmetry_transforms(symmetry: str, mesh=None, step_deg: float = CONTINUOUS_STEP_DEG) -> np.ndarray:
    """(S, 4, 4) object-from-object symmetry transforms, rotating about the mesh's bounding-box centre.

    Args:
        symmetry: class name.
        mesh: trimesh whose bounds give the rotation centre; None rotates about the origin.
    """
    R = symmetry_rotations(symmetry, step_deg)
    c = np.zeros(3) if mesh is None else np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0)
    # T = translate(c) @ R @ translate(-c)  ->  t = c - R c
    t = c[None] - np.einsum("sij,j->si", R, c)
    return make_pose(R, t)


def closest_symmetric_pose(T_ref: np.ndarray, T: np.ndarray, symmetries: np.ndarray) -> np.ndarray:
    """Among the symmetric equivalents ``T @ S`` of ``T`` (poses of the same geometry), the one nearest ``T_ref`` in
    rotation: the ground truth nearest an estimate, or a refined pose's equivalent nearest its initial pose.

    Args:
        T_ref: (..., 4, 4) the poses to be near (an estimate, or the initial pose).
        T: (..., 4, 4) the poses whose equivalents are searched (the ground truth, or the refined pose).
        symmetries: (S, 4, 4) symmetry transforms of the object, or (..., S, 4, 4) one set per pose.
    Returns:
        (..., 4, 4) the equivalent of ``T`` with the smallest rotation angle to ``T_ref`` (``T`` itself on a tie).
    """
    cands = T[..., None, :, :] @ symmetries  # (..., S, 4, 4)
    Rrel = np.swapaxes(T_ref[..., None, :3, :3], -1, -2) @ cands[..., :3, :3]
    cos = (np.trace(Rrel, axis1=-2, axis2=-1) - 1.0) / 2.0
    best = np.argmax(cos, axis=-1)
    return np.take_along_axis(cands, best[..., None, None, None], axis=-3)[..., 0, :, :]


def closest_symmetric_poses(T_ref: np.ndarray, T: np.ndarray, symmetries: Sequence[np.ndarray]) -> np.ndarray:
    """:func:`closest_symmetric_pose` of B objects of different symmetry sets at once.

    Args:
        T_ref, T: (B, 4, 4); symmetries: B arrays (S_b, 4, 4), identity first.
    Returns:
        (B, 4, 4).
    """
    if len(T) == 0:
        return np.asarray(T, dtype=np.float64).copy()
    # each set padded to the longest with its first (the identity), which never wins over it (argmax takes the
    # first of equal cosines)
    S = max(len(sym) for sym in symmetries)
    padded = np.stack([np.concatenate([sym, np.repeat(sym[:1], S - len(sym), axis=0)]) for sym in symmetries])
    return closest_symmetric_pose(T_ref, T, padded)


#: two rotations closer than this (degrees) map the object onto the same geometry for the purpose of
#: :func:`distinct_axis_rotations`: wider than the 5-degree sampling of continuous symmetries, far narrower than
#: the 90 / 180 degree rotations tested against them
SAME_ROTATION_TOL_DEG = 10.0


def principal_axes(points: np.ndarray, symmetry: str) -> np.ndarray:
    """(3, 3) right-handed principal axes of a model as columns, in the object frame.

    For a symmetric class the canonical frame's axes (the class convention above: the symmetry axis is z, box
    faces normal to x, y, z); a point-cloud PCA of a near-isotropic can or box would pick arbitrary axes there.
    For ``"none"`` the eigenvectors of the surface samples' covariance, largest variance first.

    Args:
        points: (N, 3) object-frame surface samples, metres.
        symmetry: the model's class.
    """
    if symmetry not in SYMMETRY_CLASSES:
        raise ValueError(f"unknown symmetry class {symmetry!r}")
    if symmetry != "none":
        return np.eye(3)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ValueError(f"points must be (N >= 3, 3), got {p.shape}")
    _, vecs = np.linalg.eigh(np.cov((p - p.mean(axis=0)).T))
    axes = vecs[:, ::-1].copy()
    if np.linalg.det(axes) < 0:
        axes[:, 2] = -axes[:, 2]
    return axes


def distinct_axis_rotations(
    axes: np.ndarray, centre: np.ndarray, symmetries: np.ndarray, angles_deg: tuple[float, ...]
) -> np.ndarray:
    """(n, 4, 4) object-from-object rotations by ``angles_deg`` about each of the three ``axes`` through
    ``centre``, leaving out those that change nothing a depth image can tell: a rotation R is left out when
    ``R = K S`` (within :data:`SAME_ROTATION_TOL_DEG`) for a symmetry S of the object and K the identity or an
    earlier entry (the object under R looks as under K). Order: angle-major, then axis.

    Args:
        axes: (3, 3) axes as columns (:func:`principal_axes`); centre: (3,) object-frame point, metres.
        symmetries: (S, 4, 4) the object's symmetry transforms (identity first).
        angles_deg: rotation angles, degrees (e.g. (180,) for flips, (90, -90) for quarter turns).
    """
    sym_R = np.asarray(symmetries, dtype=np.float64)[:, :3, :3]
    c = np.asarray(centre, dtype=np.float64)
    tol = np.deg2rad(SAME_ROTATION_TOL_DEG)
    kept: list[np.ndarray] = []
    for angle in angles_deg:
        for a in range(3):
            R = axis_angle_to_matrix(np.asarray(axes[:, a], dtype=np.float64), np.deg2rad(angle))
            looks_same = [Kr @ sym_R for Kr in [np.eye(3)] + [k[:3, :3] for k in kept]]  # each (S, 3, 3)
            if any(np.min(rotation_angle(np.swapaxes(G, -1, -2) @ R)) < tol for G in looks_same):
                continue
            kept.append(make_pose(R, c - R @ c))
    return np.stack(kept) if kept else np.zeros((0, 4, 4))
