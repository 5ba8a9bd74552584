"""The manifest of a conversion's output folder (``manifest.json``): every finished bag with its frame counts, file
size and the options that made it, saved atomically after each bag, so that an interrupted run resumes at the
first unfinished one (:func:`is_done`) and a bag made with other options is converted again.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from spore_core.datasets.pose_files import MAX_ROTATION_DEVIATION
from spore_ros.tools.convert_report import ConvertError, SceneReport
from spore_ros.tools.output_paths import write_text_atomic

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "spore-convert/1"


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


def write_manifest(out_dir: Path, data: dict[str, Any]) -> Path:
    # atomic: a crash leaves the old or the new manifest, never half of one
    return write_text_atomic(out_dir / MANIFEST, json.dumps(data, indent=1, sort_keys=True))


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes (hex), read in 1 MiB pieces."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def is_done(entry: dict | None, bag: Path, options: dict[str, Any]) -> bool:
    """The manifest ``entry`` of ``bag`` says it is complete: the file is there, of the size and SHA-256 entered
    when it was written and verified, and was made with ``options`` (an entry without a SHA-256 is not)."""
    return (
        bool(entry)
        and entry.get("options") == options
        and bag.is_file()
        and entry.get("bytes") == bag.stat().st_size
        and entry.get("sha256") == file_sha256(bag)
    )


def resumed_report(name: str, scene: str, bag: Path, entry: dict[str, Any]) -> SceneReport:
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


def save_manifest(out_dir: Path, manifest: dict[str, Any]) -> str:
    """Write the manifest with its top-level ``rotation_deviation`` (largest of its scenes) and tolerance."""
    manifest["rotation_deviation"] = max(
        (float(e.get("rotation_deviation", 0.0)) for e in manifest["scenes"].values()), default=0.0
    )
    manifest["rotation_tolerance"] = MAX_ROTATION_DEVIATION
    return str(write_manifest(out_dir, manifest))


def manifest_entry(rep: SceneReport, bag: Path, options: dict[str, Any]) -> dict[str, Any]:
    """The manifest entry of one written and verified bag (``rep`` its report, ``options`` what made it)."""
    return {
        "bag": bag.name,
        "scene": rep.scene,
        "frames": rep.frames,
        "skipped": rep.skipped,
        "dropped_objects": rep.dropped_objects,
        "objects_without_init": rep.objects_without_init,
        "rotation_deviation": rep.rotation_deviation,
        "bytes": bag.stat().st_size,
        "sha256": file_sha256(bag),
        "options": options,
    }
