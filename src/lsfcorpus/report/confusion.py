"""Figures of the evaluation: confusion matrix and per-class F1 bars (PNG, written atomically).

Uses matplotlib's object API (``Figure`` + Agg canvas), not ``pyplot``: no global state, no
display backend needed, safe in parallel workflow jobs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lsfcorpus.io.atomic import atomic_path
from lsfcorpus.report.palette import label_colours, text_colour, tint


def _save(fig: Figure, path: str | Path, dpi: int) -> Path:
    path = Path(path)
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return path


def _label_ticks(ticks, names: list[str]) -> None:
    """Each tick label on a box of its label's colour (the report's one palette)."""
    colours = label_colours(names)
    for tick, name in zip(ticks, names, strict=True):
        tick.set_color(text_colour(colours[name]))
        tick.set_bbox({"boxstyle": "round,pad=0.2", "fc": colours[name], "ec": "none"})


def plot_confusion(
    counts: pd.DataFrame,
    normalised: pd.DataFrame,
    path: str | Path,
    *,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Heat map of the row-normalised confusion matrix, each cell annotated with its count.

    Parameters
    ----------
    counts : DataFrame (true labels x predicted labels) of int
    normalised : DataFrame, same shape
        Row-normalised values in [0, 1] (NaN rows drawn blank).
    path : path
        PNG to write.
    title : str, optional
    dpi : int

    Returns
    -------
    Path
    """
    if counts.shape != normalised.shape:
        raise ValueError(f"counts {counts.shape} and normalised {normalised.shape} differ")
    n_rows, n_cols = counts.shape
    size = max(4.0, 0.6 * max(n_rows, n_cols) + 2.0)
    fig = Figure(figsize=(size + 1.0, size), layout="constrained")
    ax = fig.add_subplot()
    values = np.ma.masked_invalid(normalised.to_numpy(dtype=float))
    im = ax.imshow(values, cmap="Greys", vmin=0.0, vmax=1.0, aspect="auto")
    fig.colorbar(im, ax=ax, label="fraction of the true class")
    ax.set_xticks(range(n_cols), [str(c) for c in counts.columns], rotation=45, ha="right")
    ax.set_yticks(range(n_rows), [str(i) for i in counts.index])
    ax.set_xlabel("predicted")
    ax.set_ylabel("true (manual)")
    _label_ticks(ax.get_xticklabels(), [str(c) for c in counts.columns])
    _label_ticks(ax.get_yticklabels(), [str(i) for i in counts.index])
    c = counts.to_numpy()
    for i in range(n_rows):  # cell labels: a loop over the (small) matrix
        for j in range(n_cols):
            v = values[i, j]
            dark = bool(v is not np.ma.masked and v > 0.6)
            ax.text(j, i, f"{int(c[i, j])}", ha="center", va="center", fontsize=8,
                    color="white" if dark else "black")
    if title:
        ax.set_title(title)
    return _save(fig, path, dpi)


def plot_per_class_f1(
    per_class: pd.DataFrame,
    path: str | Path,
    *,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Grouped bars of precision, recall and F1 per class.

    Parameters
    ----------
    per_class : DataFrame indexed by label with columns ``precision``, ``recall``, ``f1``
        (and optionally ``support``, shown under the labels).
    path : path
        PNG to write.
    title : str, optional
    dpi : int

    Returns
    -------
    Path
    """
    missing = [c for c in ("precision", "recall", "f1") if c not in per_class.columns]
    if missing:
        raise ValueError(f"per_class lacks columns {missing}")
    labels = [str(i) for i in per_class.index]
    if "support" in per_class.columns:
        labels = [f"{lab}\n(n={int(s)})" for lab, s in zip(labels, per_class["support"],
                                                           strict=True)]
    x = np.arange(len(labels))
    fig = Figure(figsize=(max(5.0, 0.9 * len(labels) + 2.0), 4.0), layout="constrained")
    ax = fig.add_subplot()
    width = 0.27
    # Each label's bars in its colour: precision palest, F1 full (legend in greys).
    colours = label_colours([str(i) for i in per_class.index])
    for k, (col, pale) in enumerate((("precision", 0.6), ("recall", 0.3), ("f1", 0.0))):
        vals = np.nan_to_num(per_class[col].to_numpy(dtype=float), nan=0.0)
        ax.bar(x + (k - 1) * width, vals, width, label=col, edgecolor="#444", linewidth=0.5,
               color=[tint(colours[str(i)], pale) for i in per_class.index])
    ax.set_xticks(x, labels, fontsize=8)
    _label_ticks(ax.get_xticklabels(), [str(i) for i in per_class.index])
    ax.set_ylim(0.0, 1.18)
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    ax.set_ylabel("score")
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(fc=tint("#555555", p), ec="#444", lw=0.5, label=c)
                       for c, p in (("precision", 0.6), ("recall", 0.3), ("f1", 0.0))],
              loc="upper center", ncols=3, fontsize=8, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title)
    return _save(fig, path, dpi)


def plot_reliability(
    bins: list[dict], path: str | Path, *, ece: float | None = None, title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Reliability diagram: accuracy against mean confidence per confidence bin (bars, with
    the frame count of each bin), the diagonal being perfect calibration.

    Parameters
    ----------
    bins : list of dict
        ``lo, hi, n, confidence, accuracy`` per bin
        (:func:`lsfcorpus.annotation.evaluate.calibration`).
    path : path
        PNG to write.
    ece : float, optional
        Expected calibration error, shown in the title.
    """
    fig = Figure(figsize=(4.2, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    lo = np.array([b["lo"] for b in bins], dtype=float)
    hi = np.array([b["hi"] for b in bins], dtype=float)
    n = np.array([b["n"] for b in bins], dtype=float)
    acc = np.array([np.nan if b["accuracy"] is None else b["accuracy"] for b in bins], float)
    filled = n > 0
    ax.bar(lo[filled], acc[filled], width=(hi - lo)[filled], align="edge", color="#666666",
           edgecolor="white", label="accuracy")
    ax.plot([0, 1], [0, 1], color="0.4", lw=1, ls="--", label="calibrated")
    for x, y, k in zip((lo + hi)[filled] / 2, acc[filled], n[filled], strict=True):
        ax.text(x, min(y + 0.02, 0.97), f"{int(k)}", ha="center", fontsize=6)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("confidence")
    ax.set_ylabel("frame accuracy")
    head = title or "reliability"
    ax.set_title(head if ece is None else f"{head}\nECE {ece:.3f}", fontsize=9)
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    return _save(fig, path, dpi)
