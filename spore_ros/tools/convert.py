"""Dataset recordings to MCAP bags: YCB-Video (original layout) and BOP scenes, one bag per scene.

Output folder: ``<scene>.mcap`` per scene, or ``<scene>_part<k>.mcap`` parts of at most
:data:`MAX_FRAMES_PER_BAG` frames for longer scenes (topics and metadata of :mod:`spore_ros.tools.bag_io`), and
``manifest.json``, which lists every finished scene with its frame counts, file size, SHA-256 and the options
that made it. A bag is first written as ``<scene>.mcap.part``, read back and compared with the frames it came from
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
(missing files, unknown ids, meta without poses, no initial pose) raise
:class:`~spore_ros.tools.convert_report.ConvertError` naming the file, or with ``skip_bad`` are skipped and counted
with their reason.

This module drives a conversion (parts of scenes through :func:`convert_part`, here or on Ray, entered in the
manifest in order); the datasets' own readers are :mod:`spore_ros.tools.ycbv_convert` and
:mod:`spore_ros.tools.bop_convert`, the shared pieces :mod:`~spore_ros.tools.convert_frames` (frame checks, read-back),
:mod:`~spore_ros.tools.convert_init` (initial poses), :mod:`~spore_ros.tools.convert_manifest` (manifest, resume) and
:mod:`~spore_ros.tools.convert_report` (reports, :class:`~spore_ros.tools.convert_report.ConvertError`).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spore_core.datasets.bop_io import BopFormatError
from spore_core.datasets.ycbv_io import YcbvFormatError
from spore_core.distributed import RayTarget, map_units
from spore_core.frame import Frame
from spore_ros.tools.convert_frames import FrameLoader, InitFunction, choose_depth_encoding, prepare_frame, verify_bag
from spore_ros.tools.convert_init import InitSource
from spore_ros.tools.convert_manifest import is_done, manifest_entry, read_manifest, resumed_report, save_manifest
from spore_ros.tools.convert_report import ConvertError, ConvertReport, SceneReport
from spore_ros.tools.output_paths import contained_name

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


def _write_part(
    bag: Path, frames: list[Frame], rep: SceneReport, dataset: str, init: InitSource, options: dict[str, Any]
) -> dict[str, Any]:
    """Write, verify and rename one bag; returns its manifest entry."""
    from spore_ros.tools.bag_writer import write_frames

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
    return manifest_entry(rep, bag, options)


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

    The unit of :func:`convert_scenes`, run here or as a Ray task: it depends only on ``job`` and ``unit``
    (initial poses are seeded by (seed, scene, frame index)), so the bag is the same byte for byte wherever it
    runs. A bad frame raises :class:`ConvertError`, or with ``skip_bad`` is skipped and counted."""
    rep = SceneReport(unit.name, scene=unit.scene)
    frames: list[Frame] = []
    for index, (where, load) in enumerate(unit.loaders, start=unit.first):
        try:
            frames.append(prepare_frame(load, where, job.known, job.init_for, unit.scene, index, rep))
        except (ConvertError, YcbvFormatError, BopFormatError) as err:
            if not job.skip_bad:
                raise ConvertError(str(err)) from err
            rep.skipped.append(str(err))
    if not frames:
        return rep, None
    return rep, _write_part(job.out_dir / f"{unit.name}.mcap", frames, rep, job.dataset, job.init, job.options)


def convert_scenes(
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
            bag = out_dir / contained_name(f"{name}.mcap", loaders[0][0] if loaders else scene, shown=scene)
            done = is_done(manifest["scenes"].get(name), bag, options)
            order.append(
                (
                    len(loaders),
                    resumed_report(name, scene, bag, manifest["scenes"][name])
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
            report.manifest = save_manifest(out_dir, manifest)
            report.scenes.append(rep)
    bar.close()
    report.manifest = save_manifest(out_dir, manifest)
    return report
