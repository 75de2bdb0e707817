"""The marker take every reader returns (:class:`Markers`), its units and the checks
every reader ends with (:func:`finish_markers`).

A small module of its own so that :mod:`lsfcorpus.io.markers` and the tolerant C3D reader
:mod:`lsfcorpus.io.c3dfallback` both import it, and the imports go one way:
markers → c3dfallback → markertake.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lsfcorpus.errors import InputError

__all__ = [
    "C3D_UNITS_HINT",
    "MAX_ABS_MM",
    "MAX_RATE_HZ",
    "MIN_RATE_HZ",
    "UNIT_TO_MM",
    "Markers",
    "check_rate",
    "finish_markers",
    "unit_factor",
]

#: Length units accepted on entry and their factor to millimetres.
UNIT_TO_MM: dict[str, float] = {
    "mm": 1.0,
    "millimeter": 1.0,
    "millimeters": 1.0,
    "millimetre": 1.0,
    "millimetres": 1.0,
    "cm": 10.0,
    "centimeter": 10.0,
    "centimeters": 10.0,
    "centimetre": 10.0,
    "centimetres": 10.0,
    "m": 1000.0,
    "meter": 1000.0,
    "meters": 1000.0,
    "metre": 1000.0,
    "metres": 1000.0,
}


def unit_factor(units: str, path: str | Path | None, field: str) -> float:
    """Return the factor that converts ``units`` to millimetres.

    Parameters
    ----------
    units : str
        A length unit such as ``"mm"``, ``"cm"`` or ``"m"`` (case and surrounding
        blanks ignored).
    path, field : str or Path or None, str
        Where the unit came from, for the error message.

    Returns
    -------
    float
        Millimetres per unit.

    Raises
    ------
    InputError
        If the unit is not a known length unit.

    Examples
    --------
    >>> unit_factor(" CM ", None, "units")
    10.0
    """
    key = str(units).strip().lower()
    if key not in UNIT_TO_MM:
        raise InputError(
            path,
            field,
            f"unknown length unit {units!r}",
            "use one of 'mm', 'cm' or 'm'",
        )
    return UNIT_TO_MM[key]


@dataclass(frozen=True, eq=False)
class Markers:
    """A marker take.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        Marker positions in millimetres, NaN where a marker is occluded.
        Stored as a read-only float64 view.
    labels : tuple of str, length n_markers
        Unique marker labels, in column order.
    rate : float
        Frame rate in Hz.
    path : str or None
        The file the take was read from, if any.

    Examples
    --------
    >>> import numpy as np
    >>> m = Markers(np.zeros((4, 2, 3)), ("a", "b"), rate=100.0)
    >>> m.n_frames, m.n_markers, float(m.time_s[-1])
    (4, 2, 0.03)
    >>> m.select(["b"]).labels
    ('b',)
    """

    positions: np.ndarray
    labels: tuple[str, ...]
    rate: float
    path: str | None = None

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        labels = tuple(str(lab) for lab in self.labels)
        path = None if self.path is None else str(self.path)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise InputError(
                path,
                "positions",
                f"markers must be (n_frames, n_markers, 3), got {pos.shape}",
                "pass an array with one row per frame and x, y, z per marker",
            )
        if len(labels) != pos.shape[1]:
            raise InputError(
                path,
                "labels",
                f"{len(labels)} labels for {pos.shape[1]} markers",
                "give exactly one label per marker",
            )
        seen: set[str] = set()
        dupes = sorted({lab for lab in labels if lab in seen or seen.add(lab)})
        if dupes:
            raise InputError(
                path,
                "labels",
                f"duplicate marker labels {dupes}",
                "give every marker a unique label (rename them in the capture software)",
            )
        rate = float(self.rate)
        if not math.isfinite(rate) or rate <= 0:
            raise InputError(path, "rate", f"frame rate must be > 0 Hz, got {self.rate!r}",
                             "set the capture's frame rate in Hz")
        view = pos.view()
        view.flags.writeable = False
        object.__setattr__(self, "positions", view)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "rate", rate)
        object.__setattr__(self, "path", path)

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.positions.shape[0])

    @property
    def n_markers(self) -> int:
        """Number of markers."""
        return int(self.positions.shape[1])

    @property
    def time_s(self) -> np.ndarray:
        """Frame times in seconds, ``arange(n_frames) / rate``, shape (n_frames,)."""
        return np.arange(self.n_frames) / self.rate

    def select(self, labels: Iterable[str]) -> Markers:
        """Return the markers named in ``labels``, in that order.

        Raises
        ------
        InputError
            Listing every requested label the take does not have.
        """
        wanted = [str(lab) for lab in labels]
        index = {lab: i for i, lab in enumerate(self.labels)}
        missing = [lab for lab in wanted if lab not in index]
        if missing:
            raise InputError(
                self.path,
                "labels",
                f"markers {missing} are not in the take (it has {list(self.labels)})",
                "fix the marker names in the marker map or the capture",
            )
        idx = np.array([index[lab] for lab in wanted], dtype=np.int64)
        return Markers(self.positions[:, idx, :], tuple(wanted), self.rate, self.path)


#: Highest frame rate a reader accepts (Hz): facial capture runs at 60-360 Hz, the fastest
#: optical systems at a few kHz; a larger rate is a corrupt or misread header.
MAX_RATE_HZ = 10_000.0
#: Lowest frame rate a reader accepts (Hz): below it a "take" is a few stills.
MIN_RATE_HZ = 1.0
#: Largest coordinate a reader accepts, after units (mm): a capture volume is a few metres.
MAX_ABS_MM = 10_000.0
#: Where a C3D's length unit comes from, for the messages.
C3D_UNITS_HINT = "POINT:UNITS and POINT:SCALE"


def check_rate(rate: float, path: str | Path | None, field: str, fix: str) -> None:
    """InputError (with ``fix``) when ``rate`` (Hz) is outside ``MIN_RATE_HZ..MAX_RATE_HZ``."""
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise InputError(path, field,
                         f"frame rate {rate:.6g} Hz is outside {MIN_RATE_HZ:g}-"
                         f"{MAX_RATE_HZ:,.0f} Hz", fix)


def finish_markers(positions: np.ndarray, labels: Sequence[str], rate: float, path: Path,
            field: str = "data", rate_field: str = "rate",
            units_hint: str = "the file's units") -> Markers:
    """Common checks of every reader: non-empty, some finite data, a plausible rate and
    coordinates within ±10 m; Inf becomes NaN."""
    rate = float(rate)
    if math.isfinite(rate):
        check_rate(rate, path, rate_field,
                   "set the capture's frame rate in Hz (the header may be corrupt)")
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[0] == 0:
        raise InputError(path, field, "the file holds no frames", "export the take with its frames")
    if positions.shape[1] == 0:
        raise InputError(path, field, "the file holds no markers",
                         "export the take with its marker trajectories")
    finite = np.isfinite(positions)
    if not finite.all():
        positions = np.where(finite, positions, np.nan)
    # A sample is usable only with all three coordinates.
    whole = finite.all(axis=2)
    positions[~whole] = np.nan
    if not whole.any():
        raise InputError(path, field, "every marker sample is missing (NaN or Inf)",
                         "check that the export contains the labelled trajectories")
    with np.errstate(invalid="ignore"):
        far = np.abs(positions) > MAX_ABS_MM
    if far.any():
        i, j, _ = (int(v) for v in np.argwhere(far)[0])
        label = labels[j] if j < len(labels) else f"#{j + 1}"
        raise InputError(
            path, field,
            f"marker {label!r} at frame {i + 1} is at {np.abs(positions[i, j]).max():.3g} mm, "
            f"beyond ±{MAX_ABS_MM / 1000:.0f} m ({int(far.any(axis=2).sum()):,} such samples)",
            f"check {units_hint}, or re-export the take (the file may be corrupt)")
    return Markers(positions, tuple(labels), rate, str(path))

