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

Objects listed in the annotations but with no pixel in the label image are dropped from the frame (the bag
format takes the object ids from the mask) and counted. Bad frames (missing files, unknown ids, meta without
poses, no initial pose) raise :class:`ConvertError` naming the file, or with ``skip_bad`` are skipped and
counted with their reason.
"""
from __future__ import annotations

import json
import os
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from spore_core.datasets.bop_io import BopFormatError, read_bop_results_csv, read_bop_scene
from spore_core.frame import Frame
from spore_core.synthesis.init_error import sample_init_poses
from spore_core.objects.registry import ObjectModel
from spore_core.datasets.ycbv_io import (
    META_SUFFIX,
    YcbvFormatError,
    YcbvFrameRef,
    list_ycbv_frames,
    read_keyframes,
    read_posecnn_result,
    read_ycbv_frame,
)

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "spore-convert/1"
#: first stamp of converted bags (2023-11-14T22:13:20Z, as generated bags) and the frame period (10 Hz)
BASE_STAMP_NS = 1_700_000_000 * 1_000_000_000
FRAME_PERIOD_NS = 100_000_000
#: largest |pose difference| tolerated by the read-back check (quaternion round trip, float64)
POSE_ATOL = 1e-9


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
        resumed: True when the manifest already had the scene complete (nothing rewritten).
    """

    name: str
    scene: str = ""
    bag: str = ""
    frames: int = 0
    skipped: list[str] = field(default_factory=list)
    dropped_objects: int = 0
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
        return {"init_kind": self.kind, "init_path": self.path, "init_seed": self.seed if self.kind == "perturbed" else ""}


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
def _keep_visible(frame: Frame) -> int:
    """Drop objects without a label pixel (in place); returns how many were dropped."""
    present = set(np.unique(frame.labels).tolist()) - {0}
    keep = np.array([int(o) in present for o in frame.object_ids], dtype=bool)
    if keep.all():
        return 0
    frame.object_ids = frame.object_ids[keep]
    frame.init_poses = frame.init_poses[keep]
    frame.gt_poses = None if frame.gt_poses is None else frame.gt_poses[keep]
    frame.visib_fract = None if frame.visib_fract is None else frame.visib_fract[keep]
    return int((~keep).sum())


def _check_ids(frame: Frame, known: Mapping[int, Any] | None, where: str) -> None:
    posed = set(int(i) for i in frame.object_ids)
    in_labels = set(np.unique(frame.labels).tolist()) - {0}
    if known is not None:
        unknown = sorted(i for i in posed | in_labels if i not in known)
        if unknown:
            raise ConvertError(f"{where}: unknown object ids {unknown} (known: {sorted(int(k) for k in known)})")
    unposed = sorted(in_labels - posed)
    if unposed:  # the bag takes its object list from the mask: these would have no pose at all
        raise ConvertError(f"{where}: label image holds object ids {unposed} that have no ground-truth pose")


def choose_depth_encoding(frames: Iterable[Frame]) -> str:
    """"16UC1" when every depth value is a whole number of millimetres (float32-exact), else "32FC1"."""
    for f in frames:
        d = np.asarray(f.depth, dtype=np.float32)
        mm = np.rint(d.astype(np.float64) * 1000.0)
        if mm.max(initial=0) > 65535 or not np.array_equal((mm / 1000.0).astype(np.float32), d):
            return "32FC1"
    return "16UC1"


def verify_bag(path: Path, frames: Sequence[Frame]) -> None:
    """Read ``path`` back and compare with ``frames`` (ids, labels, depth and K exactly; poses to POSE_ATOL)."""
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
        elif not np.allclose(a.init_poses, b.init_poses, rtol=0, atol=POSE_ATOL):
            what = "initial poses"
        elif (a.gt_poses is None) != (b.gt_poses is None) or (
                a.gt_poses is not None and not np.allclose(a.gt_poses, b.gt_poses, rtol=0, atol=POSE_ATOL)):
            what = "ground-truth poses"
        if what:
            raise ConvertError(f"{path}: frame {i} does not read back as written ({what})")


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
    return bool(entry) and bag.is_file() and entry.get("bytes") == bag.stat().st_size and entry.get("options") == options


# -------------------------------------------------------------------------------------------------- the driver
FrameLoader = Callable[[], Frame]
#: frames per bag: a longer scene is split into ``<scene>_part<k>.mcap`` so that a part fits in memory
#: (a 640 x 480 frame holds about 4 MB while it waits to be written and verified)
MAX_FRAMES_PER_BAG = 200


def _parts(scene: str, loaders: Sequence[tuple[str, FrameLoader]], per_bag: int
           ) -> list[tuple[str, int, Sequence[tuple[str, FrameLoader]]]]:
    """(bag stem, index of its first frame in the scene, loaders) of each part of a scene."""
    if len(loaders) <= per_bag:
        return [(scene, 0, loaders)]
    return [(f"{scene}_part{k // per_bag:03d}", k, loaders[k:k + per_bag]) for k in range(0, len(loaders), per_bag)]


def _convert_scenes(
    dataset: str,
    scenes: Sequence[tuple[str, Sequence[tuple[str, FrameLoader]]]],
    out_dir: Path,
    init_for: Callable[[Frame, str, int], tuple[np.ndarray, str]],
    known: Mapping[int, Any] | None,
    options: dict[str, Any],
    init: InitSource,
    skip_bad: bool,
    progress: bool,
    max_frames_per_bag: int = MAX_FRAMES_PER_BAG,
) -> ConvertReport:
    """Convert scenes given as (name, [(where, load)]) where ``where`` names the frame's files in errors."""
    from tqdm import tqdm

    from spore_ros.tools.bag_io import write_frames

    if max_frames_per_bag < 1:
        raise ValueError(f"max_frames_per_bag must be >= 1, got {max_frames_per_bag}")
    options = {**options, "max_frames_per_bag": max_frames_per_bag}
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(out_dir)
    manifest["dataset"] = dataset
    report = ConvertReport(dataset, str(out_dir))
    bar = tqdm(total=sum(len(f) for _, f in scenes), unit="frame", desc=f"convert {dataset}", disable=not progress)
    for scene, all_loaders in scenes:
        for name, first, loaders in _parts(scene, all_loaders, max_frames_per_bag):
            bag = out_dir / f"{name}.mcap"
            rep = SceneReport(name, scene=scene)
            if _is_done(manifest["scenes"].get(name), bag, options):
                entry = manifest["scenes"][name]
                rep.bag, rep.frames, rep.resumed = str(bag), int(entry["frames"]), True
                rep.skipped, rep.dropped_objects = list(entry.get("skipped", [])), int(entry.get("dropped_objects", 0))
                report.scenes.append(rep)
                bar.update(len(loaders))
                continue
            frames: list[Frame] = []
            for index, (where, load) in enumerate(loaders, start=first):
                bar.update(1)
                try:
                    f = load()
                    _check_ids(f, known, where)
                    f.init_poses, f.meta["init_source"] = init_for(f, scene, index)
                    rep.dropped_objects += _keep_visible(f)
                except (ConvertError, YcbvFormatError, BopFormatError) as err:
                    if not skip_bad:
                        raise ConvertError(str(err)) from err
                    rep.skipped.append(str(err))
                    continue
                # stamps from the frame's place in the scene: parts of a scene replay in order, and a skipped
                # frame leaves a gap instead of shifting the rest
                f.stamp_ns = BASE_STAMP_NS + index * FRAME_PERIOD_NS
                f.meta["scene_id"] = scene
                frames.append(f)
            manifest["scenes"].pop(name, None)
            if frames:
                part = bag.with_name(bag.name + ".part")
                encoding = choose_depth_encoding(frames)
                write_frames(part, frames, dataset=dataset, scene=scene, init_source=init.describe(),
                             generator="spore_ros.tools.convert", depth_encoding=encoding,
                             extra_metadata={**init.metadata(), "depth_encoding": encoding, "part": name,
                                             "frame_names": json.dumps([f.meta.get("frame_name", "") for f in frames]),
                                             "skipped_frames": len(rep.skipped)})
                verify_bag(part, frames)
                os.replace(part, bag)
                rep.bag, rep.frames = str(bag), len(frames)
                manifest["scenes"][name] = {"bag": bag.name, "scene": scene, "frames": rep.frames,
                                            "skipped": rep.skipped, "dropped_objects": rep.dropped_objects,
                                            "bytes": bag.stat().st_size, "options": options}
            del frames  # before the next part is loaded
            report.manifest = str(_write_manifest(out_dir, manifest))
            report.scenes.append(rep)
    bar.close()
    report.manifest = str(_write_manifest(out_dir, manifest))
    return report


def _models_of(frame: Frame, registry: Mapping[int, ObjectModel] | None, where: str) -> list[ObjectModel]:
    if registry is None:
        raise ConvertError(f"{where}: perturbing ground truth into initial poses needs an object registry")
    return [registry[int(i)] for i in frame.object_ids]


def _init_function(init: InitSource, registry: Mapping[int, ObjectModel] | None,
                   lookup: Callable[[Frame, str, int], dict[int, np.ndarray] | None]
                   ) -> Callable[[Frame, str, int], tuple[np.ndarray, str]]:
    def init_for(frame: Frame, scene: str, index: int) -> tuple[np.ndarray, str]:
        where = f"scene {scene} frame {frame.meta.get('frame_name') or frame.meta.get('image_id', index)}"
        if frame.gt_poses is None and init.kind == "perturbed":
            raise ConvertError(f"{where}: no ground truth to perturb into initial poses")
        if init.kind == "perturbed":
            return perturbed_init(frame, _models_of(frame, registry, where), init.seed, scene, index), init.describe()
        est = lookup(frame, scene, index) or {}
        missing = [int(i) for i in frame.object_ids if int(i) not in est]
        if missing:
            raise ConvertError(f"{where}: {init.describe()} has no pose for objects {missing}")
        poses = np.stack([est[int(i)] for i in frame.object_ids]) if len(frame.object_ids) else np.zeros((0, 4, 4))
        return poses, init.describe()

    return init_for


def _csv_init(results_csv: str | Path) -> tuple[dict, InitSource]:
    """Initial poses from a BOP results CSV: {(scene_id, im_id): {obj_id: (4, 4)}} and their source record."""
    try:
        table = read_bop_results_csv(results_csv)
    except (OSError, BopFormatError) as err:
        raise ConvertError(f"cannot read results {results_csv}: {err}") from err
    return table, InitSource("csv", str(results_csv))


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
) -> ConvertReport:
    """Convert YCB-Video ``data/`` (``<seq>/`` folders or flat frames) into one bag per sequence.

    Args:
        data_dir: the ``data`` folder.
        out_dir: where the bags and the manifest go.
        registry: id -> model; object ids outside it are errors, and its models scale perturbed inits.
        posecnn_dir: PoseCNN results folder (see :func:`posecnn_result_paths`).
        results_csv: BOP results CSV (scene id = int(sequence), image id = int(frame)).
        keyframes: a keyframe list; only those frames are converted (and PoseCNN files are numbered by it).
        seed: seed of perturbed inits (used when neither results source is given).
        skip_bad: skip and count bad frames instead of raising.
        max_frames_per_bag: longer sequences are split into parts (``<seq>_part<k>.mcap``).
    """
    data_dir, out_dir = Path(data_dir), Path(out_dir)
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

        def lookup(frame: Frame, scene: str, index: int) -> dict[int, np.ndarray]:
            ref = refs_by_key[frame.meta["frame_name"]]
            candidates = posecnn_result_paths(pdir, ref, key_index.get(ref.key))
            path = next((p for p in candidates if p.is_file()), None)
            if path is None:
                raise ConvertError(f"{ref.path(META_SUFFIX)}: no PoseCNN result (looked for "
                                   f"{', '.join(str(p) for p in candidates)})")
            try:
                return read_posecnn_result(path)
            except YcbvFormatError as err:
                raise ConvertError(str(err)) from err
    elif results_csv is not None:
        table, init = _csv_init(results_csv)

        def lookup(frame: Frame, scene: str, index: int) -> dict[int, np.ndarray] | None:
            sid, iid = frame.meta["scene_id"], frame.meta["image_id"]
            if not (str(sid).isdigit() and isinstance(iid, int)):
                raise ConvertError(f"frame {frame.meta['frame_name']}: a results CSV needs numeric sequence and "
                                   "frame names")
            return table.get((int(sid), iid))
    else:
        init = InitSource("perturbed", seed=int(seed))

        def lookup(frame: Frame, scene: str, index: int) -> None:
            return None
    refs_by_key = {r.key: r for r in refs}
    scenes: dict[str, list[tuple[str, FrameLoader]]] = {}
    for r in refs:
        scenes.setdefault(r.seq or data_dir.name, []).append((str(r.path(META_SUFFIX)), lambda r=r: read_ycbv_frame(r)))
    options = {"dataset": "ycbv", "init": asdict(init), "keyframes": str(keyframes or ""), "skip_bad": skip_bad}
    return _convert_scenes("ycbv", list(scenes.items()), out_dir, _init_function(init, registry, lookup),
                           registry, options, init, skip_bad, progress, max_frames_per_bag)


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
    dirs = sorted(p for p in root.iterdir() if p.is_dir() and (p / "scene_camera.json").is_file()) if root.is_dir() else []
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
) -> ConvertReport:
    """Convert BOP scenes (one scene folder, or a split folder holding them) into one bag per scene.

    Labels: ``labels/`` (spore's own addition), else the merged ``mask_visib/``, else ``mask/`` (nearest
    object wins). Inits from ``results_csv`` when given, else perturbed ground truth (``seed``).
    """
    bop_dir, out_dir = Path(bop_dir), Path(out_dir)
    dirs = _bop_scene_dirs(bop_dir)
    if results_csv is not None:
        table, init = _csv_init(results_csv)
    else:
        table, init = {}, InitSource("perturbed", seed=int(seed))

    def lookup(frame: Frame, scene: str, index: int) -> dict[int, np.ndarray] | None:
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
    options = {"dataset": dataset, "init": asdict(init), "skip_bad": skip_bad}
    return _convert_scenes(dataset, scenes, out_dir, _init_function(init, registry, lookup), registry, options,
                           init, skip_bad, progress, max_frames_per_bag)
