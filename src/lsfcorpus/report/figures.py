"""Report figures drawn from what the stages wrote: label timelines (paper fig. 3), their
small multiples (one strip per SE take), IE segmentations (paper fig. 4) and the markers'
residuals on the face. Matplotlib with
the Agg backend; PNG files; label colours from :mod:`lsfcorpus.report.palette`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.patches import Patch

from lsfcorpus.io.annotations import frames_to_segments
from lsfcorpus.report.palette import label_colours, tint

#: The phases of an IE segmentation: neutral, then the take's emotion pale (transition) and
#: full (peak), in the palette's colours.
PHASES = ("neutral", "transition", "peak")


def phase_colours(emotion: str) -> dict[str, str]:
    """Colours of the IE phases of an ``emotion`` take, from the label palette."""
    c = label_colours([emotion, "neutral"])
    return {"neutral": c["neutral"], "transition": tint(c[emotion]), "peak": c[emotion]}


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


def timeline_strip(
    time_s: np.ndarray,
    auto: np.ndarray,
    manual: np.ndarray,
    labels: Sequence[str],
    path: str | Path,
    *,
    title: str = "",
    t_max: float | None = None,
    width_px: int = 520,
    dpi: int = 100,
) -> None:
    """One take's labels as two bands, automatic over manual, on a seconds axis that runs to
    ``t_max`` (the longest take: small multiples share their scale)."""
    time_s = np.asarray(time_s, dtype=float)
    auto, manual = np.asarray(auto, dtype=object), np.asarray(manual, dtype=object)
    rate = 1.0 / float(np.median(np.diff(time_s))) if len(time_s) > 1 else 1.0
    t0 = time_s[0] if len(time_s) else 0.0
    span = t_max or (time_s[-1] - t0 + 1.0 / rate if len(time_s) else 1.0)
    colours = label_colours(labels)
    fig = plt.figure(figsize=(width_px / dpi, 1.45), dpi=dpi)
    ax = fig.add_axes((0.16, 0.32, 0.82, 0.5))
    _bands(ax, auto, rate, 0.0, 0.52, 0.46, colours)
    _bands(ax, manual, rate, 0.0, 0.02, 0.46, colours)
    ax.set_xlim(0, span)
    ax.set_ylim(0, 1)
    ax.set_yticks([0.25, 0.75], ["manual", "auto"], fontsize=11)
    ax.tick_params(axis="x", labelsize=11)
    ax.set_xlabel("s", fontsize=11, labelpad=1)
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)
    ax.set_title(title, fontsize=12, loc="left")
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def segmentation_figure(
    time_s: np.ndarray,
    phase: np.ndarray,
    manual: np.ndarray,
    path: str | Path,
    *,
    title: str = "",
    seconds_per_line: float = 6.0,
    emotion: str | None = None,
) -> None:
    """IE segmentation as neutral / transition / peak bands with the manual labels (fig. 4),
    in the take's emotion colour (``emotion``; default the most frequent manual emotion)."""
    manual = np.asarray(manual, dtype=object)
    if emotion is None:
        found, n = np.unique([m for m in manual if m not in (None, "neutral")] or ["neutral"],
                             return_counts=True)
        emotion = str(found[int(np.argmax(n))])
    colours = phase_colours(emotion)
    timeline_figure(
        time_s,
        phase,
        manual,
        list(PHASES),
        path,
        title=title,
        seconds_per_line=seconds_per_line,
        colours=colours,
        manual_colours=label_colours([m for m in set(manual) - {None}]),
    )


def marker_residual_figure(
    markers: pd.DataFrame, path: str | Path, *, dpi: int = 100
) -> dict[tuple[str, str], list[tuple[str, int]]]:
    """Each actor's markers on the avatar's front view (x right, y up, mm), coloured by their
    residual: the median (left; a marker off in every frame: the marker map) and the 95th
    percentile (right; motion the rig cannot make, in part of a take), one colour scale per
    panel (an actor far off does not darken the others). ``markers``: columns actor,
    marker, x_mm, y_mm, median_mm, p95_mm (NaN for a marker never seen: hollow) and
    median_rank, p95_rank (the markers to number, <NA> for the others). Returns the numbers
    drawn, ``{(actor, statistic): [(marker, rank), ...]}``."""
    actors = list(dict.fromkeys(markers["actor"]))
    stats = (("median", "median"), ("p95", "95th percentile"))
    fig, axes = plt.subplots(len(actors), 2, figsize=(10.0, 3.9 * len(actors)), dpi=dpi,
                             squeeze=False, layout="constrained")
    drawn: dict[tuple[str, str], list[tuple[str, int]]] = {}
    for row, actor in enumerate(actors):
        d = markers[markers["actor"] == actor]
        x, y = d["x_mm"].to_numpy(float), d["y_mm"].to_numpy(float)
        pad = 0.12 * max(np.ptp(x), np.ptp(y), 1.0)
        for col, (key, what) in enumerate(stats):
            ax = axes[row, col]
            vals = d[f"{key}_mm"]
            seen = vals.notna().to_numpy()
            vmax = float(vals.max()) if seen.any() else 1.0
            norm = matplotlib.colors.Normalize(0.0, max(vmax, 1e-9))
            ax.scatter(x[seen], y[seen], c=vals[seen], cmap="viridis", norm=norm, s=40,
                       edgecolors="k", linewidths=0.4)
            ax.scatter(x[~seen], y[~seen], facecolors="none", edgecolors="grey", s=40)
            # The largest numbered by rank (1 the largest; the report's table names them):
            # short labels stay readable where neighbours crowd.
            ranked = d[d[f"{key}_rank"].notna()].sort_values(f"{key}_rank")
            drawn[(str(actor), key)] = []
            for _, r in ranked.iterrows():
                ax.annotate(str(int(r[f"{key}_rank"])), (r["x_mm"], r["y_mm"]), fontsize=11,
                            fontweight="bold", xytext=(5, 4), textcoords="offset points")
                drawn[(str(actor), key)].append((str(r["marker"]), int(r[f"{key}_rank"])))
            ax.set_xlim(x.min() - pad, x.max() + pad)
            ax.set_ylim(y.min() - pad, y.max() + pad)
            ax.set_aspect("equal")
            ax.set_title(f"{actor}: {what}", fontsize=12, loc="left")
            ax.tick_params(labelsize=11)
            ax.set_xlabel("x (mm)", fontsize=11)
            ax.set_ylabel("y (mm)", fontsize=11)
            bar = fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap="viridis"), ax=ax,
                               shrink=0.8)
            bar.set_label(f"{what} residual (mm)", fontsize=11)
            bar.ax.tick_params(labelsize=11)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return drawn
