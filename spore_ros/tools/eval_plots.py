"""PNG plots of an evaluation (matplotlib, Agg backend: no display needed).

- :func:`plot_accuracy_curves`: accuracy (share of objects with error below a threshold) over thresholds
  0..10 cm, one line per method, one panel per metric (ADD, AD, ADI); the legend carries each AUC.
- :func:`plot_pose_overlay`: the depth image with model surface points projected under each method's poses
  (and the ground truth), to see at a glance where the initial and refined poses sit.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: headless machines and CI have no display
import matplotlib.pyplot as plt
import numpy as np

from spore_core.frame import Frame
from spore_core.geometry import transform_points
from spore_core.metrics import AUC_MAX_THRESHOLD_M, PoseErrors, auc
from spore_core.objects.registry import ObjectModel
from spore_ros.tools.output_paths import atomic_output

METRICS = ("add", "ad", "adi")
#: fixed colours so that a method looks the same in every plot
COLOURS = {"ground truth": "#2ca02c", "init": "#d62728", "icp": "#1f77b4", "spore": "#ff7f0e"}


def _save(fig: plt.Figure, path: str | Path) -> Path:
    """Lay out, write atomically (creating the folder) and close a figure; returns the PNG path."""
    fig.tight_layout()
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(fig)
    return Path(path)


def accuracy_curve(errors_m: np.ndarray, thresholds_m: np.ndarray) -> np.ndarray:
    """(T,) percent of ``errors_m`` (n,) at or below each threshold (T,), metres."""
    e = np.sort(np.asarray(errors_m, dtype=np.float64).ravel())
    if len(e) == 0:
        raise ValueError("accuracy_curve of an empty error list is undefined")
    return 100.0 * np.searchsorted(e, np.asarray(thresholds_m, dtype=np.float64), side="right") / len(e)


def plot_accuracy_curves(errors: Mapping[str, PoseErrors], path: str | Path, n_thresholds: int = 200) -> Path:
    """Write the accuracy-threshold curves of each method (methods with no object are left out) to ``path``."""
    errors = {n: e for n, e in errors.items() if len(e.add)}
    if not errors:
        raise ValueError("no method has any object with ground truth to plot")
    th = np.linspace(0.0, AUC_MAX_THRESHOLD_M, n_thresholds)
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.6), sharey=True)
    for ax, metric in zip(axes, METRICS):
        for name, e in errors.items():
            vals = getattr(e, metric)
            ax.plot(
                th * 100.0, accuracy_curve(vals, th), label=f"{name} (AUC {auc(vals):.1f})", color=COLOURS.get(name)
            )
        ax.set_title(metric.upper())
        ax.set_xlabel("threshold [cm]")
        ax.set_xlim(0, AUC_MAX_THRESHOLD_M * 100.0)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    axes[0].set_ylabel("accuracy [%]")
    return _save(fig, path)


def project(K: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (N, 3) camera-frame points -> ((N, 2) pixel u, v; (N,) bool in front, z > 0)."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    uv = np.stack([K[0, 0] * p[:, 0] / zs + K[0, 2], K[1, 1] * p[:, 1] / zs + K[1, 2]], axis=-1)
    return uv, front


def plot_pose_overlay(
    frame: Frame,
    poses: Mapping[str, np.ndarray],
    registry: Mapping[int, ObjectModel],
    path: str | Path,
    n_points: int = 400,
    title: str = "",
) -> Path:
    """Depth image of ``frame`` with model points projected under each method's (M, 4, 4) poses.

    ``poses`` maps method name -> poses in ``frame.object_ids`` order; the ground truth is added when the
    frame has it. Points outside the image or behind the camera are not drawn.
    """
    h, w = frame.size
    fig, ax = plt.subplots(figsize=(w / 100.0 + 1.5, h / 100.0 + 0.6))
    d = np.where(frame.depth > 0, frame.depth, np.nan)
    im = ax.imshow(d, cmap="gray_r", interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.035, label="depth [m]")
    layers = dict(poses)
    if frame.gt_poses is not None:
        layers = {"ground truth": frame.gt_poses, **layers}
    for k, (name, T_all) in enumerate(layers.items()):
        T_all = np.asarray(T_all, dtype=np.float64)
        if T_all.shape != (len(frame.object_ids), 4, 4):
            raise ValueError(f"{name}: poses must be (M={len(frame.object_ids)}, 4, 4), got {T_all.shape}")
        colour = COLOURS.get(name, f"C{k + 4}")
        for j, (obj_id, T) in enumerate(zip(frame.object_ids, T_all)):
            pts = registry[int(obj_id)].points
            pts = pts[:: max(1, len(pts) // n_points)]
            uv, front = project(frame.K, transform_points(T, pts))
            ok = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            ax.scatter(uv[ok, 0], uv[ok, 1], s=1.0, c=colour, alpha=0.6, linewidths=0, label=name if j == 0 else None)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_title(title or f"frame {frame.meta.get('image_id', '')}", fontsize=9)
    ax.legend(loc="upper right", fontsize=7, markerscale=6)
    ax.set_axis_off()
    return _save(fig, path)
