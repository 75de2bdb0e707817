"""Eq. 1: RBF retargeting from actor neutral markers to avatar marker vertices."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.kernel_ridge import KernelRidge

from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.retarget import KERNELS, fit_retarget, retarget


@pytest.mark.parametrize("kernel", KERNELS)
def test_neutral_markers_land_exactly_on_their_vertices(rng, kernel):
    src = rng.normal(size=(40, 3)) * 50
    tgt = src * 0.9 + rng.normal(size=(40, 3)) * 5 + [0, 100, 0]
    f = fit_retarget(src, tgt, kernel=kernel)
    np.testing.assert_allclose(f(src), tgt, atol=1e-8)
    frames = np.stack([src, src + 1.0, src])
    frames[1, 3] = np.nan
    out = f(frames)
    assert out.shape == frames.shape
    assert np.isnan(out[1, 3]).all() and np.isfinite(np.delete(out[1], 3, axis=0)).all()
    np.testing.assert_allclose(out[2], tgt, atol=1e-8)
    np.testing.assert_allclose(retarget(frames[2], src, tgt), tgt, atol=1e-8)


@pytest.mark.parametrize("kernel", KERNELS)
def test_affine_maps_are_reproduced_everywhere(rng, kernel):
    """The linear polynomial term makes the interpolant exact on affine maps."""
    A = np.eye(3) * 1.3 + rng.normal(size=(3, 3)) * 0.1
    b = np.array([10.0, -5.0, 3.0])
    src = rng.normal(size=(30, 3)) * 40
    f = fit_retarget(src, src @ A.T + b, kernel=kernel)
    x = rng.normal(size=(7, 11, 3)) * 60
    np.testing.assert_allclose(f(x), x @ A.T + b, atol=1e-6)


@pytest.mark.parametrize(("kernel", "phi"), [
    ("cubic", lambda r: r**3),  # eq. 1 as written
    ("thin_plate_spline", lambda r: np.where(r > 0, r**2 * np.log(np.maximum(r, 1e-300)), 0.0)),
])
def test_each_kernel_is_its_rbf_system_solved_by_hand(rng, kernel, phi):
    """f(x) = Σ w_k φ(|x − c_k|) + a·x + d, with [Φ P; Pᵀ 0][w; a, d] = [t; 0]."""
    src = rng.normal(size=(20, 3)) * 30
    tgt = src + np.sin(src / 10) * 4
    dist = np.linalg.norm(src[:, None] - src[None], axis=2)
    P = np.hstack([np.ones((20, 1)), src])
    K = np.block([[phi(dist), P], [P.T, np.zeros((4, 4))]])
    coef = np.linalg.solve(K, np.vstack([tgt, np.zeros((4, 3))]))
    x = rng.normal(size=(30, 3)) * 35
    d = np.linalg.norm(x[:, None] - src[None], axis=2)
    by_hand = phi(d) @ coef[:20] + np.hstack([np.ones((30, 1)), x]) @ coef[20:]
    np.testing.assert_allclose(fit_retarget(src, tgt, kernel=kernel)(x), by_hand, atol=1e-6)
    # The two kernels agree at the neutral markers and differ away from them.
    other = next(k for k in KERNELS if k != kernel)
    assert np.abs(fit_retarget(src, tgt, kernel=other)(x) - by_hand).max() > 0.01


def test_gaussian_variant_matches_kernel_ridge_in_the_interpolation_limit(rng):
    """STYLE §2.9: Gaussian RBF without polynomial == KernelRidge(rbf) as alpha -> 0."""
    src = rng.normal(size=(25, 3))
    tgt = np.sin(src) + src[:, [1, 2, 0]]
    eps = 0.7  # RBFInterpolator: exp(-(eps r)^2); KernelRidge: exp(-gamma r^2)
    f = fit_retarget(src, tgt, kernel="gaussian", degree=-1, epsilon=eps)
    kr = KernelRidge(alpha=1e-10, kernel="rbf", gamma=eps**2).fit(src, tgt)
    x = rng.normal(size=(50, 3))
    np.testing.assert_allclose(f(x), kr.predict(x), atol=1e-4)


def test_bad_neutral_markers_raise():
    src = np.arange(15.0).reshape(5, 3) ** 1.5
    with pytest.raises(InputError, match="no finite"):
        fit_retarget(np.where(np.arange(5)[:, None] == 2, np.nan, src), src)
    with pytest.raises(InputError, match="share a position"):
        fit_retarget(np.vstack([src, src[:1]]), np.vstack([src, src[:1]]))


def test_the_kernels_are_the_schemas():
    from lsfcorpus.config import key_schema

    assert tuple(key_schema("retarget.kernel")["enum"]) == KERNELS
    assert key_schema("retarget.kernel")["default"] == KERNELS[0] == "cubic"  # eq. 1
