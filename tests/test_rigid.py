"""Batched rigid fits: the blocked, temporary-free path against scipy's own Kabsch, block by block."""

from __future__ import annotations

import numpy as np
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from usd_retarget.geometry.rigid import fit_groups


def _moving_groups(frames=7, n=300, groups=4, seed=0):
    rng = np.random.default_rng(seed)
    reference = rng.normal(size=(n, 3))
    labels = rng.integers(0, groups, n)
    rot = Rotation.random(frames * groups, random_state=seed).as_matrix().reshape(frames, groups, 3, 3)
    shift = rng.normal(size=(frames, groups, 3))
    points = np.einsum("fnij,nj->fni", rot[:, labels], reference) + shift[:, labels]
    return reference, points + 1e-3 * rng.normal(size=points.shape), labels, rot


def test_fit_groups_matches_scipy_kabsch_and_every_block_size():
    reference, points, labels, truth = _moving_groups()
    weights = np.random.default_rng(1).random(len(labels)) + 0.1
    whole = fit_groups(reference, points, labels, weights=weights)
    for block in (1, 9 * len(labels), 9 * len(labels) * 3):                # 1 frame, 1 frame, 3 frames a block
        part = fit_groups(reference, points, labels, weights=weights, block_elements=block)
        assert_allclose(part.rotations, whole.rotations, atol=1e-12)
        assert_allclose(part.residual_sq, whole.residual_sq, rtol=1e-10)
    for f in (0, 4):
        for g in range(4):
            sel = labels == g
            c_ref = np.average(reference[sel], axis=0, weights=weights[sel])
            c_now = np.average(points[f, sel], axis=0, weights=weights[sel])
            r, _ = Rotation.align_vectors(points[f, sel] - c_now, reference[sel] - c_ref, weights=weights[sel])
            assert_allclose(whole.rotations[f, g], r.as_matrix(), atol=1e-9)
            assert_allclose(whole.rotations[f, g], truth[f, g], atol=1e-2)          # the noise is small
            moved = (reference[sel] - c_ref) @ r.as_matrix().T + c_now
            assert_allclose(whole.residual_sq[f, g], (weights[sel] * ((moved - points[f, sel]) ** 2).sum(1)).sum(),
                            rtol=1e-8)


def test_fit_groups_takes_float32_frames_without_copying_them_whole():
    reference, points, labels, _ = _moving_groups()
    f32 = points.astype(np.float32)
    a = fit_groups(reference, f32, labels)
    b = fit_groups(reference, f32.astype(np.float64), labels)
    assert_allclose(a.rotations, b.rotations, atol=1e-12)


def test_fit_groups_reads_points_by_column_as_it_would_read_their_copies():
    """points= (a vertex fitted in two groups, as skinning counts it once per influence) gives the
    fits of the gathered copy of the frames, residuals too."""
    rng = np.random.default_rng(3)
    frames = rng.normal(size=(7, 40, 3))
    vert = np.concatenate([np.arange(40), np.arange(0, 40, 3)])            # some vertices twice
    labels = np.concatenate([np.arange(40) % 3, np.arange(0, 40, 3) % 3 + 1]) % 4
    weights = rng.uniform(0.1, 1.0, size=vert.size)
    ref = frames[0][vert] + rng.normal(scale=0.01, size=(vert.size, 3))
    copied = fit_groups(ref, frames[:, vert], labels, groups=4, weights=weights)
    by_column = fit_groups(ref, frames, labels, groups=4, weights=weights, points=vert)
    for a, b in zip((copied.rotations, copied.translations, copied.reference_centroids, copied.residual_sq),
                    (by_column.rotations, by_column.translations, by_column.reference_centroids, by_column.residual_sq)):
        assert_allclose(b, a, rtol=1e-10, atol=1e-12)
