"""The one colour per label of every report figure (timelines, IE segmentations, confusion
matrices, per-class F1), defined once. No pyplot: safe to import from any figure module."""

from __future__ import annotations

from collections.abc import Sequence

from matplotlib import colormaps
from matplotlib.colors import to_hex, to_rgb

#: Colours close to the paper's fig. 3 (anger blue, joy pink, surprise white → lavender here,
#: fear cyan, sadness yellow, disgust green); neutral grey.
LABEL_COLOURS = {
    "anger": "#1f4fd1",
    "joy": "#ff69b4",
    "surprise": "#b7b7e6",
    "fear": "#00bcd4",
    "sadness": "#f2d600",
    "disgust": "#2e9d3a",
    "neutral": "#8c8c8c",
}
#: Labels outside the paper's seven (tab10 without its grey, blue and pink, in order).
_EXTRA = [to_hex(c) for i, c in enumerate(colormaps["tab10"].colors) if i not in (0, 6, 7)]


def label_colours(labels: Sequence[str]) -> dict[str, str]:
    """A colour per label: :data:`LABEL_COLOURS` for the paper's, then a fixed list for any
    other (by sorted name, so the same label gets the same colour in every figure)."""
    others = sorted({str(lab) for lab in labels} - set(LABEL_COLOURS))
    extra = {lab: _EXTRA[i % len(_EXTRA)] for i, lab in enumerate(others)}
    return {str(lab): LABEL_COLOURS.get(str(lab)) or extra[str(lab)] for lab in labels}


def tint(colour: str, amount: float = 0.55) -> str:
    """``colour`` mixed with white (``amount`` 0: unchanged, 1: white)."""
    r, g, b = to_rgb(colour)
    return to_hex((r + (1 - r) * amount, g + (1 - g) * amount, b + (1 - b) * amount))


def text_colour(colour: str) -> str:
    """Black or white, whichever reads better on ``colour``."""
    r, g, b = to_rgb(colour)
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.55 else "white"
