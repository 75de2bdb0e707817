"""Model files: round trips (no pickle), versions recorded, atomic writes, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hmmlearn.hmm import GMMHMM

import lsfcorpus
from lsfcorpus.annotation.composite import build_composite
from lsfcorpus.annotation.decode import annotate
from lsfcorpus.annotation.discriminative import annotate_discriminative, train_discriminative
from lsfcorpus.annotation.features import fit_feature_scaler
from lsfcorpus.annotation.gmmhmm import FastGMMHMM, model_parameters
from lsfcorpus.annotation.persist import load_model, save_model
from lsfcorpus.annotation.train import TrainResult, train_class_model
from lsfcorpus.errors import InputError


def trained(rng, shift=0.0, n_mix=2) -> TrainResult:
    X = rng.normal(shift, 1.0, (200, 3))
    return train_class_model([X[:100], X[100:]], n_states=2, n_mix=n_mix, seeds=(0,),
                             n_iter=10, class_name=f"c{shift}")


def same_model(a, b):
    for k, v in model_parameters(a).items():
        np.testing.assert_array_equal(getattr(b, k), v, err_msg=k)
    assert (a.n_components, a.n_mix, a.covariance_type) == (b.n_components, b.n_mix,
                                                            b.covariance_type)


def test_train_result_round_trip(rng, tmp_path):
    res = trained(rng)
    path = save_model(tmp_path / "joy.npz", res)
    back = load_model(path)
    assert isinstance(back, TrainResult) and isinstance(back.model, FastGMMHMM)
    same_model(res.model, back.model)
    np.testing.assert_array_equal(back.model.covar_floor, res.model.covar_floor)
    for f in ("log_likelihood", "converged", "history", "seed", "warnings", "fallback",
              "status", "class_name", "n_frames", "n_states", "n_mix", "repairs", "bic",
              "attempts"):
        assert getattr(back, f) == getattr(res, f), f
    X = rng.normal(size=(30, 3))
    assert np.array_equal(back.model.predict(X), res.model.predict(X))


def test_composite_round_trip_decodes_the_same(rng, tmp_path):
    models = {"joy": trained(rng, 0.0).model, "neutral_joy": trained(rng, 3.0, n_mix=1).model}
    scaler = fit_feature_scaler([rng.normal(size=(50, 3))])
    comp = build_composite(models, prob_out=0.02, scaler=scaler, frame_step=2)
    back = load_model(save_model(tmp_path / "composite.npz", comp))
    same_model(comp.model, back.model)
    assert back.state_class.tolist() == comp.state_class.tolist()
    assert (back.classes, back.prob_out, back.frame_step, back.padded) == (
        comp.classes, comp.prob_out, comp.frame_step, comp.padded)
    X = rng.normal(size=(40, 3))
    a, b = annotate(comp, X), annotate(back, X)
    assert a.label.tolist() == b.label.tolist()
    np.testing.assert_array_equal(a.confidence, b.confidence)
    light = load_model(tmp_path / "composite.npz", inference=True)
    assert type(light.model).__name__ == "MixtureChain"
    same_model(comp.model, light.model)
    c = annotate(light, X)
    assert c.label.tolist() == a.label.tolist()
    np.testing.assert_array_equal(c.confidence, a.confidence)


def _heavy_imports_after(code: str, heavy: tuple[str, ...]) -> list[str]:
    """The modules of ``heavy`` that a fresh Python process has imported after ``code``."""
    import ast
    import subprocess
    import sys

    probe = f"\nimport sys\nprint(sorted(m for m in {heavy!r} if m in sys.modules))\n"
    out = subprocess.run([sys.executable, "-c", code + probe], capture_output=True, text=True,
                         check=True).stdout
    return ast.literal_eval(out.strip())


def test_annotating_imports_neither_scikit_learn_nor_hmmlearn_models(rng, tmp_path):
    """The annotate stage runs once per take and model set: loading a composite and a
    discriminative model and labelling a take must not pay for scikit-learn's import.

    numba is imported: the decoders' passes are its kernels (lsfcorpus.annotation.passes),
    which took the annotate call from 1.1 to 0.06 CPU-s per demo take; its import and the
    load of the cached kernels cost about 0.5 CPU-s once per process."""
    models = {"joy": trained(rng, 0.0).model, "neutral_joy": trained(rng, 3.0).model}
    save_model(tmp_path / "c.npz", build_composite(models, scaler=fit_feature_scaler(
        [rng.normal(size=(50, 3))])))
    X = [rng.normal(size=(60, 3)), rng.normal(1.0, 1.0, (60, 3))]
    y = [np.full(60, "neutral", dtype=object), np.full(60, "joy", dtype=object)]
    save_model(tmp_path / "d.npz", train_discriminative(X, y))
    code = (
        "import sys, numpy as np\n"
        "from lsfcorpus.annotation.persist import load_model\n"
        "from lsfcorpus.annotation.decode import annotate\n"
        "from lsfcorpus.annotation.discriminative import annotate_discriminative\n"
        "from lsfcorpus.annotation.features import smooth_features\n"
        f"X = smooth_features(np.random.default_rng(0).normal(size=(80, 3)), 100.0, 0.02)\n"
        f"a = annotate(load_model({str(tmp_path / 'c.npz')!r}, inference=True), X)\n"
        f"b = annotate_discriminative(load_model({str(tmp_path / 'd.npz')!r}), X)\n"
        "assert len(a.label) == len(b.label) == 80\n"
    )
    assert _heavy_imports_after(code, ("sklearn", "hmmlearn.hmm", "hmmlearn.base",
                                       "scipy.ndimage")) == []


def test_scaler_and_discriminative_round_trip(rng, tmp_path):
    X = [rng.normal(size=(60, 4)), rng.normal(1.0, 1.0, (60, 4))]
    y = [np.full(60, "neutral", dtype=object), np.full(60, "joy", dtype=object)]
    m = train_discriminative(X, y)
    back = load_model(save_model(tmp_path / "disc.npz", m))
    np.testing.assert_array_equal(back.coef, m.coef)
    assert back.classes == m.classes and back.n_train == m.n_train
    T = rng.normal(size=(25, 4))
    assert annotate_discriminative(m, T).label.tolist() == annotate_discriminative(
        back, T).label.tolist()
    sc = load_model(save_model(tmp_path / "scaler.npz", m.scaler))
    np.testing.assert_array_equal(sc.transform(T), m.scaler.transform(T))


def test_plain_gmmhmm_and_versions_recorded(rng, tmp_path):
    stock = GMMHMM(n_components=2, n_mix=1, init_params="")
    stock.n_features = 2
    stock.startprob_ = np.array([0.3, 0.7])
    stock.transmat_ = np.array([[0.9, 0.1], [0.2, 0.8]])
    stock.weights_ = np.ones((2, 1))
    stock.means_ = rng.normal(size=(2, 1, 2))
    stock.covars_ = np.ones((2, 1, 2))
    path = save_model(tmp_path / "m.npz", stock)
    back = load_model(path)
    same_model(stock, back)
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
    assert meta["lsfcorpus_version"] == lsfcorpus.__version__
    assert meta["kind"] == "gmmhmm" and meta["format_version"] == 1
    assert "hmmlearn_version" in meta


def test_errors_and_atomicity(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="readable"):
        load_model(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.ones(3))
    with pytest.raises(InputError, match="metadata"):
        load_model(tmp_path / "other.npz")
    with pytest.raises(TypeError, match="cannot save"):
        save_model(tmp_path / "bad.npz", object())
    assert not (tmp_path / "bad.npz").exists()
    assert not list(tmp_path.glob(".*part*"))


def test_features_and_actor_norm_save_without_scikit_learn(tmp_path):
    """The features and actor-norm jobs fit arrays and save them: saving must not import
    hmmlearn's model classes and scikit-learn (a second of start-up per job, measured)."""
    code = (
        "import sys, numpy as np\n"
        "from lsfcorpus.annotation.features import fit_actor_norm, fit_model_features\n"
        "from lsfcorpus.annotation.persist import load_model, save_model\n"
        "rng = np.random.default_rng(0)\n"
        "X = rng.uniform(0, 1, size=(200, 4))\n"
        "phase = np.array(['neutral'] * 100 + ['peak'] * 100, dtype=object)\n"
        "norm = fit_actor_norm([X], [phase], actor='a1')\n"
        f"save_model({str(tmp_path / 'norm.npz')!r}, norm)\n"
        "scaler, _ = fit_model_features([(X, 100.0, norm)], normalise='range')\n"
        f"save_model({str(tmp_path / 'scaler.npz')!r}, scaler)\n"
        f"back = load_model({str(tmp_path / 'scaler.npz')!r})\n"
        "assert np.array_equal(back.transform(X), scaler.transform(X))\n"
    )
    assert _heavy_imports_after(code, ("sklearn", "hmmlearn.hmm", "hmmlearn.base")) == []
