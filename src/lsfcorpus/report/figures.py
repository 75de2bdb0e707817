"""Report figures drawn from what the stages wrote: label timelines (paper fig. 3) and IE
segmentations (paper fig. 4). Matplotlib with the Agg backend; PNG files."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from lsfcorpus.io.annotations import frames_to_segments

#: Colours close to the paper's fig. 3 (anger blue, joy pink, surprise white → light grey here,
#: fear cyan, sadness yellow, disgust green), neutral grey.
PAPER_COLOURS = {
    "anger": "#1f4fd1",
    "joy": "#ff69b4",
    "surprise": "#c9c9de",
    "fear": "#00bcd4",
    "sadness": "#f2d600",
    "disgust": "#2e9d3a",
    "neutral": "#7a7a7a",
}
PHASE_COLOURS = {"neutral": "#1f4fd1", "transition": "#00bcd4", "peak": "#2e9d3a"}


def label_colours(labels: Sequence[str]) -> dict[str, str]:
    """A colour per label: the paper's for its six emotions, tab10 for any other."""
    extra = iter(plt.get_cmap("tab10").colors)
    out = {}
    for lab in labels:
        out[lab] = PAPER_COLOURS.get(lab) or matplotlib.colors.to_hex(next(extra))
    return out


def _bands(
    ax, labels: np.ndarray, rate: float, offset: float, y: float, h: float, colours: dict[str, str]
) -> None:
    for s, e, lab in frames_to_segments(labels, rate).itertuples(index=False):
        ax.add_patch(plt.Rectangle((offset + s, y), e - s, h, color=colours.get(lab, "#000"), lw=0))


def _text(ax, labels: np.ndarray, rate: float, offset: float, y: float) -> None:
    for s, e, lab in frames_to_segments(labels, rate).itertuples(index=False):
        if e - s > 0.25:
            ax.text(offset + 0.5 * (s + e), y, lab, ha="center", va="center", fontsize=7)


def timeline_figure(
    time_s: np.ndarray,
    auto: np.ndarray,
    manual: np.ndarray,
    labels: Sequence[str],
    path: str | Path,
    *,
    title: str = "",
    seconds_per_line: float = 6.0,
    colours: dict[str, str] | None = None,
    manual_colours: dict[str, str] | None = None,
) -> None:
    """Automatic labels as colour bands, manual labels as text and a thin bar beneath,
    one line per ``seconds_per_line`` seconds (the paper's fig. 3)."""
    time_s = np.asarray(time_s, dtype=float)
    auto, manual = np.asarray(auto, dtype=object), np.asarray(manual, dtype=object)
    rate = 1.0 / float(np.median(np.diff(time_s)))
    n_lines = max(1, int(np.ceil((time_s[-1] - time_s[0] + 1.0 / rate) / seconds_per_line)))
    colours = colours or label_colours(labels)
    manual_colours = manual_colours or colours
    height = 0.62 * n_lines + 0.9
    fig, axes = plt.subplots(n_lines, 1, figsize=(10, height), squeeze=False)
    line = np.floor((time_s - time_s[0]) / seconds_per_line).astype(int)
    for i, ax in enumerate(axes[:, 0]):
        sel = np.flatnonzero(line == i)
        if len(sel):
            offset = time_s[sel[0]] - time_s[0] - i * seconds_per_line
            _bands(ax, auto[sel], rate, offset, 0.45, 0.55, colours)
            _bands(ax, manual[sel], rate, offset, 0.0, 0.12, manual_colours)
            _text(ax, manual[sel], rate, offset, 0.29)
        ax.set_xlim(0, seconds_per_line)
        ax.set_ylim(0, 1)
        ax.set_yticks([])
        ax.set_xticks([])
        ax.text(
            -0.01,
            0.5,
            f"{i * seconds_per_line:.0f} s",
            transform=ax.transAxes,
            ha="right",
            va="center",
            fontsize=7,
        )
        for side in ("top", "right", "left"):
            ax.spines[side].set_visible(False)
    handles = [Patch(color=colours[lab], label=lab) for lab in labels if lab in colours]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.suptitle(f"{title}  (bands: automatic; text and thin bar: manual)", fontsize=9)
    fig.subplots_adjust(
        left=0.06, right=0.99, top=1 - 0.35 / height, bottom=0.45 / height, hspace=0.35
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def segmentation_figure(
    time_s: np.ndarray,
    phase: np.ndarray,
    manual: np.ndarray,
    path: str | Path,
    *,
    title: str = "",
    seconds_per_line: float = 6.0,
) -> None:
    """IE segmentation as neutral / transition / peak bands with the manual labels (fig. 4)."""
    manual = np.asarray(manual, dtype=object)
    manual_colours = {
        lab: PHASE_COLOURS["neutral" if lab == "neutral" else "peak"]
        for lab in set(manual) - {None}
    }
    timeline_figure(
        time_s,
        phase,
        manual,
        list(PHASE_COLOURS),
        path,
        title=title,
        seconds_per_line=seconds_per_line,
        colours=PHASE_COLOURS,
        manual_colours=manual_colours,
    )
