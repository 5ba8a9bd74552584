"""YCB-Video (original layout: ``data/<seq>/`` folders or flat frames, optional keyframe list) to one bag per
sequence (:func:`convert_ycbv`), with initial poses from PoseCNN results, a BOP results CSV or perturbed ground
truth; bags, manifest and checks as in :mod:`spore_ros.tools.convert`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

from spore_core.datasets.pose_files import Estimates
from spore_core.datasets.ycbv_io import (
    META_SUFFIX,
    YcbvFormatError,
    YcbvFrameRef,
    list_ycbv_frames,
    read_keyframes,
    read_posecnn_result,
    read_ycbv_frame,
)
from spore_core.distributed import RayTarget
from spore_core.frame import Frame
from spore_core.objects.registry import ObjectModel
from spore_ros.tools.convert import MAX_FRAMES_PER_BAG, convert_scenes
from spore_ros.tools.convert_frames import FrameLoader
from spore_ros.tools.convert_init import InitSource, csv_init, init_function, result_file_options
from spore_ros.tools.convert_report import ConvertError, ConvertReport
from spore_ros.tools.output_paths import contained_name


def posecnn_result_paths(results_dir: Path, ref: YcbvFrameRef, key_index: int | None) -> list[Path]:
    """Where the PoseCNN ``.mat`` of a frame may be, in order: ``<dir>/<key index:06d>.mat`` when converting a
    keyframe list (the released results are numbered by keyframe line), ``<dir>/<seq>/<frame>.mat``,
    ``<dir>/<frame>.mat``."""
    out = [results_dir / f"{key_index:06d}.mat"] if key_index is not None else []
    if ref.seq:
        out.append(results_dir / ref.seq / f"{ref.frame}.mat")
    return out + [results_dir / f"{ref.frame}.mat"]


#: ``lookup(frame, scene, index)``: the estimates of a frame's objects (None: the results have no entry for it)
Lookup = Callable[[Frame, str, int], Estimates | None]


def _posecnn_lookup(pdir: Path, refs: Sequence[YcbvFrameRef], by_keyframe: bool, min_score: float | None) -> Lookup:
    """Estimates from the PoseCNN ``.mat`` of each frame (:func:`posecnn_result_paths`; numbered by keyframe line
    when ``by_keyframe``)."""
    key_index = {r.key: i for i, r in enumerate(refs)} if by_keyframe else {}
    refs_by_key = {r.key: r for r in refs}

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

    return lookup


def _csv_lookup(table: Mapping[tuple[int, int], Estimates]) -> Lookup:
    """Estimates from a BOP results table (scene id = int(sequence), image id = int(frame))."""

    def lookup(frame: Frame, scene: str, index: int) -> Estimates | None:
        sid, iid = frame.meta["scene_id"], frame.meta["image_id"]
        if not (str(sid).isdigit() and isinstance(iid, int)):
            raise ConvertError(
                f"frame {frame.meta['frame_name']}: a results CSV needs numeric sequence and frame names"
            )
        return table.get((int(sid), iid))

    return lookup


def _no_lookup(frame: Frame, scene: str, index: int) -> None:
    """Perturbed ground truth: no results to look up."""
    return None


def _ycbv_init(
    refs: Sequence[YcbvFrameRef],
    by_keyframe: bool,
    posecnn_dir: str | os.PathLike | None,
    results_csv: str | os.PathLike | None,
    seed: int,
    min_score: float | None,
) -> tuple[InitSource, Lookup]:
    """Where the initial poses of the frames ``refs`` come from, and how a frame's estimates are looked up."""
    if posecnn_dir is not None:
        pdir = Path(posecnn_dir)
        if not pdir.is_dir():
            raise ConvertError(f"{pdir}: no such PoseCNN results folder")
        return InitSource("posecnn", str(pdir)), _posecnn_lookup(pdir, refs, by_keyframe, min_score)
    if results_csv is not None:
        table, init = csv_init(results_csv, min_score)
        return init, _csv_lookup(table)
    return InitSource("perturbed", seed=int(seed)), _no_lookup


def _ycbv_scenes(refs: Sequence[YcbvFrameRef], data_dir: Path) -> list[tuple[str, list[tuple[str, FrameLoader]]]]:
    """(sequence, [(meta file, load)]) of the frames ``refs``, in order (flat frames: the folder's name)."""
    scenes: dict[str, list[tuple[str, FrameLoader]]] = {}
    for r in refs:
        scenes.setdefault(r.seq or data_dir.name, []).append((str(r.path(META_SUFFIX)), lambda r=r: read_ycbv_frame(r)))
    return list(scenes.items())


def _check_keyframe_names(refs: Sequence[YcbvFrameRef], keyframes: Path) -> None:
    """Each keyframe line's sequence names a bag in the output folder: one plain name (else
    :class:`~spore_ros.tools.output_paths.OutputPathError` naming the line)."""
    numbers = [n for n, ln in enumerate(keyframes.read_text().splitlines(), start=1) if ln.strip()]
    for n, ref in zip(numbers, refs, strict=False):
        if ref.seq:
            contained_name(ref.seq, f"{keyframes} line {n}", shown=f"{ref.seq}/{ref.frame}")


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
            (dropped, its label pixels made background) or "error" (raise); see :mod:`spore_ros.tools.convert`.
        min_score: results instances scoring below it are ignored (None: none is).
        ray: a :class:`spore_core.distributed.RayTarget`: one Ray task per bag (on a file system the workers
            share), the same bags byte for byte and the same manifest; None: here, one after the other.
    """
    data_dir, out_dir, result_options = Path(data_dir), Path(out_dir), result_file_options(missing_init, min_score)
    if posecnn_dir is not None and results_csv is not None:
        raise ValueError("give posecnn_dir or results_csv, not both")
    try:
        refs = read_keyframes(keyframes, data_dir) if keyframes is not None else list_ycbv_frames(data_dir)
    except YcbvFormatError as err:
        raise ConvertError(str(err)) from err
    if keyframes is not None:
        _check_keyframe_names(refs, Path(keyframes))
    init, lookup = _ycbv_init(refs, keyframes is not None, posecnn_dir, results_csv, seed, min_score)
    scenes = _ycbv_scenes(refs, data_dir)
    options = {
        "dataset": "ycbv",
        "init": asdict(init),
        "keyframes": str(keyframes or ""),
        "skip_bad": skip_bad,
        **result_options,
    }
    return convert_scenes(
        "ycbv",
        scenes,
        out_dir,
        init_function(init, registry, lookup, missing_init),
        registry,
        options,
        init,
        skip_bad,
        progress,
        max_frames_per_bag,
        ray,
    )
