"""hmmlearn's private API, as the annotation wing uses it: a change fails here, by name.

``lsfcorpus.annotation._hmmlearn`` is the one caller of ``hmmlearn._hmmc``;
``lsfcorpus.annotation.gmmhmm.FastGMMHMM`` overrides and calls private hooks of hmmlearn's
``BaseHMM`` and ``GMMHMM``. pyproject.toml pins hmmlearn to the minor versions they were
written for; a newer hmmlearn whose private names or signatures moved must fail this test with
a message that says what to fix, not a TypeError deep inside a training run.
"""

from __future__ import annotations

import inspect
import re
import tomllib
from pathlib import Path

import hmmlearn
import numpy as np
import pytest
from hmmlearn import _hmmc
from hmmlearn.base import BaseHMM
from hmmlearn.hmm import GMMHMM

from lsfcorpus.annotation import _hmmlearn

FIX = ("the annotation wing calls hmmlearn's private API (lsfcorpus/annotation/_hmmlearn.py "
       "and gmmhmm.py); adapt them to hmmlearn {version} and update SUPPORTED, SIGNATURES and "
       "the pin in pyproject.toml, or install a supported hmmlearn ({supported})")

#: hmmlearn's private model hooks FastGMMHMM overrides or calls, with their parameters.
HOOKS = {
    BaseHMM: {
        "_init": ["self", "X", "lengths"],
        "_do_estep": ["self", "X", "lengths"],
        "_do_mstep": ["self", "stats"],
        "_compute_lower_bound": ["self", "curr_logprob"],
        "_accumulate_sufficient_statistics": ["self", "stats", "X", "lattice", "posteriors",
                                              "fwdlattice", "bwdlattice"],
        "_initialize_sufficient_statistics": ["self"],
        "_estep_begin": ["self"],
        "_compute_posteriors_log": ["self", "fwdlattice", "bwdlattice"],
        "_check": ["self"],
    },
    GMMHMM: {
        "_init": ["self", "X", "lengths"],
        "_fix_priors_shape": ["self"],
        "_init_covar_priors": ["self"],
        "_compute_log_likelihood": ["self", "X"],
        "_do_mstep": ["self", "stats"],
        "_initialize_sufficient_statistics": ["self"],
    },
}


def _fix() -> str:
    return FIX.format(version=hmmlearn.__version__, supported=", ".join(_hmmlearn.SUPPORTED))


def test_installed_hmmlearn_is_a_supported_minor_version():
    minor = ".".join(hmmlearn.__version__.split(".")[:2])
    assert minor in _hmmlearn.SUPPORTED, (
        f"hmmlearn {hmmlearn.__version__} is not among the versions whose private API the "
        f"annotation wing was written for ({', '.join(_hmmlearn.SUPPORTED)}): " + _fix())


def test_pyproject_pins_hmmlearn_to_the_supported_minor_versions():
    root = Path(__file__).resolve().parents[2]
    deps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
    (spec,) = [d for d in deps if re.match(r"hmmlearn\b", d)]
    lowest = min(_hmmlearn.SUPPORTED, key=lambda v: tuple(map(int, v.split("."))))
    highest = max(_hmmlearn.SUPPORTED, key=lambda v: tuple(map(int, v.split("."))))
    major, minor = map(int, highest.split("."))
    assert f">={lowest}" in spec and f"<{major}.{minor + 1}" in spec, (
        f"pyproject.toml requires '{spec}': pin hmmlearn to the minor versions "
        f"{', '.join(_hmmlearn.SUPPORTED)} whose private API lsfcorpus/annotation/_hmmlearn.py "
        "uses (an upper bound below the next minor version)")


@pytest.mark.parametrize("name", sorted(_hmmlearn.SIGNATURES))
def test_private_hmmc_functions_keep_their_signatures(name):
    fn = getattr(_hmmc, name, None)
    assert fn is not None, f"hmmlearn._hmmc.{name} is gone: " + _fix()
    doc = (fn.__doc__ or "").strip().splitlines()
    got = doc[0] if doc else "(no signature)"
    assert got == _hmmlearn.SIGNATURES[name], (
        f"hmmlearn._hmmc.{name} changed its signature: expected "
        f"'{_hmmlearn.SIGNATURES[name]}', got '{got}': " + _fix())


@pytest.mark.parametrize("cls, name", [(c, n) for c, hooks in HOOKS.items() for n in hooks],
                         ids=lambda v: getattr(v, "__name__", v))
def test_private_model_hooks_keep_their_parameters(cls, name):
    fn = getattr(cls, name, None)
    assert fn is not None, f"hmmlearn {cls.__name__}.{name} is gone: " + _fix()
    got = list(inspect.signature(fn).parameters)
    assert got == HOOKS[cls][name], (
        f"hmmlearn {cls.__name__}.{name} takes {got}, FastGMMHMM was written for "
        f"{HOOKS[cls][name]}: " + _fix())


def test_adapter_agrees_with_a_two_state_chain_by_hand():
    pi = np.array([0.6, 0.4])
    A = np.array([[0.9, 0.1], [0.2, 0.8]])
    logp = np.log(np.array([[0.9, 0.1], [0.8, 0.2], [0.05, 0.95]]))
    path_lp, states, ll, fwd, bwd = _hmmlearn.viterbi_forward_backward(pi, A, logp)
    p = np.exp(logp)
    alpha = pi * p[0]
    for t in range(1, len(p)):  # forward by hand over 3 frames
        alpha = (alpha @ A) * p[t]
    assert ll == pytest.approx(np.log(alpha.sum()))
    assert np.logaddexp.reduce(fwd[-1]) == pytest.approx(ll)
    assert np.logaddexp.reduce(fwd[0] + bwd[0]) == pytest.approx(ll)
    assert states.tolist() == [0, 0, 1]
    assert path_lp == pytest.approx(np.log(0.6 * 0.9 * 0.9 * 0.8 * 0.1 * 0.95))
