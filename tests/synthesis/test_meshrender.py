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


def test_error_map_row_and_recorded_font(tmp_path, toy):
    """With per-vertex errors a second row of panels is drawn, coloured (not skin), and the
    caption size is recorded in the PNG text for the report's legibility check."""
    from lsfcorpus.report.html import _png_text
    from lsfcorpus.report.meshrender import FONT_PX_KEY, vertex_errors

    v, f, deltas, _ = toy
    b = deltas.shape[0]
    truth = np.full(b, 0.5)
    coeffs = {"close": truth + 0.01, "far": np.zeros(b)}
    errors = vertex_errors(v, deltas, coeffs, truth)
    np.testing.assert_allclose(vertex_errors(v, deltas, {"same": truth}, truth)["same"], 0.0)
    assert errors["far"].max() > 10 * errors["close"].max()
    plain = render_modes(v, f, deltas, coeffs, {}, tmp_path / "plain.png", dpi=100,
                         panel_size_in=2.0)
    out = render_modes(v, f, deltas, coeffs, {}, tmp_path / "err.png", errors=errors,
                       dpi=100, panel_size_in=2.0, font_px=13)
    assert _png_text(out.read_bytes())[FONT_PX_KEY] == "13"
    assert FONT_PX_KEY not in _png_text(plain.read_bytes())
    a, e = imread(plain)[..., :3], imread(out)[..., :3]
    assert e.shape[0] > 1.5 * a.shape[0]  # the error row beneath
    lower = e[e.shape[0] // 2:]
    blue_green = (lower[..., 2] > lower[..., 0] + 0.15).mean()  # viridis, not skin
    assert blue_green > 0.05, blue_green
