"""Initial poses of converted frames (:mod:`spore_ros.tools.convert`): from a results file (PoseCNN folder, BOP
results CSV; objects without an estimate kept as clutter, dropped or an error, :data:`MISSING_INIT`) or the
ground truth perturbed reproducibly from (seed, scene, frame index).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spore_core.datasets.bop_io import BopFormatError, read_bop_results_csv
from spore_core.datasets.pose_files import Estimates
from spore_core.frame import Frame
from spore_core.objects.registry import ObjectModel
from spore_core.synthesis.init_error import sample_init_poses
from spore_ros.tools.convert_frames import InitFunction, drop_objects
from spore_ros.tools.convert_report import ConvertError

#: what to do with an object the init source (results file) has no pose for: keep it in its frame as clutter (the
#: default), drop it from its frame (its pixels made background), or stop
MISSING_INIT = ("keep", "skip", "error")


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


def _models_of(frame: Frame, registry: Mapping[int, ObjectModel] | None, where: str) -> list[ObjectModel]:
    if registry is None:
        raise ConvertError(f"{where}: perturbing ground truth into initial poses needs an object registry")
    return [registry[int(i)] for i in frame.object_ids]


def init_function(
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
        frame.meta["rejected_estimates"] = est.rejected  # counted in the scene's report by prepare_frame
        missing = [int(i) for i in frame.object_ids if int(i) not in est.poses]
        if missing and missing_init == "error":
            low = f"; {est.below_min_score} instance(s) below the minimum score ignored" if est.below_min_score else ""
            raise ConvertError(
                f"{where}: {est.source or init.describe()} has no pose for objects {missing}{low} "
                "(--missing-init keep keeps such objects in their frames as clutter, skip drops "
                "them)"
            )
        dropped = drop_objects(frame, missing, missing_init == "keep") if missing else 0
        ids = [int(i) for i in frame.object_ids]
        frame.init_poses = np.stack([est.poses[i] for i in ids]) if ids else np.zeros((0, 4, 4))
        return est.deviation, dropped

    return init_for


def csv_init(
    results_csv: str | Path, min_score: float | None = None
) -> tuple[dict[tuple[int, int], Estimates], InitSource]:
    """Initial poses from a BOP results CSV: {(scene_id, im_id): estimates} and their source record."""
    try:
        table = read_bop_results_csv(results_csv, min_score=min_score)
    except (OSError, BopFormatError) as err:
        raise ConvertError(f"cannot read results {results_csv}: {err}") from err
    return table, InitSource("csv", str(results_csv))


def result_file_options(missing_init: str, min_score: float | None) -> dict[str, Any]:
    """The manifest options of how results files are read (checked)."""
    if missing_init not in MISSING_INIT:
        raise ValueError(f"missing_init must be one of {MISSING_INIT}, got {missing_init!r}")
    if min_score is not None and not np.isfinite(min_score):
        raise ValueError(f"min_score must be a finite number, got {min_score}")
    return {"missing_init": missing_init, "min_score": None if min_score is None else float(min_score)}
