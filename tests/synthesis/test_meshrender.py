"""The side-by-side mode render (fig. 2 style) writes a real, non-blank PNG."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from lsfcorpus.report.meshrender import posed_vertices, render_modes, view_rotation


def test_render_modes_writes_a_png(tmp_path, toy):
    v, f, deltas, _ = toy
    b = deltas.shape[0]
    coeffs = {"bounds": np.full(b, 0.5), "both": np.zeros(b)}
    out = render_modes(v, f, deltas, coeffs, {"bounds": "bounds\nrmse 0.10", "both": "both"},
                       tmp_path / "fig" / "modes.png", title="peak frame")
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(out)
    assert img.shape[1] > img.shape[0]  # two panels side by side
    gray = img[..., :3].mean(axis=-1)
    assert (gray < 0.9).mean() > 0.05  # a shaded mesh, not a blank page
    assert list(tmp_path.joinpath("fig").iterdir()) == [out]  # no temporary left behind


def test_posing_and_view():
    v = np.zeros((2, 3))
    d = np.array([[[1.0, 0, 0], [0, 0, 0]], [[0, 2.0, 0], [0, 0, 1.0]]])
    np.testing.assert_allclose(posed_vertices(v, d, [1.0, 0.5]), [[1, 1, 0], [0, 0, 0.5]])
    with pytest.raises(ValueError):
        posed_vertices(v, d, [np.nan, 0.0])
    R = view_rotation(0.0, 90.0)
    np.testing.assert_allclose(R @ [0, 0, 1.0], [1.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(view_rotation(30, -40)), 1.0)
