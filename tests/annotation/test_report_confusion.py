"""The evaluation figures: PNGs written atomically, NaN rows allowed, shapes checked."""

from __future__ import annotations

import doctest

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.annotation import (
    composite,
    evaluate,
    features,
    segment,
    train,
)
from lsfcorpus.report.confusion import plot_confusion, plot_per_class_f1


def test_confusion_png_with_an_empty_row(tmp_path):
    counts = pd.DataFrame([[5, 1], [0, 0]], index=["a", "b"], columns=["a", "b"])
    norm = pd.DataFrame([[5 / 6, 1 / 6], [np.nan, np.nan]], index=["a", "b"],
                        columns=["a", "b"])
    out = plot_confusion(counts, norm, tmp_path / "sub" / "c.png", title="t")
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="differ"):
        plot_confusion(counts, norm.iloc[:1], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_per_class_png(tmp_path):
    table = pd.DataFrame({"precision": [1.0, 0.5], "recall": [0.5, np.nan],
                          "f1": [2 / 3, np.nan], "support": [4, 0]}, index=["a", "b"])
    assert plot_per_class_f1(table, tmp_path / "f1.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="lacks"):
        plot_per_class_f1(table[["f1"]], tmp_path / "g.png")


@pytest.mark.parametrize("module", [composite, evaluate, features, segment, train])
def test_docstring_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
