"""The weights rule both animation exports share: checks, invalid frames held."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.corpus.weights import check_weights, hold_last_valid


def test_hold_last_valid():
    w = np.array([[np.nan, 1.0], [0.2, 0.3], [np.inf, 0.0], [np.nan, np.nan], [0.4, 0.5]])
    filled, n_bad = hold_last_valid(w)
    np.testing.assert_array_equal(filled, [[0, 0], [0.2, 0.3], [0.2, 0.3], [0.2, 0.3],
                                           [0.4, 0.5]])
    assert n_bad == 3 and np.isnan(w[0, 0])  # input untouched


def test_check_weights_names_the_expected_shape():
    assert check_weights([[0.5, 1.0]], 2, 30.0).dtype == np.float64
    with pytest.raises(ValueError, match=r"weights must be \(n_frames, 3\), got \(1, 2\)"):
        check_weights([[0.5, 1.0]], 3, 30.0)
    with pytest.raises(ValueError, match="at least one frame"):
        check_weights(np.zeros((0, 2)), 2, 30.0)
    with pytest.raises(ValueError, match="positive frame rate"):
        check_weights([[0.5, 1.0]], 2, 0.0)
