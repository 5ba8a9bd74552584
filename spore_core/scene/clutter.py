"""Observed clutter as an obstacle: the depth of the pixels labelled clutter
(:data:`spore_core.frame.CLUTTER_LABEL_BASE`), objects that stand in the scene without a pose to place a model at.

Only the visible surface of clutter is observed. It is an obstacle of the refined objects as another object's
surface samples are (:func:`spore_core.scene.surface_distance.scene_contacts`), with the changes its missing back
side forces:

- distance: that to the nearest observed clutter point y (a k-d tree over the back-projected clutter pixels of
  valid depth, at most :data:`MAX_POINTS` of them), within ``cutoff_m`` only (+inf farther);
- inside: a point x is inside the clutter when the camera would see it behind the observed surface (it projects
  onto a clutter pixel of valid depth z_o and lies deeper, z > z_o), and no deeper behind its nearest observed
  point y than the surface around y extends, nor than :data:`MAX_DEPTH_M`: |x - y| <= min(distance of y to the
  clutter's nearest edge point, MAX_DEPTH_M). Edge points are clutter pixels next to a pixel that is neither
  clutter nor in front of it (background, a farther object, no depth): the silhouette's true outline, not that of
  something occluding it. So a point seen past the clutter's edge (an object touching it from behind or beside,
  whose nearest clutter points lie on that edge) is not inside, where the rule of a modelled object (the
  neighbours' normals) would call it inside for want of the back face; and thin clutter (a clamp, scissors)
  lying on an object does not make that object intersecting. Intersecting takes a point deeper than eps (1 cm):
  a pose pushed 1 cm or more into clutter has points in the band up to MAX_DEPTH_M;
- support: a point in contact (|d| < eps) is supported when more than ``quorum`` of its ``k`` nearest observed
  points have normals (:func:`spore_core.scene.observed_normals.observed_normals`, facing the camera) pointing up,
  the rule of a modelled object.

What the camera does not see cannot support or be penetrated: an object resting on clutter hides the contact, so
its support polygon comes from the clutter visible around its footprint (a partial one can leave it "unstable"),
and clutter thinner than MAX_DEPTH_M along the viewing ray (a sheet seen face-on) is taken deeper than it is (an
object touching its back is judged intersecting it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from spore_core.frame import CLUTTER_LABEL_BASE, backproject_pixels, is_clutter, mask_window, valid_depth

#: most observed clutter points the distances and support votes use (an even subsample of its pixels)
MAX_POINTS = 20000
#: pixels around the clutter's silhouette the observed normals are computed in (their smoothing reaches 4 px)
NORMALS_MARGIN_PX = 8
#: a neighbouring pixel this much closer to the camera occludes the clutter (its outline there is no edge), metres
OCCLUDER_M = 0.01
#: deepest a point counts inside clutter behind its visible surface, metres: thin clutter (a clamp, scissors)
#: lying or leaning on an object is about this thick where it touches
MAX_DEPTH_M = 0.015


@dataclass(frozen=True)
class ClutterSurface:
    """The observed surface of a frame's clutter, in the camera frame.

    Attributes:
        points: (P, 3) float64 observed clutter points ``p_cam``, metres (P <= :data:`MAX_POINTS`).
        normals: (P, 3) float64 their observed unit normals, facing the camera (0 where undefined).
        reach: (P,) float64 how deep behind each point the clutter is taken to be: its distance to the clutter's
            nearest edge point, at most ``max_depth_m``, metres.
        window: (v0, v1, u0, u1) image window holding the clutter's pixels.
        depth: (v1 - v0, u1 - u0) float64 observed depth of each clutter pixel of valid depth, metres, 0 elsewhere.
        K: (3, 3) intrinsics of the depth image, pixels.
        tree: k-d tree over ``points``.
    """

    points: np.ndarray
    normals: np.ndarray
    reach: np.ndarray
    window: tuple[int, int, int, int]
    depth: np.ndarray
    K: np.ndarray
    tree: cKDTree = field(repr=False, compare=False)

    def behind(self, points: np.ndarray) -> np.ndarray:
        """(Q,) bool: which (Q, 3) camera-frame points (metres) project onto a clutter pixel of valid depth and lie
        deeper than its observed depth (pixel centres at integer coordinates)."""
        points = np.asarray(points, dtype=np.float64)
        z = points[:, 2]
        v0, v1, u0, u1 = self.window
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            uf = self.K[0, 0] * points[:, 0] / z + self.K[0, 2] + 0.5 - u0
            vf = self.K[1, 1] * points[:, 1] / z + self.K[1, 2] + 0.5 - v0
        on = (z > 1e-6) & (uf >= 0) & (uf < u1 - u0) & (vf >= 0) & (vf < v1 - v0)  # False for NaN / inf
        out = np.zeros(len(points), dtype=bool)
        z_obs = self.depth[vf[on].astype(np.int64), uf[on].astype(np.int64)]
        out[on] = (z_obs > 0) & (z[on] > z_obs)
        return out

    def contacts(
        self, points: np.ndarray, up: np.ndarray | None, *, k: int, need: int, cutoff_m: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance of (Q, 3) camera-frame points to the clutter and its support votes.

        Args:
            points: (Q, 3) query points, metres.
            up: (3,) unit up direction (the table normal) in the camera frame, or None (no support votes).
            k: neighbours of the vote; need: how many of them must point up.
            cutoff_m: points farther than this from every observed clutter point are not near it, metres.
        Returns:
            (Q,) float64 signed distances, metres (negative inside, +inf beyond ``cutoff_m``) and (Q,) bool
            up votes (False without ``up`` or beyond ``cutoff_m``).
        """
        points = np.asarray(points, dtype=np.float64)
        d = np.full(len(points), np.inf)
        votes = np.zeros(len(points), dtype=bool)
        if not len(points):
            return d, votes
        r, _ = self.tree.query(points, k=1, distance_upper_bound=cutoff_m)
        near = np.nonzero(np.isfinite(r))[0]
        if not len(near):
            return d, votes
        x = points[near]
        kk = min(k, len(self.points))
        dist, idx = self.tree.query(x, k=kk)
        dist, idx = dist.reshape(len(x), kk), idx.reshape(len(x), kk)
        inside = self.behind(x) & (dist[:, 0] <= self.reach[idx[:, 0]])
        d[near] = np.where(inside, -dist[:, 0], dist[:, 0])
        if up is not None:
            votes[near] = (self.normals[idx] @ np.asarray(up, dtype=np.float64) > 0).sum(axis=1) >= min(need, kk)
        return d, votes


def _edges(clutter: np.ndarray, z: np.ndarray, at_border: np.ndarray) -> np.ndarray:
    """(h, w) bool edge pixels of the clutter in a window: clutter pixels of valid depth with a 4-neighbour that is
    neither clutter nor :data:`OCCLUDER_M` in front of it.

    Args:
        clutter: (h, w) bool clutter pixels (valid depth or not); z: (h, w) depth, metres, 0 where invalid.
        at_border: (4,) bool, whether the window's top, bottom, left, right side is the image's (the clutter goes
            on beyond the image: no edge there).
    """
    h, w = clutter.shape
    pad_c = np.pad(clutter, 1, constant_values=True)
    pad_z = np.pad(z, 1)
    for side, beyond in zip(((0, slice(None)), (-1, slice(None)), (slice(None), 0), (slice(None), -1)), at_border):
        if not beyond:  # inside the image: a neighbour the window left out is not clutter (the window holds it all)
            pad_c[side] = False
    edge = np.zeros((h, w), dtype=bool)
    for dv, du in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nc = pad_c[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        nz = pad_z[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
        occluder = (nz > 0) & (nz < z - OCCLUDER_M)
        edge |= ~nc & ~occluder
    return edge & clutter & (z > 0)


def clutter_surface(
    depth: np.ndarray, K: np.ndarray, labels: np.ndarray, max_points: int = MAX_POINTS, max_depth_m: float = MAX_DEPTH_M
) -> ClutterSurface | None:
    """The observed surface of the clutter of a frame (see the module docstring), None when it has no clutter
    pixel of valid depth.

    Args:
        depth: (H, W) metres, 0 / non-finite = invalid; K: (3, 3) its intrinsics, pixels.
        labels: (H, W) label image; clutter is the values :func:`spore_core.frame.is_clutter` names.
        max_points: most observed points kept for distances and votes (an even subsample of the pixels).
        max_depth_m: deepest a point counts inside the clutter behind its visible surface, metres.
    """
    from spore_core.scene.observed_normals import observed_normals

    depth, K, labels = np.asarray(depth), np.asarray(K, dtype=np.float64), np.asarray(labels)
    if not labels.size or labels.max() < CLUTTER_LABEL_BASE:  # most frames: no clutter, one pass over the labels
        return None
    silhouette = is_clutter(labels)
    valid = valid_depth(depth)
    win = mask_window(silhouette, NORMALS_MARGIN_PX)
    if win is None or not (silhouette & valid).any():
        return None
    v0, v1, u0, u1 = win
    H, W = depth.shape
    z = np.where(valid[v0:v1, u0:u1], depth[v0:v1, u0:u1], 0.0).astype(np.float64)
    sil = silhouette[v0:v1, u0:u1]
    window_depth = np.where(sil, z, 0.0)
    ev, eu = np.nonzero(_edges(sil, z, np.array([v0 == 0, v1 == H, u0 == 0, u1 == W])))
    v, u = np.nonzero(window_depth > 0)
    stride = max(1, -(-len(v) // max_points))
    v, u = v[::stride], u[::stride]
    points = backproject_pixels(u + u0, v + v0, z[v, u], K)
    reach = np.full(len(points), float(max_depth_m))
    if len(ev):
        edge_points = backproject_pixels(eu + u0, ev + v0, z[ev, eu], K)
        reach = np.minimum(reach, cKDTree(edge_points).query(points, k=1, distance_upper_bound=max_depth_m)[0])
    normals = observed_normals(depth, K, win)[v + v0, u + u0].astype(np.float64)
    return ClutterSurface(
        points=points, normals=normals, reach=reach, window=win, depth=window_depth, K=K, tree=cKDTree(points)
    )
