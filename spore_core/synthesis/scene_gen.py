"""Synthetic YCB-Video-like frames: objects dropped on a table with pybullet, rendered with :mod:`render`.

A scene is built in a world frame whose z axis is up and whose origin is the centre of the table top:
1. 3 to 8 distinct objects are dropped from modest heights over a small disc (so that some stack and touch),
   with uniformly random orientations, and simulated (pybullet DIRECT, fixed 1/240 s step, a fresh physics
   client per scene so that the result only depends on the seed) until every object rests. Objects that fell
   off the table or never came to rest are removed and the rest re-settled; too few left -> a new draw.
2. A camera looks at the table centre from 0.5-1.3 m at 20-70 degrees elevation (random azimuth), with the
   YCB-Video intrinsics at 640 x 480. The table is rendered as a finite rectangle (depth 0 beyond it).
3. Objects seen less than 10 % or on fewer than 100 pixels are dropped from the frame's object list (they stay
   in the depth image as occluders, and out of the label image, like unannotated clutter).
4. Optionally depth noise (:mod:`depth_noise`), mask errors (:mod:`mask_noise`); always PoseCNN-like initial
   poses (:mod:`init_error`).

Collision shapes: :mod:`spore_core.synthesis.collision`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from spore_core.frame import YCBV_K, YCBV_SIZE, Frame
from spore_core.geometry import invert_pose, make_pose
from spore_core.objects.registry import ObjectModel, ObjectRegistry
from spore_core.scene.render import render_scene
from spore_core.synthesis.collision import COLLISION_MARGIN_M, collision_parts, compound_obj_file
from spore_core.synthesis.depth_noise import DepthNoiseConfig, add_depth_noise
from spore_core.synthesis.init_error import sample_init_poses
from spore_core.synthesis.mask_noise import MaskNoiseConfig, perturb_labels

_LOG = logging.getLogger(__name__)

TIME_STEP_S = 1.0 / 240.0
MAX_SETTLE_S = 4.0
REST_LIN_M_S = 0.005  #: an object rests below this linear speed ...
REST_ANG_RAD_S = 0.05  #: ... and this angular speed
SOLVER_ITERATIONS = 50
MAX_SETTLE_ROUNDS = 4  #: simulate / remove rounds (the last round removes every object still moving)
MIN_VISIB_FRACT = 0.1
MIN_VISIBLE_PX = 100
P_DROP_ON_TOP = 0.35  #: probability to drop an object right above an earlier one
DROP_RADIUS_M = 0.09  #: objects are dropped over a disc of this radius around the table centre
DENSITY_KG_M3 = 400.0


@dataclass
class SettledScene:
    """A settled physical scene in the world frame (z up, origin at the table top centre).

    Attributes:
        models: the objects still on the table.
        T_world_obj: (M, 4, 4) resting poses, metres.
        table_half_extents: (2,) half side lengths of the table top in metres (x, y).
    """

    models: list[ObjectModel]
    T_world_obj: np.ndarray
    table_half_extents: np.ndarray


# --------------------------------------------------------------------------- physics


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return Rotation.random(random_state=np.random.RandomState(int(rng.integers(1 << 31)))).as_matrix()


def settle_objects(
    models: Sequence[ObjectModel], rng: np.random.Generator, table_half_extents: np.ndarray | None = None
) -> SettledScene:
    """Drop ``models`` on a table and simulate until they rest (see the module docstring).

    Objects that fall off or do not come to rest are removed (the others re-settled), so the result may hold
    fewer objects than given.
    """
    if table_half_extents is None:
        table_half_extents = np.array([rng.uniform(0.35, 0.6), rng.uniform(0.3, 0.45)])
    half = np.asarray(table_half_extents, dtype=np.float64)
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=TIME_STEP_S,
            numSolverIterations=SOLVER_ITERATIONS,
            deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        table_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[half[0], half[1], 0.05], physicsClientId=cid)
        table = pb.createMultiBody(0.0, table_col, basePosition=[0, 0, -0.05], physicsClientId=cid)
        pb.changeDynamics(
            table, -1, lateralFriction=0.7, restitution=0.0, collisionMargin=COLLISION_MARGIN_M, physicsClientId=cid
        )
        bodies: list[int] = []
        spheres: list[tuple[np.ndarray, float]] = []
        for model in models:
            parts = [p - model.centroid for p in collision_parts(model)]  # body frame at the centre of mass
            if len(parts) == 1:
                col = pb.createCollisionShape(pb.GEOM_MESH, vertices=parts[0].tolist(), physicsClientId=cid)
            else:  # pybullet reads each object of an OBJ file as one convex child of a compound
                col = pb.createCollisionShape(
                    pb.GEOM_MESH, fileName=compound_obj_file(model, parts), physicsClientId=cid
                )
            r = float(model.radius)
            xy = rng.uniform(-1, 1, 2)
            while np.hypot(*xy) > 1:
                xy = rng.uniform(-1, 1, 2)
            xy *= DROP_RADIUS_M
            if spheres and rng.random() < P_DROP_ON_TOP:  # straight above an earlier object: it may stay on it
                xy = spheres[int(rng.integers(len(spheres)))][0][:2] + rng.normal(0.0, 0.01, 2)
            z = r + 0.005
            for c, rc in spheres:  # lowest height where the bounding spheres do not overlap
                dxy = np.hypot(*(xy - c[:2]))
                if dxy < r + rc:
                    z = max(z, c[2] + np.sqrt((r + rc) ** 2 - dxy**2) + 0.005)
            pos = np.array([xy[0], xy[1], z])
            spheres.append((pos, r))
            quat = Rotation.from_matrix(_random_rotation(rng)).as_quat()
            mass = DENSITY_KG_M3 * (model.mesh.volume if model.mesh.is_volume else model.mesh.convex_hull.volume)
            body = pb.createMultiBody(
                max(mass, 0.01), col, basePosition=pos.tolist(), baseOrientation=quat.tolist(), physicsClientId=cid
            )
            pb.changeDynamics(
                body,
                -1,
                lateralFriction=0.6,
                restitution=0.0,
                rollingFriction=0.002,
                spinningFriction=0.002,
                linearDamping=0.1,
                angularDamping=0.3,
                collisionMargin=COLLISION_MARGIN_M,
                physicsClientId=cid,
            )
            bodies.append(body)
        alive = list(range(len(models)))
        for round_ in range(MAX_SETTLE_ROUNDS):
            # later rounds start from damped, nearly resting bodies: a short budget is enough
            resting, speed = _simulate(cid, [bodies[i] for i in alive], MAX_SETTLE_S if round_ == 0 else 1.0)
            on_table = []
            for i in alive:
                pos, _ = pb.getBasePositionAndOrientation(bodies[i], physicsClientId=cid)
                on_table.append(pos[2] > 0 and abs(pos[0]) < half[0] and abs(pos[1]) < half[1])
            if all(resting) and all(on_table):
                break
            last = round_ == MAX_SETTLE_ROUNDS - 1
            if not all(on_table) or last:  # fallen objects (and, at the end, any mover) go
                drop = [i for i, ok, on in zip(alive, resting, on_table) if not on or (last and not ok)]
            else:  # remove the worst jitter source only: the others often calm down without it
                drop = [alive[int(np.argmax(speed))]]
            for i in drop:
                _LOG.debug("object %d removed (round %d)", models[i].id, round_)
                pb.removeBody(bodies[i], physicsClientId=cid)
            alive = [i for i in alive if i not in drop]
        T = np.zeros((len(alive), 4, 4))
        for k, i in enumerate(alive):
            pos, quat = pb.getBasePositionAndOrientation(bodies[i], physicsClientId=cid)
            T_world_com = make_pose(Rotation.from_quat(quat).as_matrix(), np.asarray(pos))
            T[k] = T_world_com @ make_pose(np.eye(3), -models[i].centroid)
        return SettledScene([models[i] for i in alive], T, half)
    finally:
        pb.disconnect(physicsClientId=cid)


def _simulate(cid: int, bodies: list[int], max_s: float = MAX_SETTLE_S) -> tuple[list[bool], list[float]]:
    """Step until every body rests (checked every 0.1 s, twice in a row) -> whether each one rests, and its
    last speed (m/s + 0.05 m x rad/s)."""
    chunk = 24
    ramp = {int(round(t / (chunk * TIME_STEP_S))): d for t, d in ((1.5, 0.9), (3.0, 0.99))}  # sim time -> damping
    calm_before = np.zeros(len(bodies), bool)
    resting = np.zeros(len(bodies), bool)
    for k in range(int(round(max_s / (chunk * TIME_STEP_S)))):
        if k in ramp:
            # Still moving: contact jitter (thin shapes, compound pieces) rather than falling. More damping
            # removes kinetic energy without moving the resting equilibrium.
            damping = ramp[k]
            for b in bodies:
                pb.changeDynamics(b, -1, linearDamping=damping, angularDamping=damping, physicsClientId=cid)
        for _ in range(chunk):
            pb.stepSimulation(physicsClientId=cid)
        calm = np.array(
            [
                np.linalg.norm(v[0]) < REST_LIN_M_S and np.linalg.norm(v[1]) < REST_ANG_RAD_S
                for v in (pb.getBaseVelocity(b, physicsClientId=cid) for b in bodies)
            ],
            bool,
        )
        # A body below the table top has fallen off: nothing to wait for (it is rejected by the caller).
        fallen = np.array(
            [pb.getBasePositionAndOrientation(b, physicsClientId=cid)[0][2] < -0.05 for b in bodies], bool
        )
        resting = (calm & calm_before) | fallen
        speed = np.array(
            [
                np.linalg.norm(v[0]) + 0.05 * np.linalg.norm(v[1])
                for v in (pb.getBaseVelocity(b, physicsClientId=cid) for b in bodies)
            ]
        )
        calm_before = calm
        if resting.all():
            break
    return resting.tolist(), speed.tolist()


# --------------------------------------------------------------------------- camera and frame


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) T_world_cam of an optical camera (z forward, x right, y down) at ``eye`` looking at ``target``,
    level with the world z-up axis."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera looks straight along the world z axis; elevation must be < 90 degrees")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), np.asarray(eye, float))


def sample_camera(
    rng: np.random.Generator,
    distance: tuple[float, float],
    elevation_deg: tuple[float, float],
    target_jitter_m: float = 0.03,
) -> np.ndarray:
    """Random (4, 4) T_world_cam looking at the table centre (jittered) from the given distance / elevation."""
    d = rng.uniform(*distance)
    el = np.deg2rad(rng.uniform(*elevation_deg))
    az = rng.uniform(0, 2 * np.pi)
    target = np.array([*rng.uniform(-target_jitter_m, target_jitter_m, 2), 0.0])
    eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return look_at(eye, target)


def render_view(
    scene: SettledScene,
    T_world_cam: np.ndarray,
    rng: np.random.Generator,
    noise: bool = True,
    K: np.ndarray = YCBV_K,
    size: tuple[int, int] = YCBV_SIZE,
    depth_noise: DepthNoiseConfig = DepthNoiseConfig(),
    mask_noise: MaskNoiseConfig = MaskNoiseConfig(),
    init_profile: str = "posecnn",
) -> Frame:
    """Render one camera view of a settled scene into a :class:`Frame` (objects too hidden are dropped)."""
    T_cam_world = invert_pose(T_world_cam)
    order = np.argsort([m.id for m in scene.models])
    models = [scene.models[i] for i in order]
    T_cam_obj = T_cam_world[None] @ scene.T_world_obj[order]
    n_cam = T_cam_world[:3, 2]
    plane_cam = np.array([*n_cam, -n_cam @ T_cam_world[:3, 3]])
    r = render_scene(models, T_cam_obj, K, size, T_cam_plane=T_cam_world, plane_extent=tuple(scene.table_half_extents))
    keep = (r.visib_fract >= MIN_VISIB_FRACT) & (r.visible_px >= MIN_VISIBLE_PX)
    ids = np.array([m.id for m in models], np.int64)
    labels_gt = np.where(np.isin(r.labels, ids[keep]), r.labels, 0).astype(np.int32)
    if noise:
        depth = add_depth_noise(r.depth, rng, r.normals, K, depth_noise)
        labels = perturb_labels(labels_gt, rng, mask_noise, ids[keep])
    else:
        depth, labels = r.depth, labels_gt.copy()
    kept = [m for m, k in zip(models, keep) if k]
    gt = T_cam_obj[keep]
    init = sample_init_poses(gt, kept, rng, profile=init_profile) if kept else np.zeros((0, 4, 4))
    return Frame(
        depth=depth.astype(np.float32),
        K=np.asarray(K, dtype=np.float64).copy(),
        labels=labels,
        object_ids=ids[keep],
        init_poses=init,
        gt_poses=gt,
        visib_fract=r.visib_fract[keep].astype(np.float64),
        meta={
            "plane_cam": plane_cam,
            "T_cam_world": T_cam_world,
            "labels_gt": labels_gt,
            "occluder_ids": ids[~keep],
            "occluder_poses": T_cam_obj[~keep],
            "table_half_extents": np.asarray(scene.table_half_extents, dtype=np.float64),
            "init_source": init_profile,
        },
    )


def generate_scene_frames(
    registry: ObjectRegistry,
    rng: np.random.Generator,
    n_views: int = 1,
    n_objects: tuple[int, int] = (3, 8),
    object_ids: list[int] | None = None,
    noise: bool = True,
    camera_distance: tuple[float, float] = (0.5, 1.3),
    elevation_deg: tuple[float, float] = (20.0, 70.0),
    max_attempts: int = 8,
) -> list[Frame]:
    """One settled scene seen from ``n_views`` random cameras (each view keeps at least one object).

    Everything is drawn from a generator seeded with ``meta["scene_seed"]``, itself the first draw from
    ``rng``: ``generate_scene_frames(registry, np.random.default_rng(seed), ...)`` reproduces a scene.
    """
    if len(registry) == 0:
        raise ValueError("the registry is empty")
    lo, hi = int(n_objects[0]), int(n_objects[1])
    if not 1 <= lo <= hi:
        raise ValueError(f"n_objects must be (min, max) with 1 <= min <= max, got {n_objects}")
    if object_ids is not None:
        missing = [i for i in object_ids if i not in registry]
        if missing:
            raise ValueError(f"object ids {missing} are not in the registry")
        if len(set(object_ids)) != len(object_ids):
            raise ValueError(f"object ids must be distinct (they are the label values), got {object_ids}")
    if not (0 < camera_distance[0] <= camera_distance[1]):
        raise ValueError(f"camera_distance must be (min, max) > 0, got {camera_distance}")
    if not (0 < elevation_deg[0] <= elevation_deg[1] < 90):
        raise ValueError(f"elevation_deg must be within (0, 90), got {elevation_deg}")
    if n_views < 1:
        raise ValueError(f"n_views must be >= 1, got {n_views}")
    scene_seed = int(rng.integers(0, 2**63 - 1))
    srng = np.random.default_rng(scene_seed)
    all_ids = list(registry)
    for _ in range(max_attempts):
        if object_ids is not None:
            chosen = list(object_ids)
        else:
            n = int(srng.integers(min(lo, len(all_ids)), min(hi, len(all_ids)) + 1))
            chosen = [int(i) for i in srng.choice(all_ids, size=n, replace=False)]
        scene = settle_objects([registry[i] for i in chosen], srng)
        need = min(lo, len(chosen))
        if len(scene.models) < need:
            continue
        frames = []
        for _ in range(n_views):
            for _ in range(max_attempts):
                f = render_view(scene, sample_camera(srng, camera_distance, elevation_deg), srng, noise=noise)
                if len(f.object_ids) > 0:
                    break
            frames.append(f)
        for f in frames:
            f.meta["scene_seed"] = scene_seed
        return frames
    raise RuntimeError(f"could not settle {need} objects on the table in {max_attempts} attempts")


def generate_frame(
    registry: ObjectRegistry,
    rng: np.random.Generator,
    n_objects: tuple[int, int] = (3, 8),
    object_ids: list[int] | None = None,
    noise: bool = True,
    camera_distance: tuple[float, float] = (0.5, 1.3),
    elevation_deg: tuple[float, float] = (20.0, 70.0),
) -> Frame:
    """One synthetic frame (see the module docstring). ``frame.meta`` holds "plane_cam" ((4,) table plane
    ``n . x + d = 0`` in the camera frame, n towards the camera), "T_cam_world" (4, 4), "scene_seed" (int),
    "labels_gt" (clean label image), "occluder_ids" / "occluder_poses" (rendered but dropped objects)."""
    return generate_scene_frames(registry, rng, 1, n_objects, object_ids, noise, camera_distance, elevation_deg)[0]


def generate_frames(registry: ObjectRegistry, n_frames: int, seed: int, **kw) -> list[Frame]:
    """``n_frames`` frames; frame i is generated from the child seed (seed, i), independent of global state
    and of ``n_frames`` (the first k frames of a longer run are the same). ``kw`` go to :func:`generate_frame`."""
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    return [generate_frame(registry, np.random.default_rng([int(seed), i]), **kw) for i in range(n_frames)]


def registry_for(objects: str = "ycbv", seed: int = 0, n_random: int = 21) -> ObjectRegistry:
    """The object set of a synthetic data set.

    Args:
        objects: "ycbv" (the 21 YCB-Video stand-ins, ids 1..21), "random" (``n_random`` random meshes, ids
            1..n_random) or "mixed" (YCB-V stand-ins plus ``n_random`` random meshes with ids 22...).
        seed: seed of the random meshes.
    """
    if objects not in ("ycbv", "random", "mixed"):
        raise ValueError(f"objects must be 'ycbv', 'random' or 'mixed', got {objects!r}")
    if objects == "ycbv":
        from spore_core.objects.ycbv_models import ycbv_registry

        return ycbv_registry()
    from spore_core.objects.random_meshes import (
        random_mesh_registry,
    )  # another module of the package; imported when needed

    if objects == "random":
        return random_mesh_registry("train", n_random, seed, 1)
    from spore_core.objects.ycbv_models import ycbv_registry

    reg = ycbv_registry()
    for m in random_mesh_registry("train", n_random, seed, 22).values():
        reg.add(m)
    return reg
