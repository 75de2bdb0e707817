"""Trust metrics on small coefficient arrays with answers worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.synthesis.metrics import cardinality, rest_coef_sum, roughness


def test_cardinality_counts_shapes_above_005_in_valid_frames():
    X = np.array(
        [
            [0.0, 0.06, 0.5, 0.05],  # 2 active (0.05 itself is not above)
            [1.0, 1.0, 1.0, 1.0],  # 4
            [np.nan] * 4,  # invalid: left out
            [0.0, -0.2, 0.0, 0.0],  # 1 (an unbounded mode's negative shape is active too)
        ]
    )
    assert cardinality(X) == pytest.approx((2 + 4 + 1) / 3)
    assert cardinality(X, threshold=0.9) == pytest.approx(4 / 3)
    assert np.isnan(cardinality(np.full((3, 2), np.nan)))


def test_roughness_is_zero_on_a_line_and_two_on_a_parabola():
    t = np.arange(10.0)
    assert roughness(np.stack([t, 3 - 0.5 * t], axis=1)) == pytest.approx(0.0)
    assert roughness(np.stack([t**2, -(t**2)], axis=1)) == pytest.approx(2.0)


def test_roughness_never_differences_across_an_invalid_frame():
    # A line with a jump of 100 at frame 5, and frame 5 invalid: the only triples that
    # would see the jump straddle the invalid frame, so the answer stays 0.
    x = np.arange(10.0)
    x[5:] += 100.0
    X = x[:, None].copy()
    X[5] = np.nan
    assert roughness(X) == pytest.approx(0.0, abs=1e-12)
    X[4] = np.nan  # now triples (2,3,4) and (4,5,6) are gone as well, (6,7,8) remains
    assert roughness(X) == pytest.approx(0.0, abs=1e-12)
    # Without the invalid frame the jump is seen: |d2| = 100 at t = 4 and t = 5, of 8 triples.
    assert roughness(x[:, None]) == pytest.approx(200.0 / 8)
    assert np.isnan(roughness(X[:2]))


def test_rest_sum_is_the_mean_activation_of_valid_neutral_frames():
    X = np.array([[0.1, 0.2], [0.0, 0.0], [0.5, 0.5], [np.nan, np.nan]])
    neutral = np.array([True, True, False, True])
    assert rest_coef_sum(X, neutral) == pytest.approx(0.15)  # (0.3 + 0) / 2, NaN row left out
    assert np.isnan(rest_coef_sum(X, None))
    assert np.isnan(rest_coef_sum(X, np.zeros(4, bool)))
