"""Eqs. 2–6: the batched solve against known answers and independent scipy solvers."""

from __future__ import annotations

from dataclasses import replace

import numba
import numpy as np
import pytest
from scipy.optimize import lsq_linear, minimize

from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.solve import (
    SolveParams,
    bounds_energy,
    objective_scales,
    solve_frames,
)
from lsfcorpus.synthesis.thinshell import thinshell_gram


@pytest.fixture
def problem(toy, rng):
    """(rest (m,3), basis (b,m,3), G (b,b), X_true (f,b), noisy targets (f,m,3) with NaN)."""
    v, f, deltas, markers = toy
    rest, basis = v[markers], deltas[:, markers]
    G = thinshell_gram(v, f, deltas, markers, 1.0, 1.0)
    n_f, b = 40, basis.shape[0]
    X = np.where(rng.random((n_f, b)) < 0.5, rng.uniform(-0.2, 1.2, (n_f, b)), 0.0)
    noise = 0.2 * rng.normal(size=(n_f, *rest.shape))
    targets = rest + np.einsum("fb,bmc->fmc", X, basis) + noise
    targets[rng.random(targets.shape[:2]) < 0.1] = np.nan
    return rest, basis, G, X, targets


def _paper_objective(x, dm, Dv, G, p, kappa, trace_g):
    """Eq. 6 exactly as the paper writes it, with the documented conversion of the α's.

    ||Dm − D X||² + α'_ts XᵀGX + α'_b E_bounds(X), α'_ts = α_ts n_c κ b / tr(G),
    α'_b = α_b n_c κ (the solver's J times n_c κ; ridge left out, it is 1e-9).
    """
    a_b, a_t = p.effective_alphas
    n_c, b = dm.size, x.size
    r = Dv @ x - dm
    J = r @ r
    grad = 2 * Dv.T @ r
    hess = 2 * Dv.T @ Dv
    if a_t:
        w = a_t * n_c * kappa * b / trace_g
        J, grad, hess = J + w * x @ G @ x, grad + 2 * w * G @ x, hess + 2 * w * G
    if a_b:
        w = a_b * n_c * kappa
        e1, e2 = np.exp((p.l_inf - x) / p.s), np.exp((x - p.l_sup) / p.s)
        J += w * np.sum(e1 + e2)
        grad = grad + w * (e2 - e1) / p.s
        hess = hess + np.diag(w * (e1 + e2) / p.s**2)
    return J, grad, hess


def _rows(target, rest, basis):
    vis = ~np.isnan(target).any(axis=1)
    rows = np.repeat(vis, 3)
    D = basis.transpose(1, 2, 0).reshape(-1, basis.shape[0])
    return (target - rest).reshape(-1)[rows], D[rows]


def test_noiseless_markers_give_back_known_coefficients(problem, rng):
    rest, basis, G, X, _ = problem
    targets = rest + np.einsum("fb,bmc->fmc", X, basis)
    targets[rng.random(targets.shape[:2]) < 0.1] = np.nan
    for p in (SolveParams(mode="none"),
              SolveParams(mode="both", alpha_bounds=0.0, alpha_thinshell=0.0, ridge=0.0)):
        res = solve_frames(targets, rest, basis, G, p)
        assert res.valid.all() and res.converged.all()
        assert np.abs(res.X - X).max() < 1e-6, p.mode
        assert res.residual_mm.max() < 1e-6


@pytest.mark.parametrize("mode", ["none", "box"])
def test_missing_markers_equal_removing_their_rows(problem, mode):
    rest, basis, G, _, targets = problem
    p = SolveParams(mode=mode, ridge=0.0)
    full = solve_frames(targets, rest, basis, G, p)
    for i in (0, 7, 23):
        vis = ~np.isnan(targets[i]).any(axis=1)
        assert not vis.all()
        alone = solve_frames(targets[i:i + 1, vis], rest[vis], basis[:, vis], G, p)
        np.testing.assert_allclose(full.X[i], alone.X[0], atol=1e-7)
        assert full.n_visible[i] == vis.sum()
    # Zeros in place of the missing markers would be a different (wrong) answer.
    zeroed = np.where(np.isnan(targets), 0.0, targets)
    assert np.abs(solve_frames(zeroed, rest, basis, G, p).X - full.X).max() > 1e-2


def test_box_matches_lsq_linear(problem):
    rest, basis, G, _, targets = problem
    p = SolveParams(mode="box", ridge=0.0)
    res = solve_frames(targets, rest, basis, G, p)
    assert res.converged.all()
    assert res.X.min() >= p.l_inf and res.X.max() <= p.l_sup
    for i in range(targets.shape[0]):
        dm, Dv = _rows(targets[i], rest, basis)
        ref = lsq_linear(Dv, dm, bounds=(p.l_inf, p.l_sup), method="bvls", tol=1e-14).x
        np.testing.assert_allclose(res.X[i], ref, atol=1e-7)
    # The problem has coefficients outside [0, 1]: the box is active somewhere.
    assert ((res.X == 0.0) | (res.X == 1.0)).mean() > 0.1


@pytest.mark.parametrize("mode", ["bounds", "thinshell", "both"])
def test_smooth_modes_match_a_tightly_converged_scipy_minimum(problem, mode):
    rest, basis, G, _, targets = problem
    p = SolveParams(mode=mode, s=0.05, alpha_bounds=0.05, alpha_thinshell=0.1)
    res = solve_frames(targets, rest, basis, G, p)
    assert res.converged.all()
    kappa, _ = objective_scales(basis, G)
    for i in (0, 5, 17, 31):
        dm, Dv = _rows(targets[i], rest, basis)
        o = minimize(lambda x, dm=dm, Dv=Dv: _paper_objective(x, dm, Dv, G, p, kappa,
                                                               np.trace(G))[:2],
                     np.full(basis.shape[0], 0.5), jac=True, method="trust-exact",
                     hess=lambda x, dm=dm, Dv=Dv: _paper_objective(x, dm, Dv, G, p, kappa,
                                                                   np.trace(G))[2],
                     options={"gtol": 1e-11})
        np.testing.assert_allclose(res.X[i], o.x, atol=1e-6)


def test_modes_behave_as_the_paper_says(problem):
    """Bounds keep coefficients near [0, 1]; thin-shell only does not."""
    rest, basis, G, _, targets = problem
    frac = {}
    for mode in ("none", "bounds", "thinshell", "both"):
        X = solve_frames(targets, rest, basis, G, SolveParams(mode=mode)).X
        frac[mode] = np.mean((X < -0.05) | (X > 1.05))
    assert frac["bounds"] < frac["thinshell"] and frac["both"] < frac["thinshell"]
    assert frac["none"] > 0.05


def test_unobserved_shape_goes_to_the_middle_of_the_bounds(problem):
    rest, basis, _, _, targets = problem
    basis = basis.copy()
    basis[3] = 0.0  # a shape no marker sees
    res = solve_frames(targets, rest, basis, None, SolveParams(mode="bounds", ridge=0.0))
    np.testing.assert_allclose(res.X[:, 3], 0.5, atol=1e-8)  # argmin of E_bounds alone
    # The default ridge (1e-9) is felt only in such unseen directions, and barely.
    res = solve_frames(targets, rest, basis, None, SolveParams(mode="bounds"))
    assert 0.0 < 0.5 - res.X[0, 3] < 1e-5


def test_too_few_markers_gives_nan_not_invented_values(problem):
    rest, basis, G, _, targets = problem
    t = targets.copy()
    t[3, :-2] = np.nan  # 2 markers left
    t[4] = np.nan
    res = solve_frames(t, rest, basis, G, SolveParams())
    for i in (3, 4):
        assert not res.valid[i] and np.isnan(res.X[i]).all() and np.isnan(res.residual_mm[i])
        assert res.iterations[i] == 0 and not res.converged[i]
    assert res.valid.sum() == t.shape[0] - 2 and np.isfinite(res.X[res.valid]).all()
    m = rest.shape[0]
    assert SolveParams(min_visible=0.5).min_markers(m) == int(np.ceil(0.5 * m))
    assert SolveParams(min_visible=2).min_markers(m) == 2
    assert solve_frames(t, rest, basis, G, SolveParams(min_visible=2)).valid[3]


def test_residual_is_the_rms_marker_distance(problem):
    rest, basis, G, _, targets = problem
    res = solve_frames(targets, rest, basis, G, SolveParams())
    pred = rest + np.einsum("fb,bmc->fmc", res.X, basis)
    d = np.linalg.norm(targets - pred, axis=-1)
    np.testing.assert_allclose(res.residual_mm, np.sqrt(np.nanmean(d**2, axis=1)), rtol=1e-9)


def test_warm_start_and_thread_count_do_not_change_the_optimum(problem):
    rest, basis, G, _, targets = problem
    p = SolveParams(tol=1e-9)
    a = solve_frames(targets, rest, basis, G, p).X
    b = solve_frames(targets, rest, basis, G, replace(p, warm_start=False)).X
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        c = solve_frames(targets, rest, basis, G, p).X
    finally:
        numba.set_num_threads(n)
    assert np.abs(a - b).max() < 1e-8 and np.abs(a - c).max() < 1e-8
    inputs = targets.copy()
    solve_frames(targets, rest, basis, G, p)
    np.testing.assert_array_equal(np.isnan(inputs), np.isnan(targets))  # inputs untouched


def test_parameters_are_validated(problem):
    rest, basis, G, _, targets = problem
    with pytest.raises(InputError, match=r"solve\.mode"):
        SolveParams(mode="fast")
    with pytest.raises(InputError, match="l_inf"):
        SolveParams(l_inf=1.0, l_sup=0.0)
    with pytest.raises(InputError, match=r"solve\.s"):
        SolveParams(s=0.0)
    with pytest.raises(InputError, match="thin-shell"):
        solve_frames(targets, rest, basis, None, SolveParams(mode="thinshell"))
    with pytest.raises(ValueError, match="basis"):
        solve_frames(targets, rest, basis[:, :3], G, SolveParams())
    assert bounds_energy(np.zeros(2), 0.0, 1.0, 0.5) == pytest.approx(2 * (1 + np.exp(-2)))


_SOLVE_IN_A_PROCESS = """
import hashlib, numpy as np
from lsfcorpus.synthesis.solve import SolveParams, solve_frames
rng = np.random.default_rng(7)
basis = rng.normal(size=(45, 55, 3)) * rng.uniform(0.2, 3.0, (45, 1, 1))
rest = rng.normal(size=(55, 3)) * 50.0
X = np.clip(rng.normal(0.3, 0.3, (4000, 45)), -0.2, 1.2)
T = rest + (X @ basis.reshape(45, -1)).reshape(4000, 55, 3) + rng.normal(0, 0.5, (4000, 55, 3))
T[rng.random((4000, 55)) < 0.03] = np.nan
A = rng.normal(size=(45, 45))
h = hashlib.sha256()
for mode in ("both", "box"):
    r = solve_frames(T, rest, basis, A @ A.T / 45, SolveParams(mode=mode))
    h.update(r.X.tobytes() + r.residual_mm.tobytes())
print(h.hexdigest())
"""


@pytest.mark.slow
def test_results_do_not_depend_on_whether_numbas_cache_existed(tmp_path):
    """The first process after an install compiles the kernels; later ones load them from
    numba's cache. Numba optimises the two differently (its issue #10617), so the solve
    compiles in a child first: both processes must give the same bits."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    env.pop("LSFCORPUS_NUMBA_WARM_UP", None)
    first, second = (
        subprocess.run([sys.executable, "-c", _SOLVE_IN_A_PROCESS], env=env, check=True,
                       capture_output=True, text=True).stdout
        for _ in range(2)
    )
    assert first == second
