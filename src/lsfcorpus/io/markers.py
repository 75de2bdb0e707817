"""Marker takes: C3D, TRC and CSV readers and writers, all returning :class:`Markers`.

Units inside the package are millimetres and seconds. Readers convert on entry
(C3D ``POINT:UNITS``, TRC ``Units``, the ``units`` argument for CSV); writers
write millimetres. Positions are frames first, ``(n_frames, n_markers, 3)``
float64, with NaN where a marker is occluded.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus.errors import InputError, parse_number
from lsfcorpus.io.atomic import atomic_path, atomic_write_text
from lsfcorpus.io.c3dfallback import c3d_layout, decode_points
from lsfcorpus.io.markertake import (
    C3D_UNITS_HINT,
    UNIT_TO_MM,
    Markers,
    finish_markers,
    unit_factor,
)

__all__ = [
    "UNIT_TO_MM",
    "MarkerHeader",
    "Markers",
    "read_c3d",
    "read_marker_csv",
    "read_marker_header",
    "read_markers",
    "read_trc",
    "unit_factor",
    "write_c3d",
    "write_marker_csv",
    "write_trc",
]


# --------------------------------------------------------------------------------------
# C3D
# --------------------------------------------------------------------------------------

def _c3d_param(params: dict, group: str, name: str):
    try:
        return params[group][name]["value"]
    except (KeyError, TypeError):
        return None


def _read_c3d_ezc3d(path: Path) -> Markers:
    import ezc3d

    c = ezc3d.c3d(str(path), extract_forceplat_data=False)
    params = c["parameters"]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)
    if pts.ndim != 3 or pts.shape[0] < 3:
        raise InputError(path, "POINT", f"unexpected point array of shape {pts.shape}",
                         "re-export the C3D with 3D point data")
    n_points = pts.shape[1]
    labels = list(_c3d_param(params, "POINT", "LABELS") or [])
    k = 2
    while len(labels) < n_points and _c3d_param(params, "POINT", f"LABELS{k}") is not None:
        labels.extend(_c3d_param(params, "POINT", f"LABELS{k}"))
        k += 1
    labels = [str(lab).strip() for lab in labels[:n_points]]
    labels += [f"POINT{i + 1}" for i in range(len(labels), n_points)]
    labels = [lab if lab else f"POINT{i + 1}" for i, lab in enumerate(labels)]
    rate_v = _c3d_param(params, "POINT", "RATE")
    rate = float(np.asarray(rate_v).ravel()[0]) if rate_v is not None and len(rate_v) else 0.0
    if not rate > 0:
        rate = float(c["header"]["points"]["frame_rate"])
    units_v = _c3d_param(params, "POINT", "UNITS")
    units = str(units_v[0]).strip() if units_v else "mm"
    factor = unit_factor(units or "mm", path, "POINT:UNITS")
    positions = pts[:3].transpose(2, 1, 0) * factor
    resid = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float64)
    if resid.shape == (1, n_points, pts.shape[2]):
        invalid = (resid[0] < 0).T  # (n_frames, n_points)
        positions[invalid] = np.nan
    return finish_markers(positions, labels, rate, path, rate_field="POINT:RATE",
                   units_hint=C3D_UNITS_HINT)


def read_c3d(path: str | Path) -> Markers:
    """Read a C3D take.

    The pure-numpy reader of :mod:`lsfcorpus.io.c3dfallback` decodes the header and the
    parameters, checks that every announced frame is in the file, and decodes the points
    (Intel, DEC and MIPS processors; float and integer data; residuals). It reads what
    ezc3d reads, to the bit (tests/io/test_io_c3dfallback.py checks both on every layout),
    about 12 times faster (8 ms against 100 ms for a 3,300-frame, 59-marker demo take),
    and it also reads the vendor files with minor format errors that strict readers
    refuse, and never hangs or crashes on a truncated or corrupt one (ezc3d 1.7 loops,
    crashes or exhausts memory on some). ezc3d still writes C3D (:func:`write_c3d`).

    Parameters
    ----------
    path : str or Path
        The ``.c3d`` file.

    Returns
    -------
    Markers
        Positions in mm (converted from ``POINT:UNITS``), NaN where a sample's
        residual flags it invalid, labels from ``POINT:LABELS`` (+ ``LABELS2`` …),
        rate from ``POINT:RATE``.

    Raises
    ------
    InputError
        If the file cannot be read, or it holds no usable points.
    """
    path = Path(path)
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, None, "no such file", "check the capture path") from None
    except OSError as exc:
        raise InputError(path, None, f"cannot read the file ({exc.strerror})",
                         "check the path and permissions") from None
    layout = c3d_layout(buf, path)
    # Frames vary fastest in memory, as in the array ezc3d gave (its (4, m, f) points
    # transposed): the stages' sums then run in the same order, so a corpus is the same to
    # the bit whichever reader read its captures.
    positions = np.asfortranarray(decode_points(buf, layout))
    return finish_markers(positions, layout.labels, layout.rate, path,
                          rate_field="POINT:RATE", units_hint=C3D_UNITS_HINT)



def write_c3d(path: str | Path, markers: Markers) -> None:
    """Write ``markers`` to a C3D file with ezc3d (float data, ``POINT:UNITS`` = ``"mm"``).

    Occluded samples (NaN) are written as invalid (residual −1) and read back as NaN.
    The file is written atomically.
    """
    import ezc3d

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(markers.rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(markers.labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, markers.n_markers, markers.n_frames), dtype=np.float64)
    pts[:3] = markers.positions.transpose(2, 1, 0)
    missing = np.isnan(pts[:3]).any(axis=0)
    pts[:, missing] = np.nan
    c["data"]["points"] = pts
    resid = np.zeros((1, markers.n_markers, markers.n_frames))
    resid[0, missing] = -1.0
    c["data"]["meta_points"]["residuals"] = resid
    with atomic_path(path, suffix=".c3d") as tmp:
        c.write(str(tmp))


# --------------------------------------------------------------------------------------
# TRC
# --------------------------------------------------------------------------------------

#: Longest TRC header line read (bytes): the name row of a few thousand markers fits.
_TRC_HEADER_LINE_MAX = 1 << 20
#: Longest data field, on average, that a TRC row may use (bytes): a row longer than
#: ``width * _TRC_FIELD_MAX`` is refused at once (rows joined by lost newlines), so memory
#: stays bounded by the file size however the rows are broken.
_TRC_FIELD_MAX = 48


def _split_header(line: str) -> list[str]:
    return [f.strip() for f in line.rstrip("\r\n").split("\t")]


def _trc_header(f, path: Path) -> list[str]:
    """The five header lines of an open TRC file (bytes mode), decoded; bounded."""
    lines = []
    for i in range(5):
        raw = f.readline(_TRC_HEADER_LINE_MAX + 1)
        if len(raw) > _TRC_HEADER_LINE_MAX:
            raise InputError(path, f"line {i + 1}",
                             f"header line longer than {_TRC_HEADER_LINE_MAX:,} bytes",
                             "export a TRC file (tab-separated, one header item a line)")
        if not raw:
            raise InputError(path, "header", f"only {i} lines; a TRC has 5 header lines",
                             "export a complete TRC file")
        lines.append(raw.decode("utf-8", errors="replace"))
    return lines


def _trc_meta(lines: list[str], path: Path) -> tuple[float, int, int | None, float, list[str]]:
    """``(rate, n_markers, NumFrames or None, unit factor to mm, labels)`` from the five
    header lines of a TRC file; every check :func:`read_trc` makes of its header."""
    keys = _split_header(lines[1])
    values = _split_header(lines[2])
    header = dict(zip(keys, values, strict=False))
    for key in ("DataRate", "NumMarkers", "Units"):
        if key not in header or not header[key]:
            raise InputError(path, key, "missing from the TRC header (line 2-3)",
                             "write the DataRate, NumFrames, NumMarkers and Units header")
    fix = "DataRate, NumFrames and NumMarkers must be plain numbers"
    rate = float(parse_number(header["DataRate"], path, "DataRate", fix=fix))
    n_markers = int(parse_number(header["NumMarkers"], path, "NumMarkers", integer=True,
                                 fix=fix))
    n_frames_hdr = (int(parse_number(header["NumFrames"], path, "NumFrames", integer=True,
                                     fix=fix)) if header.get("NumFrames") else None)
    if not rate > 0:
        raise InputError(path, "DataRate", f"must be > 0 Hz, got {header['DataRate']!r}",
                         "write the capture rate in Hz")
    factor = unit_factor(header["Units"], path, "Units")
    names = _split_header(lines[3])[2:]
    labels = [n for n in names if n]
    if len(labels) != n_markers:
        raise InputError(path, "NumMarkers",
                         f"header says {n_markers} markers but the name row has "
                         f"{len(labels)}",
                         "make NumMarkers match the marker name row (line 4)")
    return rate, n_markers, n_frames_hdr, factor, labels


def _trc_rows(f, path: Path, width: int, n_markers: int, first_line: int) -> bytes:
    """The data rows after the header, checked one at a time and joined (blank lines
    dropped). A row that is longer than any plausible row, or whose field count is not
    ``width`` (trailing empty fields aside), is an :class:`InputError` naming its line."""
    limit = width * _TRC_FIELD_MAX + 256
    rows: list[bytes] = []
    first_bad = None
    n_bad = 0
    line = first_line - 1
    while True:
        raw = f.readline(limit + 1)
        if not raw:
            break
        line += 1
        if len(raw) > limit and not raw.endswith(b"\n"):
            raise InputError(
                path, f"line {line}",
                f"row longer than {limit:,} bytes, where {width} fields are expected "
                "(rows joined by lost line breaks?)",
                "re-export the TRC file, one frame per line")
        body = raw.rstrip(b"\r\n")
        if not body.strip():
            continue
        total = body.count(b"\t") + 1
        if total != width and (total < width or body.rstrip(b"\t \r").count(b"\t") + 1 > width):
            n_bad += 1
            if first_bad is None:
                first_bad = (line, total)
            continue
        rows.append(body)
    if first_bad is not None:
        raise InputError(
            path, f"line {first_bad[0]}",
            f"ragged row: {first_bad[1]} fields where {width} are expected "
            f"(Frame#, Time, x y z for {n_markers} markers); {n_bad} such rows",
            "give every data row Frame#, Time and three (possibly empty) fields per marker",
        )
    if not rows:
        raise InputError(path, "data", "no data rows", "export the take with its frames")
    rows.append(b"")
    return b"\n".join(rows)


def read_trc(path: str | Path) -> Markers:
    """Read a TRC (OpenSim / Motion Analysis) marker file.

    Layout: ``PathFileType`` line, a line of header keys (``DataRate``,
    ``CameraRate``, ``NumFrames``, ``NumMarkers``, ``Units`` …) and their values,
    the marker-name row, the ``X1 Y1 Z1`` row, then tab-separated data rows
    ``Frame# Time x y z …``; empty fields are missing samples (NaN).

    The file is read line by line with a bound on each line's length, so a damaged
    file (rows joined by lost line breaks) is refused quickly with memory of the
    order of its size.

    Returns
    -------
    Markers
        Positions in mm (converted from ``Units``), rate from ``DataRate``.

    Raises
    ------
    InputError
        Missing header keys, unknown units, non-finite header numbers, ragged or
        overlong rows, non-numeric values, or a frame count that disagrees with
        ``NumFrames``.
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise InputError(path, None, f"cannot read the file ({exc.strerror})",
                         "check the path and permissions") from None
    with f:
        lines = _trc_header(f, path)
        rate, n_markers, n_frames_hdr, factor, labels = _trc_meta(lines, path)
        width = 2 + 3 * n_markers
        data = _trc_rows(f, path, width, n_markers, first_line=6)
    try:
        df = pd.read_csv(
            io.BytesIO(data),
            sep="\t",
            header=None,
            usecols=range(width),
            names=range(width),
            dtype=np.float64,
            skip_blank_lines=False,
            engine="c",
            encoding_errors="replace",
        )
    except (ValueError, pd.errors.ParserError) as exc:
        raise InputError(path, "data", f"non-numeric value in the data rows ({exc})",
                         "data fields must be numbers or empty") from None
    del data
    values_arr = df.to_numpy(dtype=np.float64)
    if n_frames_hdr is not None and n_frames_hdr != values_arr.shape[0]:
        raise InputError(path, "NumFrames",
                         f"header says {n_frames_hdr} frames but the file has "
                         f"{values_arr.shape[0]} data rows",
                         "re-export the file (it may be truncated) or fix NumFrames")
    positions = values_arr[:, 2:].reshape(-1, n_markers, 3) * factor
    return finish_markers(positions, labels, rate, path, rate_field="DataRate",
                   units_hint="the Units header")


def _fmt_matrix(values: np.ndarray, fmt: str) -> list[str]:
    """Format a 2-D float array as tab-joined rows, NaN as empty fields."""
    strs = np.char.mod(fmt, np.nan_to_num(values))
    strs = np.where(np.isnan(values), "", strs)
    return ["\t".join(row) for row in strs.tolist()]


def write_trc(path: str | Path, markers: Markers) -> None:
    """Write ``markers`` as a tab-separated TRC file in millimetres (atomically).

    Values are written with 6 decimals (1 nm); missing samples are empty fields.
    """
    path = Path(path)
    n, m = markers.n_frames, markers.n_markers
    rate = f"{markers.rate:.10g}"
    head = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate"
        "\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate}\t{rate}\t{n}\t{m}\tmm\t{rate}\t1\t{n}",
        "Frame#\tTime\t" + "\t".join(f"{lab}\t\t" for lab in markers.labels),
        "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, m + 1)),
        "",
    ]
    frame = np.arange(1, n + 1)
    time = np.char.mod("%.10g", markers.time_s)
    body = _fmt_matrix(markers.positions.reshape(n, 3 * m), "%.6f")
    rows = [f"{f}\t{t}\t{b}" for f, t, b in zip(frame.tolist(), time.tolist(), body, strict=True)]
    atomic_write_text(path, "\n".join(head + rows) + "\n")


# --------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------

def read_marker_csv(path: str | Path, units: str = "mm") -> Markers:
    """Read a marker CSV: ``time_s`` then ``<label>_x, <label>_y, <label>_z`` per marker.

    Parameters
    ----------
    path : str or Path
        The CSV file.
    units : str
        Length unit of the coordinates (``"mm"``, ``"cm"`` or ``"m"``).

    Returns
    -------
    Markers
        Positions in mm; rate from the median step of ``time_s``.

    Raises
    ------
    InputError
        Missing ``time_s`` or coordinate columns, non-numeric values, fewer than two
        frames, or a non-uniform time column.
    """
    path = Path(path)
    factor = unit_factor(units, path, "units")
    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise InputError(path, None, "no such file", "check the capture path") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as exc:
        raise InputError(path, None, f"not a readable CSV ({exc})",
                         "write a comma-separated file with a header row") from None
    cols = [str(c).strip() for c in df.columns]
    df.columns = cols
    if "time_s" not in cols:
        raise InputError(path, "time_s", f"no time_s column (columns: {cols[:8]}...)",
                         "put the frame times in seconds in a column named time_s")
    labels: list[str] = []
    for c in cols:
        if c == "time_s":
            continue
        if len(c) < 3 or c[-2:] not in ("_x", "_y", "_z"):
            raise InputError(path, c, "column is neither time_s nor <label>_x/_y/_z",
                             "name coordinate columns <label>_x, <label>_y, <label>_z")
        if c[:-2] not in labels:
            labels.append(c[:-2])
    missing = [f"{lab}{ax}" for lab in labels for ax in ("_x", "_y", "_z")
               if f"{lab}{ax}" not in cols]
    if missing:
        raise InputError(path, "columns", f"missing coordinate columns {missing}",
                         "give every marker its _x, _y and _z columns")
    if not labels:
        raise InputError(path, "columns", "no marker columns",
                         "add <label>_x, <label>_y, <label>_z columns")
    order = [f"{lab}{ax}" for lab in labels for ax in ("_x", "_y", "_z")]
    try:
        coords = df[order].apply(pd.to_numeric, errors="raise").to_numpy(dtype=np.float64)
        time = pd.to_numeric(df["time_s"], errors="raise").to_numpy(dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise InputError(path, "data", f"non-numeric value ({exc})",
                         "coordinates and time_s must be numbers (empty = missing)") from None
    rate = _rate_from_time(time, path)
    positions = coords.reshape(len(df), len(labels), 3) * factor
    return finish_markers(positions, labels, rate, path, rate_field="time_s",
                   units_hint=f"the coordinate units (read as {units!r}: csv_units)")


def _rate_from_time(time: np.ndarray, path: Path) -> float:
    """Frame rate (Hz) from a uniform time column (s), shape (n_frames,)."""
    if time.size < 2:
        raise InputError(path, "time_s", f"{time.size} frame(s): cannot infer a frame rate",
                         "give at least two frames")
    if not np.isfinite(time).all():
        raise InputError(path, "time_s", "empty or non-finite times",
                         "give every frame its time in seconds")
    step = np.diff(time)
    dt = float(np.median(step))
    if not dt > 0:
        raise InputError(path, "time_s", "times do not increase",
                         "sort the rows by time; times must increase")
    worst = int(np.argmax(np.abs(step - dt)))
    if abs(step[worst] - dt) > 1e-3 * dt + 1e-9:
        raise InputError(
            path,
            "time_s",
            f"non-uniform time step: row {worst + 2} to {worst + 3} steps {step[worst]:.6g} s "
            f"where the median step is {dt:.6g} s",
            "resample to a constant frame rate or fill missing frames with empty values",
        )
    # The mean step over the whole span is the most precise estimate; times written
    # as decimals carry ~1e-12 relative error, so round to 10 significant digits.
    rate = (time.size - 1) / float(time[-1] - time[0])
    return float(f"{rate:.10g}")


def write_marker_csv(path: str | Path, markers: Markers) -> None:
    """Write ``markers`` as CSV (``time_s`` then ``<label>_x,_y,_z`` in mm), atomically.

    Missing samples are empty fields; floats are written at full precision.
    """
    n, m = markers.n_frames, markers.n_markers
    cols = {"time_s": markers.time_s}
    flat = markers.positions.reshape(n, 3 * m)
    names = [f"{lab}{ax}" for lab in markers.labels for ax in ("_x", "_y", "_z")]
    df = pd.DataFrame(flat, columns=names)
    df.insert(0, "time_s", cols["time_s"])
    atomic_write_text(path, df.to_csv(index=False, float_format="%.17g"))


# --------------------------------------------------------------------------------------
# Dispatch
# --------------------------------------------------------------------------------------

def read_markers(path: str | Path, *, csv_units: str = "mm") -> Markers:
    """Read a marker take, choosing the reader from the suffix.

    Parameters
    ----------
    path : str or Path
        ``.c3d``, ``.trc`` or ``.csv`` (case-insensitive).
    csv_units : str
        Length unit of CSV coordinates (C3D and TRC carry their own).

    Raises
    ------
    InputError
        Unknown suffix, or whatever the reader raises.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".c3d":
        return read_c3d(path)
    if suffix == ".trc":
        return read_trc(path)
    if suffix == ".csv":
        return read_marker_csv(path, units=csv_units)
    raise InputError(path, None, f"unknown marker file type {path.suffix!r}",
                     "give a .c3d, .trc or .csv file")


# --------------------------------------------------------------------------------------
# Headers only (the study check: labels, rate and length of every take, without the data)
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MarkerHeader:
    """What a marker file says about itself, read without decoding its samples.

    Attributes
    ----------
    labels : tuple of str
        Marker labels, in column order.
    rate : float
        Frame rate, Hz.
    n_frames : int
        Number of frames.
    path : str
    """

    labels: tuple[str, ...]
    rate: float
    n_frames: int
    path: str

    @property
    def duration_s(self) -> float:
        """Length of the take in seconds (``n_frames / rate``)."""
        return self.n_frames / self.rate


def read_marker_header(path: str | Path) -> MarkerHeader:
    """Labels, frame rate and frame count of a marker take, without decoding its samples.

    C3D: header and parameter blocks only (:func:`lsfcorpus.io.c3dfallback.c3d_layout`,
    which also refuses a file shorter than the frames it announces); TRC: the five header
    lines and a count of the data rows; CSV: the header row and the ``time_s`` column. Much
    cheaper than :func:`read_markers`.

    Raises
    ------
    InputError
        Unknown suffix, or a header the full reader would refuse.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".c3d":
            from lsfcorpus.io.c3dfallback import c3d_layout

            with open(path, "rb") as fh:
                head = fh.read(512)
                # The parameter section starts at block head[0] and spans at most 255 blocks.
                head += fh.read(max(head[0] if head else 0, 1) * 512 + 255 * 512 - len(head))
            layout = c3d_layout(head, path, size=path.stat().st_size)
            labels, rate, n_frames = layout.labels, layout.rate, layout.n_frames
        elif suffix == ".trc":
            labels, rate, n_frames = _trc_header_summary(path)
        elif suffix == ".csv":
            labels, rate, n_frames = _csv_header(path)
        else:
            raise InputError(path, None, f"unknown marker file type {path.suffix!r}",
                             "give a .c3d, .trc or .csv file")
    except FileNotFoundError:
        raise InputError(path, None, "no such file", "check the capture path") from None
    except OSError as exc:
        raise InputError(path, None, f"cannot read the file ({exc.strerror})",
                         "check the path and permissions") from None
    return MarkerHeader(tuple(str(lab) for lab in labels), float(rate), int(n_frames), str(path))


def _trc_header_summary(path: Path) -> tuple[list[str], float, int]:
    """(labels, rate, n_frames) from a TRC's header lines, checked as :func:`read_trc` checks
    them; the frame count is ``NumFrames``, or the data rows counted when it is absent."""
    with open(path, "rb") as fh:
        rate, _, n_frames, _, labels = _trc_meta(_trc_header(fh, path), path)
        if n_frames is None:
            n_frames = sum(1 for line in fh if line.strip())
    if not n_frames:
        raise InputError(path, "data", "no data rows", "export the take with its frames")
    return labels, rate, n_frames


def _csv_header(path: Path) -> tuple[list[str], float, int]:
    """(labels, rate, n_frames) from a marker CSV's header row and ``time_s`` column."""
    cols = [str(c).strip() for c in pd.read_csv(path, nrows=0).columns]
    if "time_s" not in cols:
        raise InputError(path, "time_s", f"no time_s column (columns: {cols[:8]}...)",
                         "put the frame times in seconds in a column named time_s")
    labels = list(dict.fromkeys(c[:-2] for c in cols if c != "time_s" and len(c) > 2))
    time = pd.read_csv(path, usecols=lambda c: str(c).strip() == "time_s").iloc[:, 0]
    time = pd.to_numeric(time, errors="coerce").to_numpy(np.float64)
    return labels, _rate_from_time(time, path), len(time)
