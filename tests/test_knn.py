"""The k-NN index (spore_core.scene.knn) returns the exact k nearest points, nearest first, as a brute force does."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spore_core.scene.knn import KnnIndex


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 300),
    q=st.integers(0, 50),
    k=st.integers(1, 12),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([1e-3, 0.1, 10.0]),
)
def test_knn_matches_brute_force(n: int, q: int, k: int, seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    pts, x = rng.normal(size=(n, 3)) * scale, rng.normal(size=(q, 3)) * scale
    idx, d2 = KnnIndex(pts).query(x, k)
    kk = min(k, n)
    assert idx.shape == d2.shape == (q, kk) and idx.dtype == np.int64
    brute = np.sort(((x[:, None] - pts[None]) ** 2).sum(-1), axis=1)[:, :kk]  # (q, kk) the true k smallest
    np.testing.assert_allclose(d2, brute, rtol=1e-9, atol=1e-12 * scale**2)
    np.testing.assert_allclose(((x[:, None] - pts[idx]) ** 2).sum(-1), d2, rtol=1e-9, atol=1e-12 * scale**2)


def test_knn_rejects_an_empty_cloud() -> None:
    with pytest.raises(ValueError, match="at least one point"):
        KnnIndex(np.zeros((0, 3)))
