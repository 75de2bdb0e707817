"""Eqs. 2–6: the batched solve against known answers and independent scipy solvers."""

from __future__ import annotations

from dataclasses import replace

import numba
import numpy as np
import pytest
from scipy.optimize import lsq_linear, minimize

from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.solve import (
    MODES,
    SolveParams,
    bounds_energy,
    frame_objective,
    objective_scales,
    roughness_energy,
    solve_frames,
    take_objective,
    temporal_chains,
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
              SolveParams(mode="paper", alpha_bounds=0.0, alpha_thinshell=0.0, ridge=0.0),
              SolveParams(mode="sparse", tikhonov=0.0, l1=0.0, ridge=0.0, l_inf=-1.0,
                          l_sup=2.0)):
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


@pytest.mark.parametrize("mode", ["bounds", "thinshell", "paper"])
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
    for mode in ("none", "bounds", "thinshell", "paper"):
        X = solve_frames(targets, rest, basis, G, SolveParams(mode=mode)).X
        frac[mode] = np.mean((X < -0.05) | (X > 1.05))
    assert frac["bounds"] < frac["thinshell"] and frac["paper"] < frac["thinshell"]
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
    res = solve_frames(t, rest, basis, G, SolveParams(), rate=100.0)
    for i in (3, 4):
        assert not res.valid[i] and np.isnan(res.X[i]).all() and np.isnan(res.residual_mm[i])
        assert res.iterations[i] == 0 and not res.converged[i]
    assert res.valid.sum() == t.shape[0] - 2 and np.isfinite(res.X[res.valid]).all()
    m = rest.shape[0]
    assert SolveParams(min_visible=0.5).min_markers(m) == int(np.ceil(0.5 * m))
    assert SolveParams(min_visible=2).min_markers(m) == 2
    assert solve_frames(t, rest, basis, G, SolveParams(min_visible=2), rate=100.0).valid[3]


def test_residual_is_the_rms_marker_distance(problem):
    rest, basis, G, _, targets = problem
    res = solve_frames(targets, rest, basis, G, SolveParams(), rate=100.0)
    pred = rest + np.einsum("fb,bmc->fmc", res.X, basis)
    d = np.linalg.norm(targets - pred, axis=-1)
    np.testing.assert_allclose(res.residual_mm, np.sqrt(np.nanmean(d**2, axis=1)), rtol=1e-9)


@pytest.mark.parametrize("mode", ["paper", "sparse"])
def test_warm_start_and_thread_count_do_not_change_the_optimum(problem, mode):
    rest, basis, G, _, targets = problem
    p = SolveParams(mode=mode, tol=1e-9)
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
        solve_frames(targets, rest, basis[:, :3], G, SolveParams(mode="sparse"))
    with pytest.raises(InputError, match="frame rate"):
        solve_frames(targets, rest, basis, G, SolveParams(mode="temporal"))
    with pytest.raises(InputError, match="l1"):
        SolveParams(mode="sparse", l1=0.1, l_inf=-0.5)
    assert SolveParams(mode="both").mode == "paper"  # the former name still works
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
for mode in ("paper", "box", "sparse", "temporal"):
    r = solve_frames(T, rest, basis, A @ A.T / 45, SolveParams(mode=mode), rate=200.0)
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


def test_numba_cache_entry_is_stale_only_against_its_own_module(tmp_path):
    """A kernel's cache entry is rewritten only when its own module changes: an edit of another
    kernel module must not make it stale (it did, and every solve job then started a warm-up
    child), while a missing entry or an edit of its own module must."""
    import os

    from lsfcorpus.synthesis.jit import stale_entries

    a_src, b_src, a_idx, b_idx = (tmp_path / n for n in ("a.py", "b.py", "a.nbi", "b.nbi"))
    for path, t in ((a_src, 100), (a_idx, 200), (b_src, 300), (b_idx, 400)):
        path.write_text("")
        os.utime(path, (t, t))
    assert stale_entries([(a_src, a_idx), (b_src, b_idx)]) == []  # b.py newer than a.nbi: fine
    os.utime(a_src, (250, 250))
    assert stale_entries([(a_src, a_idx), (b_src, b_idx)]) == [a_idx]
    b_idx.unlink()
    assert stale_entries([(a_src, a_idx), (b_src, b_idx)]) == [a_idx, b_idx]



def test_numba_cache_is_filled_once_when_jobs_start_together(tmp_path, monkeypatch):
    """Jobs of a fresh build start side by side: one fills numba's cache while the others wait
    on its lock and then find it filled (each compiled every kernel before: 35 CPU-s per
    synthesis job), and a waiting process is really held until the lock is released."""
    import subprocess
    import sys
    import time

    from lsfcorpus.synthesis import jit

    # a second process blocks on the lock while this one holds it
    script = ("import sys, time; from pathlib import Path; "
              "from lsfcorpus.synthesis.jit import _warm_up_lock; "
              "print('ready', flush=True)\n"
              "with _warm_up_lock(Path(sys.argv[1])): print(time.time())")
    with jit._warm_up_lock(tmp_path):
        child = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)],
                                 stdout=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "ready"  # about to take the lock
        time.sleep(1.0)
        assert child.poll() is None  # still waiting
        released = time.time()
    out, _ = child.communicate(timeout=60)
    assert float(out) >= released
    # the cache found filled under the lock: no warm-up child
    calls = []
    states = iter([["stale"], []])
    monkeypatch.setattr(jit, "_CACHE_CHECKED", False)
    monkeypatch.delenv(jit.WARMING, raising=False)
    monkeypatch.setattr(jit, "stale_entries", lambda entries: next(states))
    monkeypatch.setattr(jit, "index_file", lambda k: tmp_path / "cache" / f"{k.__name__}.nbi")
    monkeypatch.setattr(jit.subprocess, "run", lambda *a, **k: calls.append(a))
    jit.ensure_disk_cache()
    assert calls == []


def _projected_gradient(x, g, lo, hi, eps=1e-10):
    """The KKT residual of min J under lo <= x <= hi: the gradient with the components that
    push against an active bound removed."""
    return np.where(x <= lo + eps, np.minimum(g, 0.0), np.where(x >= hi - eps,
                                                                  np.maximum(g, 0.0), g))


@pytest.mark.parametrize("mode", [m for m in MODES if m not in ("none", "temporal")])
def test_kernels_minimise_the_named_frame_objective(problem, mode):
    """The compiled kernels' solutions satisfy the optimality conditions of
    :func:`frame_objective` (the numpy statement of each mode's energy) on random frames."""
    rest, basis, G, _, targets = problem
    p = SolveParams(mode=mode, tikhonov=0.05, l1=0.01, s=0.05, alpha_bounds=0.05)
    res = solve_frames(targets, rest, basis, G, p)
    assert res.converged.all()
    kappa, g_scale = objective_scales(basis, G)
    hard = mode in ("box", "sparse")
    for i in range(targets.shape[0]):
        dm, Dv = _rows(targets[i], rest, basis)
        _, grad, _ = frame_objective(res.X[i], dm, Dv, G, p, kappa, g_scale)
        if hard:
            grad = _projected_gradient(res.X[i], grad, p.l_inf, p.l_sup)
            assert res.X[i].min() >= p.l_inf and res.X[i].max() <= p.l_sup
        assert np.abs(grad).max() < 1e-6, (mode, i)


def test_temporal_reaches_the_optimum_of_the_take_objective(problem):
    """ADMM over the take against the KKT conditions of :func:`take_objective` and against
    scipy's L-BFGS-B on the same objective; gaps and invalid frames do not break it."""
    rest, basis, _, _, targets = problem
    t = targets.copy()
    t[10:13] = np.nan  # a short invalid run: bridged by the chain
    p = SolveParams(mode="temporal", tikhonov=0.05, l1=0.01, temporal_s=0.03, admm_tol=1e-8,
                    admm_iter=20000)
    res = solve_frames(t, rest, basis, None, p, rate=100.0)
    assert res.converged[res.valid].all() and np.isnan(res.X[10:13]).all()
    assert not res.valid[10:13].any() and res.valid.sum() == len(t) - 3
    # The optimum over every frame, the invalid ones being free (no data term).
    bridged = solve_frames(t, rest, basis, None, replace(p, bridge_invalid=True), rate=100.0)
    X = bridged.X
    assert np.isfinite(X).all()
    J, grad = take_objective(X, t, rest, basis, None, p, 100.0)
    assert np.abs(_projected_gradient(X, grad, 0.0, 1.0)).max() < 1e-5
    b = basis.shape[0]

    def fun(z):
        J, g = take_objective(z.reshape(-1, b), t, rest, basis, None, p, 100.0)
        return J, g.ravel()

    ref = minimize(fun, np.clip(X, 0, 1).ravel() * 0.5, jac=True, method="L-BFGS-B",
                   bounds=[(0.0, 1.0)] * X.size,
                   options={"maxiter": 50000, "ftol": 1e-16, "gtol": 1e-12, "maxcor": 30})
    assert J <= ref.fun + 1e-7 * abs(ref.fun)
    np.testing.assert_allclose(X, ref.x.reshape(-1, b), atol=2e-4)
    # Smoother than the per-frame solve of the same frames, by a wide margin.
    sparse = solve_frames(t, rest, basis, None, replace(p, mode="sparse"), rate=100.0).X
    ok = slice(13, None)
    assert roughness_energy(res.X[ok], 0.03, 100.0) < 0.2 * roughness_energy(sparse[ok], 0.03,
                                                                           100.0)


def test_temporal_chains_cut_only_at_long_gaps():
    valid = np.ones(100, bool)
    valid[[0, 1]] = False
    valid[20:23] = False      # 3 frames: bridged at 100 Hz with a 0.25 s limit
    valid[50:80] = False      # 30 frames = 0.3 s: cut
    starts, ends = temporal_chains(valid, 100.0, 0.25)
    assert starts.tolist() == [2, 80] and ends.tolist() == [50, 100]


def test_default_is_neutral_at_rest_and_the_paper_mode_is_not(rng):
    """Markers at the rest pose plus 0.5 mm noise: the default solve stays at rest (sum of
    coefficients well below 0.5); eq. 4 as written pushes every coefficient off zero."""
    v = rng.normal(size=(55, 3)) * np.array([60.0, 80.0, 30.0])
    basis = rng.normal(size=(30, 55, 3)) * np.exp(-rng.uniform(0, 3, (30, 55, 1))) * 5.0
    T = v + rng.normal(scale=0.5, size=(400, 55, 3))
    default = solve_frames(T, v, basis, None, SolveParams(), rate=200.0).X
    paper = solve_frames(T, v, basis, np.eye(30), SolveParams(mode="paper"), rate=200.0).X
    rest_default, rest_paper = default.sum(axis=1).mean(), paper.sum(axis=1).mean()
    assert rest_default < 0.5 and rest_paper > 1.0 and rest_paper > 5 * rest_default
    assert (default > 0.02).sum(axis=1).mean() < 5 < 20 < (paper > 0.02).sum(axis=1).mean()
