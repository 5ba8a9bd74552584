"""Identity swaps: a detection that puts an id at the place of another tracked object.

A detector's ids are not always its own from frame to frame: two mugs may come back with their instance ids
swapped, or one object's id on its neighbour. Re-initialised from such a detection, the tracks take the wrong
identities, and their poses, refined into the right pixels, look as good as right ones. The geometry tells it:
:func:`identity_swaps` compares each detection with the tracks' predicted poses (their last poses moved by the
scene's motion), by the objects' centroids (their translation errors are a few centimetres, an identity swap moves
an id by the distance between two objects).

A detection of id A is a swap onto tracked id B when its centroid lies within ``SWAP_GATE`` mean radii
(``(r_A + r_B) / 2``, :attr:`spore_core.objects.registry.ObjectModel.radius`) of B's predicted centroid, and
farther than that and than twice the distance to B from A's own predicted centroid. Only tracked objects that are
not lost are compared (a lost one's pose is not trusted).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from spore_core.objects.registry import ObjectModel

#: the distance gate of :func:`identity_swaps`, in mean bounding radii of the two objects
SWAP_GATE = 1.0


def _centre(model: ObjectModel, T: np.ndarray) -> np.ndarray:
    """(3,) the model's centroid at camera-from-object pose ``T`` (4, 4), metres."""
    return T[:3, :3] @ model.centroid + T[:3, 3]


def identity_swaps(
    detected: Mapping[int, np.ndarray],
    predicted: Mapping[int, np.ndarray],
    models: Mapping[int, ObjectModel],
    gate: float = SWAP_GATE,
) -> dict[int, int]:
    """Detected id -> the tracked id whose place its detection takes (module docstring), for the ids of
    ``detected`` (id -> (4, 4) detector pose) that have a ``predicted`` pose (id -> (4, 4), the tracks not lost);
    ids without a model in ``models`` are left out. Poses are camera-from-object, metres."""
    ids = [i for i in predicted if i in models]
    if len(ids) < 2:
        return {}
    pred = np.stack([_centre(models[i], predicted[i]) for i in ids])  # (N, 3)
    radius = np.array([models[i].radius for i in ids])
    out = {}
    for a, T in detected.items():
        if a not in predicted or a not in models:
            continue
        d = np.linalg.norm(pred - _centre(models[a], T), axis=1)  # (N,) to every tracked centroid
        own = ids.index(a)
        reach = gate * (radius + radius[own]) / 2.0
        d_own = d[own]
        d[own] = np.inf
        b = int(np.argmin(d - reach))  # the tracked object the detection is deepest inside the gate of
        if d[b] < reach[b] and d_own > max(reach[b], 2.0 * d[b]):
            out[int(a)] = int(ids[b])
    return out
