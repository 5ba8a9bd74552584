"""Procedural stand-ins for the 21 YCB-Video objects.

The real YCB-Video meshes are not shipped with the project, so every object is rebuilt from primitives with
roughly its real size (metres) and, above all, exactly the symmetry its class in
:data:`spore_core.objects.symmetry.YCBV_SYMMETRY` claims, in the canonical frame of :mod:`spore_core.objects.symmetry`:
symmetry axis = object z, box faces normal to x/y/z, front-back flip = 180 deg about z, every rotation about the
bounding-box centre, which is also the object origin here.

Surfaces of revolution use 72 sections (one vertex ring every 5 deg), so the 5-degree samples of a continuous
symmetry map the polygonal mesh exactly onto itself rather than only approximately. Composite shapes (mug,
pitcher, drill, clamps, scissors) are boolean unions through the ``manifold3d`` backend of trimesh, which keeps
every mesh a watertight volume (centre of mass and inside tests are meaningful).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import trimesh

from spore_core.geometry import axis_angle_to_matrix, make_pose
from spore_core.objects.registry import N_SURFACE_POINTS, ObjectRegistry, make_object_model
from spore_core.objects.symmetry import YCBV_SYMMETRY

#: YCB-Video class id -> object name (seed facts)
YCBV_NAMES: dict[int, str] = {
    1: "002_master_chef_can",
    2: "003_cracker_box",
    3: "004_sugar_box",
    4: "005_tomato_soup_can",
    5: "006_mustard_bottle",
    6: "007_tuna_fish_can",
    7: "008_pudding_box",
    8: "009_gelatin_box",
    9: "010_potted_meat_can",
    10: "011_banana",
    11: "019_pitcher_base",
    12: "021_bleach_cleanser",
    13: "024_bowl",
    14: "025_mug",
    15: "035_power_drill",
    16: "036_wood_block",
    17: "037_scissors",
    18: "040_large_marker",
    19: "051_large_clamp",
    20: "052_extra_large_clamp",
    21: "061_foam_brick",
}

#: vertex rings of every surface of revolution: 360 / 72 = 5 deg, the continuous-symmetry sampling step
SECTIONS = 72


# ----------------------------------------------------------------------------------------------- primitives
def _moved(
    mesh: trimesh.Trimesh,
    t: tuple[float, float, float] = (0.0, 0.0, 0.0),
    axis: tuple[float, float, float] | None = None,
    deg: float = 0.0,
) -> trimesh.Trimesh:
    """Copy of ``mesh`` rotated by ``deg`` about ``axis`` (through the origin), then translated by ``t`` (m)."""
    R = np.eye(3) if axis is None else axis_angle_to_matrix(np.asarray(axis, dtype=np.float64), np.deg2rad(deg))
    out = mesh.copy()
    out.apply_transform(make_pose(R, np.asarray(t, dtype=np.float64)))
    return out


def _box(
    extents: tuple[float, float, float],
    t: tuple[float, float, float] = (0.0, 0.0, 0.0),
    axis: tuple[float, float, float] | None = None,
    deg: float = 0.0,
) -> trimesh.Trimesh:
    return _moved(trimesh.creation.box(extents=extents), t, axis, deg)


def _revolve(profile: list[tuple[float, float]]) -> trimesh.Trimesh:
    """Solid of revolution about z of a (radius, z) profile (m) running from the axis back to the axis."""
    return trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=SECTIONS)


def _cylinder(
    radius: float,
    height: float,
    t: tuple[float, float, float] = (0.0, 0.0, 0.0),
    axis: tuple[float, float, float] | None = None,
    deg: float = 0.0,
) -> trimesh.Trimesh:
    """Cylinder along z centred on the origin (before the move), 72 sections starting at angle 0."""
    h = height / 2.0
    return _moved(_revolve([(0.0, -h), (radius, -h), (radius, h), (0.0, h)]), t, axis, deg)


def _torus(
    major: float,
    minor: float,
    t: tuple[float, float, float] = (0.0, 0.0, 0.0),
    axis: tuple[float, float, float] | None = None,
    deg: float = 0.0,
) -> trimesh.Trimesh:
    """Ring about z (before the move): handles of mug, pitcher and scissors."""
    return _moved(trimesh.creation.torus(major, minor, major_sections=48, minor_sections=16), t, axis, deg)


def _union(*meshes: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.union(list(meshes), engine="manifold")


def _difference(a: trimesh.Trimesh, *b: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.difference([a, *b], engine="manifold")


def _rounded_box(extents: tuple[float, float, float], corner: float) -> trimesh.Trimesh:
    """Box with vertical edges rounded by ``corner`` (m); keeps all three 180-degree symmetries."""
    x, y, z = extents
    a, b = x / 2 - corner, y / 2 - corner
    parts = [_box((x, 2 * b, z)), _box((2 * a, y, z))]
    parts += [_cylinder(corner, z, (sx * a, sy * b, 0.0)) for sx in (-1, 1) for sy in (-1, 1)]
    return _union(*parts)


def _curved_tube(
    arc_radius: float, arc_deg: float, r_start: float, r_end: float, rings: int = 32, around: int = 24
) -> trimesh.Trimesh:
    """Closed tube along a circular arc in the x-z plane whose radius tapers from ``r_start`` to ``r_end``.

    Built vertex by vertex (rings plus two cap centres) so that it is watertight without a boolean.
    """
    angles = np.deg2rad(np.linspace(-arc_deg / 2, arc_deg / 2, rings))
    # an uneven taper (fat middle, thin unequal ends) so that no rotation maps the banana onto itself
    s = np.linspace(0.0, 1.0, rings)
    radii = (r_start + (r_end - r_start) * s) * (0.55 + 0.45 * np.sin(np.pi * s) ** 0.5)
    phi = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    verts = []
    for a, r in zip(angles, radii):
        centre = np.array([arc_radius * np.sin(a), 0.0, arc_radius * np.cos(a)])
        radial = np.array([np.sin(a), 0.0, np.cos(a)])  # in-plane normal of the arc
        binormal = np.array([0.0, 1.0, 0.0])
        verts.append(centre + r * (np.cos(phi)[:, None] * radial + np.sin(phi)[:, None] * binormal))
    verts = np.concatenate(verts)
    n_ring = len(verts)
    first_cap = arc_radius * np.array([np.sin(angles[0]), 0.0, np.cos(angles[0])])
    last_cap = arc_radius * np.array([np.sin(angles[-1]), 0.0, np.cos(angles[-1])])
    verts = np.vstack([verts, first_cap, last_cap])
    faces = []
    for i in range(rings - 1):
        for j in range(around):
            a0, a1 = i * around + j, i * around + (j + 1) % around
            b0, b1 = a0 + around, a1 + around
            faces += [[a0, b0, a1], [a1, b0, b1]]
    for j in range(around):
        faces.append([n_ring, j, (j + 1) % around])
        last = (rings - 1) * around
        faces.append([n_ring + 1, last + (j + 1) % around, last + j])
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=True)
    if mesh.volume < 0:  # winding depends on the arc direction; flip rather than reason about it
        mesh.invert()
    return mesh


# ------------------------------------------------------------------------------------------------- objects
def _can(radius: float, height: float) -> Callable[[], trimesh.Trimesh]:
    return lambda: _cylinder(radius, height)


def _boxed(extents: tuple[float, float, float]) -> Callable[[], trimesh.Trimesh]:
    return lambda: _box(extents)


def _mustard_bottle() -> trimesh.Trimesh:
    # elliptical body: 180 deg about z maps (x, y) -> (-x, -y), which an ellipse centred on z obeys
    body = _cylinder(1.0, 0.15, (0.0, 0.0, 0.075))
    body.apply_scale((0.0475, 0.029, 1.0))
    shoulder = _revolve([(0.0, 0.0), (1.0, 0.0), (0.5, 0.02), (0.0, 0.02)])
    shoulder.apply_scale((0.0475, 0.029, 1.0))
    shoulder.apply_translation((0.0, 0.0, 0.15))
    neck = _cylinder(0.014, 0.02, (0.0, 0.0, 0.178))
    nozzle = _revolve([(0.0, 0.0), (0.01, 0.0), (0.003, 0.02), (0.0, 0.02)])
    nozzle.apply_translation((0.0, 0.0, 0.188))
    return _union(body, shoulder, neck, nozzle)


def _banana() -> trimesh.Trimesh:
    return _curved_tube(arc_radius=0.11, arc_deg=95.0, r_start=0.02, r_end=0.014)


def _pitcher() -> trimesh.Trimesh:
    inner = [(0.0, 0.006), (0.064, 0.006), (0.069, 0.12), (0.056, 0.25), (0.0, 0.25)]
    shell = _revolve([(0.0, 0.0), (0.07, 0.0), (0.075, 0.12), (0.062, 0.235), (0.0, 0.235)])
    handle = _torus(0.06, 0.011, (0.075, 0.0, 0.13), axis=(1, 0, 0), deg=90)
    spout = _box((0.04, 0.03, 0.03), (-0.065, 0.0, 0.22))
    return _difference(_union(shell, handle, spout), _revolve(inner))


def _bleach_bottle() -> trimesh.Trimesh:
    body = _rounded_box((0.1, 0.065, 0.18), 0.015)
    neck = _cylinder(0.016, 0.04, (0.025, 0.0, 0.1))
    cap = _cylinder(0.019, 0.03, (0.025, 0.0, 0.13))
    grip = _box((0.03, 0.05, 0.05), (-0.03, 0.0, 0.1))  # back shoulder, keeps the neck off-centre
    return _union(body, neck, cap, grip)


def _bowl() -> trimesh.Trimesh:
    # open-top thick shell: outer wall out to the rim, then back down the inside to the axis
    return _revolve(
        [
            (0.0, 0.0),
            (0.035, 0.0),
            (0.045, 0.006),
            (0.075, 0.03),
            (0.08, 0.055),
            (0.075, 0.055),
            (0.07, 0.032),
            (0.042, 0.011),
            (0.0, 0.008),
        ]
    )


def _mug() -> trimesh.Trimesh:
    # solid cup + handle, then the cavity (taller than the cup, so no coincident faces for the boolean)
    cup = _cylinder(0.04, 0.08, (0.0, 0.0, 0.04))
    handle = _torus(0.024, 0.0065, (0.045, 0.0, 0.042), axis=(1, 0, 0), deg=90)
    cavity = _cylinder(0.036, 0.09, (0.0, 0.0, 0.051))
    return _difference(_union(cup, handle), cavity)


def _power_drill() -> trimesh.Trimesh:
    body = _box((0.15, 0.06, 0.07), (0.0, 0.0, 0.06))
    motor = _cylinder(0.032, 0.05, (0.07, 0.0, 0.06), axis=(0, 1, 0), deg=90)
    chuck = _cylinder(0.014, 0.04, (0.11, 0.0, 0.06), axis=(0, 1, 0), deg=90)
    grip = _box((0.045, 0.045, 0.11), (-0.03, 0.0, -0.03), axis=(0, 1, 0), deg=-12)
    battery = _box((0.1, 0.07, 0.035), (-0.03, 0.0, -0.09))
    return _union(body, motor, chuck, grip, battery)


def _scissors() -> trimesh.Trimesh:
    # unequal blades and handle rings: no rotation maps them onto themselves
    blade_a = _box((0.12, 0.012, 0.004), (0.055, 0.006, 0.0), axis=(0, 0, 1), deg=5)
    blade_b = _box((0.1, 0.01, 0.004), (0.045, -0.006, 0.004), axis=(0, 0, 1), deg=-5)
    ring_a = _torus(0.022, 0.005, (-0.035, 0.028, 0.0))
    ring_b = _torus(0.018, 0.005, (-0.03, -0.026, 0.004))
    arm_a = _box((0.03, 0.008, 0.006), (-0.005, 0.012, 0.0), axis=(0, 0, 1), deg=30)
    arm_b = _box((0.03, 0.008, 0.006), (-0.005, -0.012, 0.004), axis=(0, 0, 1), deg=-30)
    pivot = _cylinder(0.006, 0.012, (0.0, 0.0, 0.002))
    return _union(blade_a, blade_b, ring_a, ring_b, arm_a, arm_b, pivot)


def _clamp(scale: float) -> Callable[[], trimesh.Trimesh]:
    """A C-clamp seen side-on: handle along z, cross bar and two jaws, mirror-symmetric in x and in y.

    Mirrors in x and in y together are the 180-degree rotation about z, the front-back class.
    """

    def build() -> trimesh.Trimesh:
        s = scale
        handle = _box((0.03 * s, 0.035, 0.12 * s), (0.0, 0.0, -0.04 * s))
        bar = _box((0.14 * s, 0.025, 0.025 * s), (0.0, 0.0, 0.03 * s))
        jaws = [_box((0.022 * s, 0.03, 0.06 * s), (sx * 0.06 * s, 0.0, 0.07 * s)) for sx in (-1, 1)]
        pads = [_box((0.02 * s, 0.03, 0.015 * s), (sx * 0.04 * s, 0.0, 0.095 * s)) for sx in (-1, 1)]
        return _union(handle, bar, *jaws, *pads)

    return build


_BUILDERS: dict[int, Callable[[], trimesh.Trimesh]] = {
    1: _can(0.051, 0.14),
    2: _boxed((0.16, 0.06, 0.21)),
    3: _boxed((0.09, 0.038, 0.175)),
    4: _can(0.0335, 0.101),
    5: _mustard_bottle,
    6: _can(0.0425, 0.033),
    7: _boxed((0.11, 0.089, 0.035)),
    8: _boxed((0.085, 0.073, 0.028)),
    9: lambda: _rounded_box((0.1, 0.05, 0.083), 0.012),
    10: _banana,
    11: _pitcher,
    12: _bleach_bottle,
    13: _bowl,
    14: _mug,
    15: _power_drill,
    16: _boxed((0.085, 0.085, 0.2)),
    17: _scissors,
    18: _can(0.009, 0.12),
    19: _clamp(1.0),
    20: _clamp(1.3),
    21: _boxed((0.05, 0.05, 0.075)),
}


def ycbv_mesh(obj_id: int) -> trimesh.Trimesh:
    """Watertight stand-in mesh (metres) of one YCB-Video object, origin at its bounding-box centre."""
    if obj_id not in _BUILDERS:
        raise ValueError(f"no YCB-Video object with id {obj_id}; ids are 1..21")
    mesh = _BUILDERS[obj_id]()
    mesh.apply_translation(-np.asarray(mesh.bounds).mean(axis=0))
    return mesh


def ycbv_registry(n_points: int = N_SURFACE_POINTS) -> ObjectRegistry:
    """The 21 YCB-Video stand-ins (ids, names and symmetry classes as YCB-Video), built once per ``n_points``.

    The returned registry is shared between callers (cached): treat it as read-only.
    """
    if n_points < 1:
        raise ValueError(f"n_points must be positive, got {n_points}")
    return _cached_registry(int(n_points))


@functools.lru_cache(maxsize=8)
def _cached_registry(n_points: int) -> ObjectRegistry:
    # keyed on the plain int, so ycbv_registry() and ycbv_registry(4096) share one build
    reg = ObjectRegistry()
    for obj_id, name in YCBV_NAMES.items():
        reg.add(make_object_model(obj_id, name, ycbv_mesh(obj_id), YCBV_SYMMETRY[obj_id], n_points=n_points))
    return reg
