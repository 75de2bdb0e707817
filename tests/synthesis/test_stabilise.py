"""Stabilisation (Kabsch), rigid-marker choice, gap filling and zero-phase low-pass."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.stabilise import (
    choose_rigid_markers,
    fill_gaps,
    kabsch,
    lowpass,
    stabilise,
)


def _moving_take(rng, rot, shape, n_frames=200, noise=0.0):
    """A rigid shape under random rotations (up to ±180°) and translations (±300 mm)."""
    R = rot(rng, n_frames)
    t = rng.uniform(-300, 300, (n_frames, 3))
    pos = np.einsum("fij,mj->fmi", R, shape) + t[:, None]
    return pos + noise * rng.normal(size=pos.shape), R, t


def test_kabsch_recovers_known_motion_with_nan_and_weights(rng, rotations):
    ref = rng.normal(size=(7, 3)) * 50
    pts, R, _ = _moving_take(rng, rotations, ref, 50)
    pts[::3, 2] = np.nan  # one marker missing in a third of the frames
    Rk, tk = kabsch(pts, ref, weights=rng.uniform(0.5, 2.0, (50, 7)))
    back = np.einsum("fij,fmj->fmi", Rk, np.nan_to_num(pts)) + tk[:, None]
    ok = ~np.isnan(pts).any(axis=-1)
    assert np.abs(back - ref)[ok].max() < 1e-9
    np.testing.assert_allclose(Rk, R.transpose(0, 2, 1), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(Rk), 1.0, atol=1e-12)


def test_kabsch_excludes_reflections_and_flags_too_few_markers(rng):
    ref = rng.normal(size=(6, 3))
    mirrored = (ref * [-1, 1, 1])[None]
    R, _ = kabsch(mirrored, ref)
    assert np.linalg.det(R[0]) == pytest.approx(1.0)
    two = ref[None].copy()
    two[0, 2:] = np.nan  # only 2 markers left
    R, t = kabsch(two, ref)
    assert np.isnan(R).all() and np.isnan(t).all()


def test_stabilise_undoes_rigid_motion_exactly(rng, rotations):
    head = rng.normal(size=(5, 3)) * 60
    face = rng.normal(size=(10, 3)) * 40
    pos, _, _ = _moving_take(rng, rotations, np.vstack([head, face]))
    st = stabilise(pos, rigid_idx=np.arange(5))
    assert np.nanmax(st.residual_mm) < 1e-9
    # Every frame lands on the same pose, the rigid reference included.
    assert np.abs(st.positions - st.positions[0]).max() < 1e-9
    np.testing.assert_allclose(st.positions[0, :5], st.reference, atol=1e-9)
    # The canonical frame is centred on the rigid markers.
    np.testing.assert_allclose(st.reference.mean(axis=0), 0.0, atol=1e-9)


def test_two_takes_land_in_the_same_frame(rng, rotations):
    """No cross-take pass: the reference frame comes from the rigid shape itself."""
    head = rng.normal(size=(6, 3)) * np.array([80.0, 60.0, 30.0])
    face = rng.normal(size=(12, 3)) * 40
    shape = np.vstack([head, face])
    a, _, _ = _moving_take(rng, rotations, shape, 300, noise=0.3)
    b, _, _ = _moving_take(rng, rotations, shape, 500, noise=0.3)
    sa, sb = stabilise(a, np.arange(6)), stabilise(b, np.arange(6))
    assert min(sa.frame_margins) > 0.01
    # Same place to noise level: 0.3 mm per coordinate noise, a few hundred frames.
    diff = np.abs(np.median(sa.positions, axis=0) - np.median(sb.positions, axis=0))
    assert diff.max() < 0.3
    np.testing.assert_allclose(sa.reference, sb.reference, atol=0.1)
    # And the residual is at noise level (RMS of 3-D noise about 0.3 * sqrt(3)).
    assert 0.2 < np.median(sa.residual_mm) < 0.6


def test_stabilise_marks_frames_without_enough_rigid_markers(rng, rotations):
    shape = rng.normal(size=(8, 3)) * 50
    pos, _, _ = _moving_take(rng, rotations, shape, 20)
    pos[5, 1:4] = np.nan  # 2 of the 4 rigid markers left
    st = stabilise(pos, [0, 1, 2, 3])
    assert np.isnan(st.positions[5]).all() and np.isnan(st.residual_mm[5])
    assert st.n_rigid_visible[5] == 1
    assert np.isfinite(st.residual_mm[np.arange(20) != 5]).all()


def test_choose_rigid_markers_finds_the_rigid_subset(rng, rotations):
    head = rng.normal(size=(5, 3)) * 70
    rest = rng.normal(size=(15, 3)) * 40
    n_f = 300
    wobble = 6 * np.sin(np.linspace(0, 20, n_f))[:, None, None] * rng.normal(size=(1, 15, 3))
    local = np.concatenate([np.broadcast_to(head, (n_f, 5, 3)), rest + wobble], axis=1)
    R = rotations(rng, n_f)
    pos = np.einsum("fij,fmj->fmi", R, local) + rng.uniform(-100, 100, (n_f, 1, 3))
    perm = rng.permutation(20)
    chosen = choose_rigid_markers(pos[:, perm], n=5)
    np.testing.assert_array_equal(np.sort(perm[chosen]), np.arange(5))
    with pytest.raises(InputError, match="rigid markers"):
        choose_rigid_markers(np.full((10, 4, 3), np.nan), n=3)


def test_fill_gaps_fills_only_short_interior_gaps():
    rate = 100.0
    t = np.arange(60) / rate
    traj = np.stack([1 + 2 * t - 3 * t**2 + 5 * t**3, np.sin(3 * t), t], axis=-1)  # (60, 3)
    pos = np.repeat(traj[:, None, :], 4, axis=1)
    pos[10:15, 0] = np.nan  # 5 frames: filled, cubic support on both sides
    pos[30:45, 1] = np.nan  # 15 frames: too long for 0.1 s
    pos[:3, 2] = np.nan  # leading gap: stays
    pos[57:, 2] = np.nan  # trailing gap: stays
    pos[20, 3, 1] = np.nan  # one coordinate missing: the whole marker counts as missing
    pos[21, 3] = np.nan
    orig = pos.copy()
    out = fill_gaps(pos, rate, 0.1)
    np.testing.assert_array_equal(np.isnan(pos), np.isnan(orig))  # input untouched
    assert np.isfinite(out[10:15, 0]).all()
    # The cubic through the 4 neighbours is exact on the cubic x coordinate.
    np.testing.assert_allclose(out[10:15, 0, 0], traj[10:15, 0], atol=1e-9)
    assert np.isnan(out[30:45, 1]).all() and np.isnan(out[:3, 2]).all()
    assert np.isnan(out[57:, 2]).all()
    np.testing.assert_allclose(out[20:22, 3, 2], traj[20:22, 2], atol=1e-9)  # linear in z
    # max_gap_s exactly at the gap length fills it; one frame shorter does not.
    assert np.isfinite(fill_gaps(pos, rate, 0.05)[10:15, 0]).all()
    assert np.isnan(fill_gaps(pos, rate, 0.04)[10:15, 0]).all()


def test_fill_gaps_linear_without_cubic_support():
    pos = np.zeros((8, 1, 3))
    pos[:, 0, 0] = np.arange(8.0) ** 2
    pos[1:3, 0] = np.nan  # only one visible frame before the gap: linear
    out = fill_gaps(pos, 10.0, 1.0)
    np.testing.assert_allclose(out[1:3, 0, 0], [3.0, 6.0])  # line from (0, 0) to (3, 9)


def test_lowpass_is_zero_phase_and_keeps_nan(rng):
    rate, n = 100.0, 1000
    t = np.arange(n) / rate
    slow = 10 * np.sin(2 * np.pi * 1.0 * t)
    fast = 2 * np.sin(2 * np.pi * 30.0 * t)
    pos = np.zeros((n, 2, 3))
    pos[:, 0, 0] = slow + fast
    pos[:, 1, 1] = slow
    pos[400:410, 0] = np.nan
    pos[600:612, 1] = np.nan  # splits marker 1 into runs
    pos[980:985, 1] = np.nan
    pos[990:, 1] = np.nan
    pos[985:990, 1] = 5.0  # a 5-frame run between gaps: too short to filter, left as is
    out = lowpass(pos, rate, cutoff_hz=6.0)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(pos))
    inner = np.r_[100:380, 430:900]
    # The 30 Hz part is removed, the 1 Hz part passes with no lag.
    np.testing.assert_allclose(out[inner, 0, 0], slow[inner], atol=0.05)
    lags = np.arange(-5, 6)
    xc = [np.dot(out[inner, 0, 0], np.roll(slow, k)[inner]) for k in lags]
    assert lags[int(np.argmax(xc))] == 0
    np.testing.assert_array_equal(out[985:990, 1], pos[985:990, 1])
    with pytest.raises(InputError, match="cutoff"):
        lowpass(pos, rate, cutoff_hz=60.0)


def _umeyama_reference(src, dst, weights=None):
    """The former mapping.umeyama (single frame, normalised weights), kept as the check."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ma, mb = w @ src, w @ dst
    ac, bc = src - ma, dst - mb
    U, S, Vt = np.linalg.svd((bc * w[:, None]).T @ ac)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    Dm = np.diag([1.0, 1.0, d])
    R = U @ Dm @ Vt
    scale = float(np.trace(np.diag(S) @ Dm) / float(w @ np.sum(ac**2, axis=1)))
    return scale, R, mb - scale * R @ ma


def test_kabsch_with_scale_matches_umeyama_on_random_data(rng, rotations):
    for i in range(50):
        k = int(rng.integers(3, 30))
        p = rng.normal(size=(k, 3)) * 50
        q = rng.uniform(0.5, 2) * p @ rotations(rng).T + rng.normal(size=3) * 100
        q = q + rng.normal(size=(k, 3)) * (1 + 10 * (i % 2))
        if i % 3 == 0:
            q = q * [-1, 1, 1]  # a mirror image: the best proper rotation
        w = rng.uniform(0.1, 2.0, k) if i % 4 == 0 else None
        s1, R1, t1 = _umeyama_reference(p, q, w)
        R2, t2, s2 = kabsch(p[None], q, w, with_scale=True)
        np.testing.assert_allclose(s2[0], s1, rtol=1e-10)
        np.testing.assert_allclose(R2[0], R1, atol=1e-10)
        np.testing.assert_allclose(t2[0], t1, atol=1e-8)
        R3, _ = kabsch(p[None], q, w)  # without scale: the same rotation
        np.testing.assert_allclose(R3[0], R1, atol=1e-10)
