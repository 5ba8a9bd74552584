"""Dataset recordings to MCAP bags: YCB-Video (original layout) and BOP scenes, one bag per scene.

Output folder: ``<scene>.mcap`` per scene, or ``<scene>_part<k>.mcap`` parts of at most
:data:`MAX_FRAMES_PER_BAG` frames for longer scenes (topics and metadata of :mod:`spore_ros.tools.bag_io`), and
``manifest.json``, which lists every finished scene with its frame counts, file size and the options that made
it. A bag is first written as ``<scene>.mcap.part``, read back and compared with the frames it came from
(poses, intrinsics, depth and labels), and only then renamed and entered in the manifest, so a run that is
interrupted resumes at the first unfinished scene; a scene whose manifest entry has other options (another
init source or seed) is converted again.

Initial poses, in order of preference: a PoseCNN results folder (YCB-Video only), a BOP results CSV, or the
ground truth perturbed by :func:`spore_core.synthesis.init_error.sample_init_poses` (profile "posecnn") with the
generator seeded by ``(seed, crc32(scene), frame index)``; the bag's ``spore.bag`` record says which
(``init_source``, ``init_seed``).

Depth goes into the bag as 16UC1 millimetres when that is lossless, else as 32FC1 metres (YCB-Video's
0.1 mm steps), so the bag's depth equals the dataset's depth PNG / factor exactly.

Results files (PoseCNN ``.mat``, BOP CSV) are real detector output: several instances of an object (the
highest-scoring one at or above ``min_score`` is kept) and missing objects. ``missing_init`` "keep" (the default)
keeps a missing object in its frame as clutter (:data:`spore_core.frame.CLUTTER_LABEL_BASE` + its id in the masks:
not background, not refined, no pose or ground truth in the bag), "skip" drops it (its mask pixels become
background) and "error" stops the conversion; kept or dropped, they are counted.

Rotations are projected onto SO(3) once, where they are read (:mod:`spore_core.datasets.pose_files`); the
largest deviation of a scene's rotations from the projected ones is in its manifest entry and the bag's
``spore.bag`` record (``rotation_deviation``), the largest of all at the manifest's top level, and the
read-back check compares the bag with the projected poses.

Objects listed in the annotations but with no pixel in the label image are dropped from the frame (the bag
format takes the object ids from the mask) before initial poses are looked up, and counted. Bad frames
(missing files, unknown ids, meta without poses, no initial pose) raise :class:`ConvertError` naming the file,
or with ``skip_bad`` are skipped and counted with their reason.
"""

from __future__ import annotations

import contextlib
import json
import os
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spore_core.datasets.bop_io import BopFormatError, read_bop_results_csv, read_bop_scene
from spore_core.datasets.pose_files import MAX_ROTATION_DEVIATION, Estimates
from spore_core.datasets.ycbv_io import (
    META_SUFFIX,
    YcbvFormatError,
    YcbvFrameRef,
    list_ycbv_frames,
    read_keyframes,
    read_posecnn_result,
    read_ycbv_frame,
)
from spore_core.distributed import RayTarget, map_units
from spore_core.frame import (
    CLUTTER_LABEL_BASE,
    CLUTTER_LABEL_MAX,
    Frame,
    clutter_labels,
    is_clutter,
    label_ids,
)
from spore_core.objects.registry import ObjectModel
from spore_core.synthesis.init_error import sample_init_poses

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "spore-convert/1"
#: first stamp of converted bags (2023-11-14T22:13:20Z, as generated bags) and the frame period (10 Hz)
BASE_STAMP_NS = 1_700_000_000 * 1_000_000_000
FRAME_PERIOD_NS = 100_000_000
#: largest |pose difference| tolerated by the read-back check (quaternion round trip, float64)
POSE_ATOL = 1e-9
#: what to do with an object the init source (results file) has no pose for: keep it in its frame as clutter (the
#: default), drop it from its frame (its pixels made background), or stop
MISSING_INIT = ("keep", "skip", "error")


class ConvertError(ValueError):
    """A dataset file that cannot be converted, or a bag that does not read back as written."""


@dataclass
class SceneReport:
    """What happened to one scene.

    Attributes:
        name: the bag's stem: the scene name, or ``<scene>_part<k>`` for a part of a long scene.
        scene: the scene (sequence) it belongs to.
        bag: the bag path, "" when nothing was written (every frame skipped).
        frames: frames written; skipped: the error message of each frame left out (``skip_bad``).
        dropped_objects: annotated objects without a label pixel, dropped from their frames.
        objects_without_init: objects the results file has no pose for (kept as clutter or dropped).
        rotation_deviation: largest deviation of the rotations read (ground truth and inits) from SO(3).
        resumed: True when the manifest already had the scene complete (nothing rewritten).
    """

    name: str
    scene: str = ""
    bag: str = ""
    frames: int = 0
    skipped: list[str] = field(default_factory=list)
    dropped_objects: int = 0
    objects_without_init: int = 0
    rotation_deviation: float = 0.0
    resumed: bool = False


@dataclass
class ConvertReport:
    """All scenes of one conversion; ``manifest`` is the manifest file path."""

    dataset: str
    out_dir: str
    scenes: list[SceneReport] = field(default_factory=list)
    manifest: str = ""

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.scenes)

    @property
    def skipped(self) -> int:
        return sum(len(s.skipped) for s in self.scenes)

    @property
    def resumed(self) -> int:
        return sum(s.resumed for s in self.scenes)

    @property
    def objects_without_init(self) -> int:
        return sum(s.objects_without_init for s in self.scenes)

    @property
    def rotation_deviation(self) -> float:
        return max((s.rotation_deviation for s in self.scenes), default=0.0)


# ------------------------------------------------------------------------------------------------- init poses
@dataclass(frozen=True)
class InitSource:
    """Where initial poses come from: ``kind`` "posecnn" (folder), "csv" (BOP results) or "perturbed" (seed)."""

    kind: str
    path: str = ""
    seed: int = 0

    def describe(self) -> str:
        if self.kind == "perturbed":
            return f"ground truth perturbed (spore_core.synthesis.init_error posecnn profile, seed {self.seed})"
        return f"{'PoseCNN results' if self.kind == 'posecnn' else 'BOP results csv'} {self.path}"

    def metadata(self) -> dict[str, Any]:
        return {
            "init_kind": self.kind,
            "init_path": self.path,
            "init_seed": self.seed if self.kind == "perturbed" else "",
        }


def perturbed_init(frame: Frame, models: Sequence[ObjectModel], seed: int, scene: str, index: int) -> np.ndarray:
    """(M, 4, 4) PoseCNN-like initial poses from ``frame.gt_poses``, reproducible from (seed, scene, index)."""
    rng = np.random.default_rng([int(seed), zlib.crc32(scene.encode()), int(index)])
    return sample_init_poses(frame.gt_poses, list(models), rng, profile="posecnn")


def posecnn_result_paths(results_dir: Path, ref: YcbvFrameRef, key_index: int | None) -> list[Path]:
    """Where the PoseCNN ``.mat`` of a frame may be, in order: ``<dir>/<key index:06d>.mat`` when converting a
    keyframe list (the released results are numbered by keyframe line), ``<dir>/<seq>/<frame>.mat``,
    ``<dir>/<frame>.mat``."""
    out = [results_dir / f"{key_index:06d}.mat"] if key_index is not None else []
    if ref.seq:
        out.append(results_dir / ref.seq / f"{ref.frame}.mat")
    return out + [results_dir / f"{ref.frame}.mat"]


# ----------------------------------------------------------------------------------------------- frame checks
def _keep_objects(frame: Frame, keep: np.ndarray) -> int:
    """Keep the objects where ``keep`` (M,) is True (in place); returns how many were dropped."""
    if keep.all():
        return 0
    frame.object_ids = frame.object_ids[keep]
    frame.init_poses = frame.init_poses[keep]
    frame.gt_poses = None if frame.gt_poses is None else frame.gt_poses[keep]
    frame.visib_fract = None if frame.visib_fract is None else frame.visib_fract[keep]
    return int((~keep).sum())


def _keep_visible(frame: Frame) -> int:
    """Drop objects without a label pixel (in place); returns how many were dropped."""
    present = set(label_ids(frame.labels).tolist())
    return _keep_objects(frame, np.array([int(o) in present for o in frame.object_ids], dtype=bool))


def _drop_objects(frame: Frame, ids: Sequence[int], as_clutter: bool) -> int:
    """Drop objects ``ids`` from the frame (in place), their label pixels made clutter (``as_clutter``) or
    background; returns the count."""
    if as_clutter:
        frame.labels = clutter_labels(frame.labels, ids)
    else:
        gone = np.isin(frame.labels, np.asarray(ids, dtype=np.int64))
        frame.labels = np.where(gone, 0, frame.labels).astype(np.asarray(frame.labels).dtype)
    return _keep_objects(frame, ~np.isin(frame.object_ids, np.asarray(ids, dtype=np.int64)))


def _check_ids(frame: Frame, known: Mapping[int, Any] | None, where: str) -> None:
    if is_clutter(frame.labels).any():
        raise ConvertError(
            f"{where}: label image holds values in [{CLUTTER_LABEL_BASE}, {CLUTTER_LABEL_MAX}], "
            "reserved for clutter (objects without an initial pose)"
        )
    posed = {int(i) for i in frame.object_ids}
    in_labels = set(label_ids(frame.labels).tolist())
    if known is not None:
        unknown = sorted(i for i in posed | in_labels if i not in known)
        if unknown:
            raise ConvertError(f"{where}: unknown object ids {unknown} (known: {sorted(int(k) for k in known)})")
    unposed = sorted(in_labels - posed)
    if unposed:  # the bag takes its object list from the mask: these would have no pose at all
        raise ConvertError(f"{where}: label image holds object ids {unposed} that have no ground-truth pose")


def choose_depth_encoding(frames: Iterable[Frame]) -> str:
    """ "16UC1" when every depth value is a whole number of millimetres (float32-exact), else "32FC1"."""
    for f in frames:
        d = np.asarray(f.depth, dtype=np.float32)
        mm = np.rint(d.astype(np.float64) * 1000.0)
        if mm.max(initial=0) > 65535 or not np.array_equal((mm / 1000.0).astype(np.float32), d):
            return "32FC1"
    return "16UC1"


def _pose_mismatch(a: np.ndarray | None, b: np.ndarray | None, ids: np.ndarray, what: str) -> str | None:
    """None when the (M, 4, 4) poses agree to POSE_ATOL, else which object differs and by how much."""
    if a is None or b is None:
        return None if a is None and b is None else f"{what}: {'absent' if b is None else 'present'} in the bag"
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return f"{what}: shape {a.shape} -> {b.shape}"
    if not len(a):
        return None
    diff = np.abs(a - b).max(axis=(1, 2))
    k = int(np.argmax(diff))
    return None if diff[k] <= POSE_ATOL else f"{what} of object {int(ids[k])}: off by {diff[k]:.3g} > {POSE_ATOL:g}"


def verify_bag(path: Path, frames: Sequence[Frame]) -> None:
    """Read ``path`` back and compare with ``frames`` (ids, labels, depth and K exactly; poses to POSE_ATOL).

    The frames hold the poses as read, i.e. projected onto SO(3), so the quaternions of the bag reproduce them.
    """
    from spore_ros.tools.bag_io import bag_frame_to_frame, read_frames

    back = [bag_frame_to_frame(bf) for bf in read_frames(path)]
    if len(back) != len(frames):
        raise ConvertError(f"{path}: read back {len(back)} frames, wrote {len(frames)}")
    for i, (a, b) in enumerate(zip(frames, back)):
        what = None
        if not np.array_equal(a.object_ids, b.object_ids):
            what = f"object ids {a.object_ids.tolist()} -> {b.object_ids.tolist()}"
        elif not np.array_equal(np.asarray(a.labels), b.labels):
            what = "labels"
        elif not np.array_equal(np.asarray(a.depth, dtype=np.float32), b.depth):
            what = "depth"
        elif not np.array_equal(np.asarray(a.K, dtype=np.float64), b.K):
            what = "intrinsics"
        else:
            what = _pose_mismatch(a.init_poses, b.init_poses, a.object_ids, "initial poses") or _pose_mismatch(
                a.gt_poses, b.gt_poses, a.object_ids, "ground-truth poses"
            )
        if what:
            name = a.meta.get("frame_name", "")
            raise ConvertError(
                f"{path}: frame {i}{f' ({name})' if name else ''} does not read back as written ({what})"
            )


# ---------------------------------------------------------------------------------------------------- manifest
def read_manifest(out_dir: Path) -> dict[str, Any]:
    """The manifest of ``out_dir`` ({"format", "dataset", "scenes": {name: entry}}); empty when absent."""
    path = out_dir / MANIFEST
    if not path.is_file():
        return {"format": MANIFEST_FORMAT, "scenes": {}}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConvertError(f"{path}: not valid JSON ({err}); delete it to convert every scene again") from err
    if data.get("format") != MANIFEST_FORMAT:
        raise ConvertError(f"{path}: format {data.get('format')!r}, expected {MANIFEST_FORMAT!r}")
    return data


def _write_manifest(out_dir: Path, data: dict[str, Any]) -> Path:
    path = out_dir / MANIFEST
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)  # atomic: a crash leaves the old or the new manifest, never half of one
    return path


def _is_done(entry: dict | None, bag: Path, options: dict[str, Any]) -> bool:
    return (
        bool(entry) and bag.is_file() and entry.get("bytes") == bag.stat().st_size and entry.get("options") == options
    )


# -------------------------------------------------------------------------------------------------- the driver
FrameLoader = Callable[[], Frame]
#: frames per bag: a longer scene is split into ``<scene>_part<k>.mcap`` so that a part fits in memory
#: (a 640 x 480 frame holds about 4 MB while it waits to be written and verified)
MAX_FRAMES_PER_BAG = 200


def _parts(
    scene: str, loaders: Sequence[tuple[str, FrameLoader]], per_bag: int
) -> list[tuple[str, int, Sequence[tuple[str, FrameLoader]]]]:
    """(bag stem, index of its first frame in the scene, loaders) of each part of a scene."""
    if len(loaders) <= per_bag:
        return [(scene, 0, loaders)]
    return [(f"{scene}_part{k // per_bag:03d}", k, loaders[k : k + per_bag]) for k in range(0, len(loaders), per_bag)]


InitFunction = Callable[[Frame, str, int], tuple[float, int]]


def _prepare_frame(
    load: FrameLoader,
    where: str,
    known: Mapping[int, Any] | None,
    init_for: InitFunction,
    scene: str,
    index: int,
    rep: SceneReport,
) -> Frame:
    """Load one frame, check its ids, drop unseen objects, set its initial poses; counted in ``rep`` once the
    frame is good (a bad one raises and leaves ``rep`` as it was)."""
    f = load()
    _check_ids(f, known, where)
    dropped = _keep_visible(f)
    deviation, without_init = init_for(f, scene, index)
    rep.dropped_objects += dropped
    rep.objects_without_init += without_init
    rep.rotation_deviation = max(rep.rotation_deviation, float(f.meta.get("rotation_deviation", 0.0)), deviation)
    # stamps from the frame's place in the scene: parts of a scene replay in order, and a skipped frame leaves
    # a gap instead of shifting the rest
    f.stamp_ns = BASE_STAMP_NS + index * FRAME_PERIOD_NS
    f.meta["scene_id"] = scene
    return f


def _write_part(
    bag: Path, frames: list[Frame], rep: SceneReport, dataset: str, init: InitSource, options: dict[str, Any]
) -> dict[str, Any]:
    """Write, verify and rename one bag; returns its manifest entry."""
    from spore_ros.tools.bag_io import write_frames

    part = bag.with_name(bag.name + ".part")
    encoding = choose_depth_encoding(frames)
    write_frames(
        part,
        frames,
        dataset=dataset,
        scene=rep.scene,
        init_source=init.describe(),
        generator="spore_ros.tools.convert",
        depth_encoding=encoding,
        extra_metadata={
            **init.metadata(),
            "depth_encoding": encoding,
            "part": rep.name,
            "frame_names": json.dumps([f.meta.get("frame_name", "") for f in frames]),
            "skipped_frames": len(rep.skipped),
            "missing_init": options["missing_init"],
            "objects_without_init": rep.objects_without_init,
            "rotation_deviation": repr(rep.rotation_deviation),
        },
    )
    verify_bag(part, frames)
    os.replace(part, bag)
    rep.bag, rep.frames = str(bag), len(frames)
    return {
        "bag": bag.name,
        "scene": rep.scene,
        "frames": rep.frames,
        "skipped": rep.skipped,
        "dropped_objects": rep.dropped_objects,
        "objects_without_init": rep.objects_without_init,
        "rotation_deviation": rep.rotation_deviation,
        "bytes": bag.stat().st_size,
        "options": options,
    }


def _resumed(name: str, scene: str, bag: Path, entry: dict[str, Any]) -> SceneReport:
    return SceneReport(
        name,
        scene=scene,
        bag=str(bag),
        frames=int(entry["frames"]),
        resumed=True,
        skipped=list(entry.get("skipped", [])),
        dropped_objects=int(entry.get("dropped_objects", 0)),
        objects_without_init=int(entry.get("objects_without_init", 0)),
        rotation_deviation=float(entry.get("rotation_deviation", 0.0)),
    )


def _save_manifest(out_dir: Path, manifest: dict[str, Any]) -> str:
    """Write the manifest with its top-level ``rotation_deviation`` (largest of its scenes) and tolerance."""
    manifest["rotation_deviation"] = max(
        (float(e.get("rotation_deviation", 0.0)) for e in manifest["scenes"].values()), default=0.0
    )
    manifest["rotation_tolerance"] = MAX_ROTATION_DEVIATION
    return str(_write_manifest(out_dir, manifest))


@dataclass(frozen=True)
class ConvertJob:
    """What every part of a conversion is converted with (:func:`convert_part`)."""

    dataset: str
    out_dir: Path
    init_for: InitFunction
    known: Mapping[int, Any] | None
    options: dict[str, Any]
    init: InitSource
    skip_bad: bool


@dataclass(frozen=True)
class PartUnit:
    """One bag to write: its stem, its scene, the index of its first frame in the scene and the frames'
    (where, load) pairs."""

    name: str
    scene: str
    first: int
    loaders: Sequence[tuple[str, FrameLoader]]


def convert_part(job: ConvertJob, unit: PartUnit) -> tuple[SceneReport, dict[str, Any] | None]:
    """Load, check, write and verify one bag; returns its report and its manifest entry (None: nothing written).

    The unit of :func:`_convert_scenes`, run here or as a Ray task: it depends only on ``job`` and ``unit``
    (initial poses are seeded by (seed, scene, frame index)), so the bag is the same byte for byte wherever it
    runs. A bad frame raises :class:`ConvertError`, or with ``skip_bad`` is skipped and counted."""
    rep = SceneReport(unit.name, scene=unit.scene)
    frames: list[Frame] = []
    for index, (where, load) in enumerate(unit.loaders, start=unit.first):
        try:
            frames.append(_prepare_frame(load, where, job.known, job.init_for, unit.scene, index, rep))
        except (ConvertError, YcbvFormatError, BopFormatError) as err:
            if not job.skip_bad:
                raise ConvertError(str(err)) from err
            rep.skipped.append(str(err))
    if not frames:
        return rep, None
    return rep, _write_part(job.out_dir / f"{unit.name}.mcap", frames, rep, job.dataset, job.init, job.options)


def _convert_scenes(
    dataset: str,
    scenes: Sequence[tuple[str, Sequence[tuple[str, FrameLoader]]]],
    out_dir: Path,
    init_for: InitFunction,
    known: Mapping[int, Any] | None,
    options: dict[str, Any],
    init: InitSource,
    skip_bad: bool,
    progress: bool,
    max_frames_per_bag: int = MAX_FRAMES_PER_BAG,
    ray: RayTarget | None = None,
) -> ConvertReport:
    """Convert scenes given as (name, [(where, load)]) where ``where`` names the frame's files in errors: the
    parts not already complete in the manifest go through :func:`convert_part` (here, or as Ray tasks with
    ``ray``) and are entered in the manifest in order, the manifest saved after each."""
    from tqdm import tqdm

    if max_frames_per_bag < 1:
        raise ValueError(f"max_frames_per_bag must be >= 1, got {max_frames_per_bag}")
    options = {**options, "max_frames_per_bag": max_frames_per_bag}
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(out_dir)
    manifest["dataset"] = dataset
    report = ConvertReport(dataset, str(out_dir))
    bar = tqdm(total=sum(len(f) for _, f in scenes), unit="frame", desc=f"convert {dataset}", disable=not progress)
    order: list[tuple[int, SceneReport | PartUnit]] = []  # (frames, resumed report or part to convert), in order
    for scene, all_loaders in scenes:
        for name, first, loaders in _parts(scene, all_loaders, max_frames_per_bag):
            bag = out_dir / f"{name}.mcap"
            done = _is_done(manifest["scenes"].get(name), bag, options)
            order.append(
                (
                    len(loaders),
                    _resumed(name, scene, bag, manifest["scenes"][name])
                    if done
                    else PartUnit(name, scene, first, loaders),
                )
            )
    job = ConvertJob(dataset, out_dir, init_for, known, options, init, skip_bad)
    todo = [u for _, u in order if isinstance(u, PartUnit)]
    with contextlib.closing(map_units(convert_part, todo, job, ray)) as converted:
        for n_frames, item in order:
            bar.update(n_frames)
            if isinstance(item, SceneReport):
                report.scenes.append(item)
                continue
            rep, entry = next(converted)
            manifest["scenes"].pop(item.name, None)
            if entry is not None:
                manifest["scenes"][item.name] = entry
            report.manifest = _save_manifest(out_dir, manifest)
            report.scenes.append(rep)
    bar.close()
    report.manifest = _save_manifest(out_dir, manifest)
    return report


def _models_of(frame: Frame, registry: Mapping[int, ObjectModel] | None, where: str) -> list[ObjectModel]:
    if registry is None:
        raise ConvertError(f"{where}: perturbing ground truth into initial poses needs an object registry")
    return [registry[int(i)] for i in frame.object_ids]


def _init_function(
    init: InitSource,
    registry: Mapping[int, ObjectModel] | None,
    lookup: Callable[[Frame, str, int], Estimates | None],
    missing_init: str = "keep",
) -> InitFunction:
    """``init_for(frame, scene, index)``: sets the frame's ``init_poses`` and ``meta["init_source"]`` (objects
    without an estimate made clutter with ``missing_init`` "keep", dropped with "skip"); returns (rotation
    deviation of the estimates, objects without an estimate)."""

    def init_for(frame: Frame, scene: str, index: int) -> tuple[float, int]:
        where = f"scene {scene} frame {frame.meta.get('frame_name') or frame.meta.get('image_id', index)}"
        frame.meta["init_source"] = init.describe()
        if init.kind == "perturbed":
            if frame.gt_poses is None:
                raise ConvertError(f"{where}: no ground truth to perturb into initial poses")
            frame.init_poses = perturbed_init(frame, _models_of(frame, registry, where), init.seed, scene, index)
            return 0.0, 0
        est = lookup(frame, scene, index) or Estimates(source=init.path)
        missing = [int(i) for i in frame.object_ids if int(i) not in est.poses]
        if missing and missing_init == "error":
            low = f"; {est.below_min_score} instance(s) below the minimum score ignored" if est.below_min_score else ""
            raise ConvertError(
                f"{where}: {est.source or init.describe()} has no pose for objects {missing}{low} "
                "(--missing-init keep keeps such objects in their frames as clutter, skip drops "
                "them)"
            )
        dropped = _drop_objects(frame, missing, missing_init == "keep") if missing else 0
        ids = [int(i) for i in frame.object_ids]
        frame.init_poses = np.stack([est.poses[i] for i in ids]) if ids else np.zeros((0, 4, 4))
        return est.deviation, dropped

    return init_for


def _csv_init(
    results_csv: str | Path, min_score: float | None = None
) -> tuple[dict[tuple[int, int], Estimates], InitSource]:
    """Initial poses from a BOP results CSV: {(scene_id, im_id): estimates} and their source record."""
    try:
        table = read_bop_results_csv(results_csv, min_score=min_score)
    except (OSError, BopFormatError) as err:
        raise ConvertError(f"cannot read results {results_csv}: {err}") from err
    return table, InitSource("csv", str(results_csv))


def _result_options(missing_init: str, min_score: float | None) -> dict[str, Any]:
    """The manifest options of how results files are read (checked)."""
    if missing_init not in MISSING_INIT:
        raise ValueError(f"missing_init must be one of {MISSING_INIT}, got {missing_init!r}")
    if min_score is not None and not np.isfinite(min_score):
        raise ValueError(f"min_score must be a finite number, got {min_score}")
    return {"missing_init": missing_init, "min_score": None if min_score is None else float(min_score)}


def convert_ycbv(
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    registry: Mapping[int, ObjectModel] | None = None,
    posecnn_dir: str | os.PathLike | None = None,
    results_csv: str | os.PathLike | None = None,
    keyframes: str | os.PathLike | None = None,
    seed: int = 0,
    skip_bad: bool = False,
    progress: bool = True,
    max_frames_per_bag: int = MAX_FRAMES_PER_BAG,
    missing_init: str = "keep",
    min_score: float | None = None,
    ray: RayTarget | None = None,
) -> ConvertReport:
    """Convert YCB-Video ``data/`` (``<seq>/`` folders or flat frames) into one bag per sequence.

    Args:
        data_dir: the ``data`` folder; out_dir: where the bags and the manifest go.
        registry: id -> model; object ids outside it are errors, and its models scale perturbed inits.
        posecnn_dir: PoseCNN results folder (see :func:`posecnn_result_paths`).
        results_csv: BOP results CSV (scene id = int(sequence), image id = int(frame)).
        keyframes: a keyframe list; only those frames are converted (and PoseCNN files are numbered by it).
        seed: seed of perturbed inits (used when neither results source is given).
        skip_bad: skip and count bad frames instead of raising.
        max_frames_per_bag: longer sequences are split into parts (``<seq>_part<k>.mcap``).
        missing_init: an object the results have no pose for: "keep" (kept in its frame as clutter), "skip"
            (dropped, its label pixels made background) or "error" (raise); see the module docstring.
        min_score: results instances scoring below it are ignored (None: none is).
        ray: a :class:`spore_core.distributed.RayTarget`: one Ray task per bag (on a file system the workers
            share), the same bags byte for byte and the same manifest; None: here, one after the other.
    """
    data_dir, out_dir, result_options = Path(data_dir), Path(out_dir), _result_options(missing_init, min_score)
    if posecnn_dir is not None and results_csv is not None:
        raise ValueError("give posecnn_dir or results_csv, not both")
    try:
        refs = read_keyframes(keyframes, data_dir) if keyframes is not None else list_ycbv_frames(data_dir)
    except YcbvFormatError as err:
        raise ConvertError(str(err)) from err
    key_index = {r.key: i for i, r in enumerate(refs)} if keyframes is not None else {}
    if posecnn_dir is not None:
        pdir = Path(posecnn_dir)
        if not pdir.is_dir():
            raise ConvertError(f"{pdir}: no such PoseCNN results folder")
        init = InitSource("posecnn", str(pdir))

        def lookup(frame: Frame, scene: str, index: int) -> Estimates:
            ref = refs_by_key[frame.meta["frame_name"]]
            candidates = posecnn_result_paths(pdir, ref, key_index.get(ref.key))
            path = next((p for p in candidates if p.is_file()), None)
            if path is None:
                raise ConvertError(
                    f"{ref.path(META_SUFFIX)}: no PoseCNN result (looked for {', '.join(str(p) for p in candidates)})"
                )
            try:
                return read_posecnn_result(path, min_score=min_score)
            except YcbvFormatError as err:
                raise ConvertError(str(err)) from err
    elif results_csv is not None:
        table, init = _csv_init(results_csv, min_score)

        def lookup(frame: Frame, scene: str, index: int) -> Estimates | None:
            sid, iid = frame.meta["scene_id"], frame.meta["image_id"]
            if not (str(sid).isdigit() and isinstance(iid, int)):
                raise ConvertError(
                    f"frame {frame.meta['frame_name']}: a results CSV needs numeric sequence and frame names"
                )
            return table.get((int(sid), iid))
    else:
        init = InitSource("perturbed", seed=int(seed))

        def lookup(frame: Frame, scene: str, index: int) -> None:
            return None

    refs_by_key, scenes = {r.key: r for r in refs}, {}
    for r in refs:
        scenes.setdefault(r.seq or data_dir.name, []).append((str(r.path(META_SUFFIX)), lambda r=r: read_ycbv_frame(r)))
    options = {
        "dataset": "ycbv",
        "init": asdict(init),
        "keyframes": str(keyframes or ""),
        "skip_bad": skip_bad,
        **result_options,
    }
    return _convert_scenes(
        "ycbv",
        list(scenes.items()),
        out_dir,
        _init_function(init, registry, lookup, missing_init),
        registry,
        options,
        init,
        skip_bad,
        progress,
        max_frames_per_bag,
        ray,
    )


def _load_bop_frame(scene_dir: Path, im_id: int) -> Frame:
    """One image of a BOP scene (read alone, so that a long scene never sits in memory whole)."""
    (f,) = read_bop_scene(scene_dir, im_ids=[im_id])
    f.meta["image_id"] = im_id
    f.meta["frame_name"] = f"{scene_dir.name}/{im_id:06d}"
    if not (scene_dir / "labels").is_dir() and not (scene_dir / "mask_visib").is_dir():
        _merge_full_masks(scene_dir, f)
    f.meta.pop("labels_gt", None)
    return f


def _bop_scene_dirs(root: Path) -> list[Path]:
    if (root / "scene_camera.json").is_file():
        return [root]
    dirs = (
        sorted(p for p in root.iterdir() if p.is_dir() and (p / "scene_camera.json").is_file()) if root.is_dir() else []
    )
    if not dirs:
        raise ConvertError(f"{root}: neither a BOP scene folder nor a split folder of them (no scene_camera.json)")
    return dirs


def _merge_full_masks(scene_dir: Path, frame: Frame) -> None:
    """Labels from ``mask/`` (full, overlapping instance masks) when the scene has no visible masks: nearer
    objects (smaller z) painted last, so that they win where masks overlap, as they would in the image."""
    import cv2

    if frame.gt_poses is None or not (scene_dir / "mask").is_dir():
        return
    labels = np.zeros(frame.size, np.int64)
    gt = json.loads((scene_dir / "scene_gt.json").read_text())[str(frame.meta["im_id"])]
    for inst in sorted(range(len(gt)), key=lambda k: -float(gt[k]["cam_t_m2c"][2])):
        path = scene_dir / "mask" / f"{frame.meta['im_id']:06d}_{inst:06d}.png"
        m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise ConvertError(f"missing mask {path}")
        labels[m > 0] = int(gt[inst]["obj_id"])
    frame.labels = labels


def convert_bop(
    bop_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    registry: Mapping[int, ObjectModel] | None = None,
    results_csv: str | os.PathLike | None = None,
    seed: int = 0,
    skip_bad: bool = False,
    progress: bool = True,
    dataset: str = "bop",
    max_frames_per_bag: int = MAX_FRAMES_PER_BAG,
    missing_init: str = "keep",
    min_score: float | None = None,
    ray: RayTarget | None = None,
) -> ConvertReport:
    """Convert BOP scenes (one scene folder, or a split folder holding them) into one bag per scene.

    Labels: ``labels/`` (spore's own addition), else the merged ``mask_visib/``, else ``mask/`` (nearest
    object wins). Inits from ``results_csv`` when given, else perturbed ground truth (``seed``);
    ``missing_init``, ``min_score`` and ``ray`` as in :func:`convert_ycbv`.
    """
    bop_dir, out_dir = Path(bop_dir), Path(out_dir)
    result_options = _result_options(missing_init, min_score)
    dirs = _bop_scene_dirs(bop_dir)
    if results_csv is not None:
        table, init = _csv_init(results_csv, min_score)
    else:
        table, init = {}, InitSource("perturbed", seed=int(seed))

    def lookup(frame: Frame, scene: str, index: int) -> Estimates | None:
        return table.get((int(frame.meta["scene_id"]), int(frame.meta["im_id"])))

    scenes = []
    for d in dirs:
        try:
            cams = json.loads((d / "scene_camera.json").read_text())
            im_ids = sorted(int(k) for k in cams)
        except (OSError, ValueError) as err:
            raise ConvertError(f"{d}/scene_camera.json: cannot read the image list ({err})") from err
        loaders = [(f"{d}/depth/{i:06d}.png", lambda d=d, i=i: _load_bop_frame(d, i)) for i in im_ids]
        scenes.append((d.name, loaders))
    options = {"dataset": dataset, "init": asdict(init), "skip_bad": skip_bad, **result_options}
    return _convert_scenes(
        dataset,
        scenes,
        out_dir,
        _init_function(init, registry, lookup, missing_init),
        registry,
        options,
        init,
        skip_bad,
        progress,
        max_frames_per_bag,
        ray,
    )
