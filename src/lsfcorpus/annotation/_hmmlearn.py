"""The one door to hmmlearn's private API: its compiled forward, backward and Viterbi passes.

hmmlearn's ``_hmmc`` (a pybind11 extension) is not public: it may change in any release. The
annotation wing calls it (for speed, and to decode chains hmmlearn has no model class for)
only through the three functions here, so a change is fixed in one place, and
``pyproject.toml`` pins hmmlearn to the minor versions they were written against
(:data:`SUPPORTED`); ``tests/annotation/test_hmmlearn_private.py`` fails loudly, naming the
function, when the installed hmmlearn's private signatures differ from :data:`SIGNATURES`.

Importing this module imports no scikit-learn (``hmmlearn._hmmc`` does not; hmmlearn's model
classes do), so annotating a take stays light.
"""

from __future__ import annotations

import numpy as np
from hmmlearn import _hmmc

#: hmmlearn versions (major.minor) whose private ``_hmmc`` these wrappers were written for.
SUPPORTED = ("0.3",)

#: The pybind11 signatures of the private functions used, as ``_hmmc.<name>.__doc__`` gives
#: them (first line): start probabilities, transition matrix, per-frame log-likelihoods.
SIGNATURES = {
    "viterbi": "viterbi(arg0: numpy.ndarray[numpy.float64], arg1: numpy.ndarray[numpy.float64], "
               "arg2: numpy.ndarray[numpy.float64]) -> tuple[float, "
               "numpy.ndarray[numpy.int64]]",
    "forward_log": "forward_log(arg0: numpy.ndarray[numpy.float64], arg1: "
                   "numpy.ndarray[numpy.float64], arg2: numpy.ndarray[numpy.float64]) -> "
                   "tuple[float, numpy.ndarray[numpy.float64]]",
    "backward_log": "backward_log(arg0: numpy.ndarray[numpy.float64], arg1: "
                    "numpy.ndarray[numpy.float64], arg2: numpy.ndarray[numpy.float64]) -> "
                    "numpy.ndarray[numpy.float64]",
}


def viterbi(
    startprob: np.ndarray, transmat: np.ndarray, log_frameprob: np.ndarray
) -> tuple[float, np.ndarray]:
    """Log probability and state sequence of the Viterbi path (``_hmmc.viterbi``)."""
    return _hmmc.viterbi(startprob, transmat, log_frameprob)


def forward_log(
    startprob: np.ndarray, transmat: np.ndarray, log_frameprob: np.ndarray
) -> tuple[float, np.ndarray]:
    """Log-likelihood and forward log lattice (``_hmmc.forward_log``)."""
    return _hmmc.forward_log(startprob, transmat, log_frameprob)


def backward_log(
    startprob: np.ndarray, transmat: np.ndarray, log_frameprob: np.ndarray
) -> np.ndarray:
    """Backward log lattice (``_hmmc.backward_log``)."""
    return _hmmc.backward_log(startprob, transmat, log_frameprob)


def viterbi_forward_backward(
    startprob: np.ndarray, transmat: np.ndarray, log_frameprob: np.ndarray
) -> tuple[float, np.ndarray, float, np.ndarray, np.ndarray]:
    """The Viterbi path and both log lattices of one sequence: ``(path log probability,
    states, log-likelihood, forward lattice, backward lattice)``."""
    path_lp, states = viterbi(startprob, transmat, log_frameprob)
    ll, fwd = forward_log(startprob, transmat, log_frameprob)
    return path_lp, states, ll, fwd, backward_log(startprob, transmat, log_frameprob)
