"""Live Link Face CSV: a take's coefficients as the iPhone app writes its recordings.

:func:`write_arkit_csv` writes the app's 63 columns, ``Timecode, BlendShapeCount``, the 52
ARKit shapes (:data:`ARKIT_SHAPES`) and head and eye yaw/pitch/roll
(:data:`LIVE_LINK_ROTATIONS`), one row per frame at :data:`LIVE_LINK_FPS` (60) fps, so
Unreal's Live Link Face importer and readers that go by column position take it as a
recording. Its steps, each a function here:

- **shape columns**: which rig shapes drive which ARKit column (:func:`live_link_name`,
  :func:`arkit_columns`; :func:`missing_arkit` and :func:`unmapped_shapes` say what is
  written as 0 and what is left out), and their values per capture frame
  (:func:`shape_values`);
- **rotations**: the head's from the stabilisation's rigid transform
  (:func:`head_angles`, :func:`stabilised_head_angles`), the eyes' from the eyeLook shapes
  (:func:`eye_rotations`);
- **60 fps**: the frame numbers covering the take (:func:`live_link_frames`), linear
  resampling of every column onto them and the ``HH:MM:SS:FF.mmm`` timecodes;
- **the file**: the table as text, written atomically. Invalid frames (any non-finite
  weight) hold the last valid frame, as in the glTF export
  (:func:`lsfcorpus.corpus.weights.hold_last_valid`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lsfcorpus.arrays import nanmedian
from lsfcorpus.corpus.weights import check_weights, hold_last_valid
from lsfcorpus.io.atomic import atomic_write_text

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "ARKIT_SHAPES",
    "EYE_RAD_PER_UNIT",
    "LIVE_LINK_COUNT",
    "LIVE_LINK_FPS",
    "LIVE_LINK_ROTATIONS",
    "arkit_columns",
    "eye_rotations",
    "head_angles",
    "head_to_rig_rotation",
    "live_link_frames",
    "live_link_name",
    "marker_head_angles",
    "missing_arkit",
    "shape_values",
    "stabilised_head_angles",
    "unmapped_shapes",
    "write_arkit_csv",
]

#: The 52 ARKit blendshapes, in the column order of Live Link Face CSV files.
ARKIT_SHAPES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
    "jawRight", "jawLeft", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthRight",
    "mouthLeft", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
    "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)  # fmt: skip
_ARKIT_SET = frozenset(ARKIT_SHAPES)
#: Live Link Face's frame rate: Unreal's importer reads the timecode's frames at 60 fps.
LIVE_LINK_FPS = 60
#: The nine rotation columns that follow the 52 shapes, radians.
LIVE_LINK_ROTATIONS: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip
#: The app's ``BlendShapeCount``: the 52 shapes and the 9 rotations.
LIVE_LINK_COUNT = len(ARKIT_SHAPES) + len(LIVE_LINK_ROTATIONS)
#: Eye rotation per unit of an ``eyeLook*`` coefficient, radians (30°; ARKit defines none).
EYE_RAD_PER_UNIT = float(np.radians(30.0))
#: ARKit's bilateral shapes, which an ICT-style rig splits into ``_L``/``_R``.
_BILATERAL = ("browInnerUp", "cheekPuff")


# --------------------------------------------------------------------------------------
# Shape columns
# --------------------------------------------------------------------------------------

def live_link_name(name: str) -> str | None:
    """The Live Link Face column of an ARKit shape name, or None when it is not one.

    ICT-style side suffixes are understood (``browDown_L`` -> ``BrowDownLeft``); names
    already in ARKit (``eyeBlinkLeft``) or Live Link (``EyeBlinkLeft``) spelling map to
    themselves in Live Link spelling.

    Examples
    --------
    >>> live_link_name("browDown_L"), live_link_name("jawOpen"), live_link_name("foo")
    ('BrowDownLeft', 'JawOpen', None)
    """
    s = str(name)
    if s.endswith("_L"):
        s = s[:-2] + "Left"
    elif s.endswith("_R"):
        s = s[:-2] + "Right"
    if not s:
        return None
    key = s[0].lower() + s[1:]
    return key[0].upper() + key[1:] if key in _ARKIT_SET else None


def _pascal(name: str) -> str:
    """``jawOpen`` -> ``JawOpen``: ARKit's spelling to Live Link Face's."""
    return name[0].upper() + name[1:]


def arkit_columns(shape_names: Sequence[str]) -> list[tuple[str, list[int]]]:
    """The 52 Live Link Face shape columns and the rig shapes each takes the **max** of.

    Every ARKit shape is a column, in the app's order. Each is one rig shape mapped by
    :func:`live_link_name`, or, for ARKit's two bilateral shapes ``browInnerUp`` and
    ``cheekPuff``, an ICT ``_L``/``_R`` pair (the max of the two sides: ARKit's one weight
    fires when either inner brow rises or either cheek puffs, so a one-sided movement keeps
    its strength), or nothing (an empty list: the column is written as 0). Rig shapes with
    no ARKit counterpart are left out (:func:`unmapped_shapes`).

    Raises
    ------
    ValueError
        If two shapes map to the same column.

    Examples
    --------
    >>> cols = dict(arkit_columns(["mouthSmile_L", "jawOpen", "browInnerUp_L",
    ...                            "browInnerUp_R", "x"]))
    >>> len(cols), cols["JawOpen"], cols["MouthSmileLeft"], cols["BrowInnerUp"], cols["TongueOut"]
    (52, [1], [0], [2, 3], [])
    """
    names = [str(s) for s in shape_names]
    by_col: dict[str, list[int]] = {}
    for i, s in enumerate(names):
        col = live_link_name(s)
        if col is not None:
            if col in by_col:
                raise ValueError(f"shapes {names[by_col[col][0]]!r} and {s!r} both map to the "
                                 f"ARKit column {col!r}")
            by_col[col] = [i]
    for base in _BILATERAL:
        pair = [names.index(f"{base}_{side}") for side in ("L", "R") if f"{base}_{side}" in names]
        if _pascal(base) not in by_col and pair:
            by_col[_pascal(base)] = pair
    return [(_pascal(a), by_col.get(_pascal(a), [])) for a in ARKIT_SHAPES]


def unmapped_shapes(shape_names: Sequence[str]) -> list[str]:
    """The rig shapes that no Live Link Face column takes (left out of the CSV)."""
    used = {i for _, idx in arkit_columns(shape_names) for i in idx}
    return [str(s) for i, s in enumerate(shape_names) if i not in used]


def missing_arkit(shape_names: Sequence[str]) -> list[str]:
    """The Live Link Face shape columns a rig cannot drive (written as 0)."""
    return [c for c, idx in arkit_columns(shape_names) if not idx]


def shape_values(weights: np.ndarray, columns: Sequence[tuple[str, list[int]]]) -> np.ndarray:
    """The value of every Live Link Face shape column per frame: the max of its rig shapes.

    Parameters
    ----------
    weights : (f, b) float
        Rig shape weights per frame (finite: invalid frames already held).
    columns : sequence of (column, rig shape indices)
        :func:`arkit_columns`; a column without rig shapes is 0.

    Returns
    -------
    (f, len(columns)) float64
        Not clipped: the solve may leave [0, 1] a little.
    """
    w = np.asarray(weights, dtype=np.float64)
    shapes = np.zeros((w.shape[0], len(columns)))
    for j, (_, idx) in enumerate(columns):
        if idx:
            shapes[:, j] = w[:, idx].max(axis=1)
    return shapes


# --------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------

def eye_rotations(shapes: np.ndarray) -> np.ndarray:
    """The six eye rotation columns from the 52 shape columns (Live Link Face order).

    Each eye's yaw is ``(look towards the face's left − look towards its right)`` and its
    pitch ``(look down − look up)`` times :data:`EYE_RAD_PER_UNIT`: for the left eye
    ``EyeLookOutLeft − EyeLookInLeft``, for the right eye ``EyeLookInRight −
    EyeLookOutRight``; roll is 0 (ARKit has no eye roll). The signs are those of
    :func:`head_angles`. A rig without the eyeLook shapes gives 0.

    Parameters
    ----------
    shapes : (f, 52) float
        Shape columns in :data:`ARKIT_SHAPES` order, in [0, 1].

    Returns
    -------
    (f, 6) float64
        ``LeftEyeYaw, LeftEyePitch, LeftEyeRoll, RightEyeYaw, RightEyePitch, RightEyeRoll``.
    """
    s = np.asarray(shapes, dtype=np.float64)
    col = {a: s[:, i] for i, a in enumerate(ARKIT_SHAPES)}
    zero = np.zeros(s.shape[0])
    out = [col["eyeLookOutLeft"] - col["eyeLookInLeft"],
           col["eyeLookDownLeft"] - col["eyeLookUpLeft"], zero,
           col["eyeLookInRight"] - col["eyeLookOutRight"],
           col["eyeLookDownRight"] - col["eyeLookUpRight"], zero]
    return np.column_stack(out) * EYE_RAD_PER_UNIT


def head_to_rig_rotation(head_mm: np.ndarray, rig_mm: np.ndarray) -> np.ndarray:
    """The rotation from the head-fixed (stabilised) frame to the rig's axes.

    A rigid least-squares fit (:func:`~lsfcorpus.synthesis.stabilise.kabsch`, rotation only:
    a uniform scale between actor and avatar does not change it) of marker positions in the
    head frame onto their rig vertices, so that ``rig ≈ R @ head + t``.

    Parameters
    ----------
    head_mm : (m, 3) float
        Markers in the head-fixed frame (e.g. their median over a take), NaN allowed.
    rig_mm : (m, 3) float
        The same markers' rig vertices.

    Returns
    -------
    (3, 3) float64
        A proper rotation.

    Raises
    ------
    ValueError
        Fewer than 3 usable, non-collinear markers.
    """
    from lsfcorpus.synthesis.stabilise import kabsch

    R, _ = kabsch(np.asarray(head_mm, dtype=np.float64)[None], np.asarray(rig_mm, float))
    if not np.isfinite(R).all():
        raise ValueError("need 3 or more non-collinear markers to align the head with the rig")
    return R[0]


def head_angles(quat_xyzw: np.ndarray, head_to_rig: np.ndarray) -> np.ndarray:
    """Live Link Face head yaw, pitch and roll (radians) from the stabilising rotations.

    ``quat_xyzw`` holds per frame the stabilisation's rotation ``R_i`` (raw lab coordinates
    to the head-fixed frame: stabilised = ``R_i @ raw + t_i``), so the head's orientation in
    the lab is ``H_i = R_iᵀ``. The app's zero is the head facing the phone; a marker capture
    has no camera, so the zero here is the take's **mean head orientation** ``H̄`` (chordal
    L2 mean). The rotation of frame ``i`` from it, ``H̄ᵀ H_i``, is expressed in the rig's
    axes (ARKit's face frame: ``+X`` the face's left, ``+Y`` up, ``+Z`` out of the face) and
    split as ``Ry(yaw) · Rx(pitch) · Rz(roll)`` (intrinsic Y-X-Z, right-handed):

    - ``HeadYaw > 0``: the head turns towards its left (about ``+Y``);
    - ``HeadPitch > 0``: the head nods down, chin towards the chest (about ``+X``);
    - ``HeadRoll > 0``: the head tilts towards its right shoulder (about ``+Z``).

    Parameters
    ----------
    quat_xyzw : (f, 4) float
        Rotations as unit quaternions, scalar last; a row with NaN is a failed fit.
    head_to_rig : (3, 3) float
        :func:`head_to_rig_rotation`.

    Returns
    -------
    (f, 3) float64
        ``HeadYaw, HeadPitch, HeadRoll``; NaN rows where the fit failed.
    """
    from scipy.spatial.transform import Rotation

    q = np.asarray(quat_xyzw, dtype=np.float64)
    out = np.full((q.shape[0], 3), np.nan)
    ok = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 0)
    if not ok.any():
        return out
    head = Rotation.from_quat(q[ok]).inv()
    rel = head.mean().inv() * head
    C = Rotation.from_matrix(np.asarray(head_to_rig, dtype=np.float64))
    out[ok] = (C * rel * C.inv()).as_euler("YXZ")
    return out


def stabilised_head_angles(
    stabilised: pd.DataFrame, labels: Sequence[str], vertices: Sequence[int],
    rig_neutral_mm: np.ndarray,
) -> np.ndarray:
    """``HeadYaw, HeadPitch, HeadRoll`` per frame of a stabilised take (``lsfcorpus
    stabilise`` table: markers in the head frame and the rigid transform's quaternion).

    The head frame is turned into the rig's axes with :func:`head_to_rig_rotation` of the
    markers' median stabilised positions onto their rig vertices, then :func:`head_angles`.

    Parameters
    ----------
    stabilised : DataFrame
        The stabilised table (``<label>_x/_y/_z`` and ``head_qx … head_qw`` columns).
    labels, vertices : sequences of the same length
        Mapped markers and their rig vertices (marker map).
    rig_neutral_mm : (n, 3) float
        The rig's neutral vertices.

    Raises
    ------
    ValueError
        A table without the rigid transform (written before it was recorded).
    """
    from lsfcorpus.io.tables import frame_to_markers
    from lsfcorpus.synthesis.stabilise import TRANSFORM_COLUMNS

    quat = list(TRANSFORM_COLUMNS[:4])
    if not set(quat) <= set(stabilised.columns):
        raise ValueError("the stabilised table has no rigid transform columns (head_qx ...)")
    pos = frame_to_markers(stabilised, list(labels))
    return marker_head_angles(pos, stabilised[quat].to_numpy(np.float64), vertices,
                              rig_neutral_mm)


def marker_head_angles(
    stabilised_mm: np.ndarray, quaternions: np.ndarray, vertices: Sequence[int],
    rig_neutral_mm: np.ndarray,
) -> np.ndarray:
    """``HeadYaw, HeadPitch, HeadRoll`` per frame from arrays: the stabilised markers
    ``(n_frames, n_markers, 3)`` (mm, head frame), the head rotation per frame as quaternions
    ``(n_frames, 4)`` (x, y, z, w) and the markers' rig vertices; the head frame is turned into
    the rig's axes by :func:`head_to_rig_rotation` of the markers' median positions."""
    median = nanmedian(stabilised_mm, axis=0)  # a marker never seen: NaN, weight 0 in the fit
    C = head_to_rig_rotation(median, np.asarray(rig_neutral_mm, float)[np.asarray(vertices)])
    return head_angles(np.asarray(quaternions, np.float64), C)


# --------------------------------------------------------------------------------------
# 60 fps
# --------------------------------------------------------------------------------------

def live_link_frames(time_s: np.ndarray, fps: int = LIVE_LINK_FPS) -> np.ndarray:
    """The whole frame numbers at ``fps`` from the take's first to its last time.

    Frame ``k`` is at ``k / fps`` s; the first is the first at or after ``time_s[0]``, the
    last the last at or before ``time_s[-1]`` (both to within 1e-6 of a frame), so the
    duration is the take's to within one frame.

    Examples
    --------
    >>> live_link_frames(np.array([0.0, 0.05])).tolist()
    [0, 1, 2, 3]
    """
    t = np.asarray(time_s, dtype=np.float64)
    return np.arange(int(np.ceil(t[0] * fps - 1e-6)), int(np.floor(t[-1] * fps + 1e-6)) + 1)


def _resample(time_s: np.ndarray, values: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """Linear interpolation of every column of ``values`` (f, c) at ``t_out``, vectorised."""
    t = np.asarray(time_s, dtype=np.float64)
    if t.size == 1:
        return np.repeat(values[:1], t_out.size, axis=0)
    j = np.clip(np.searchsorted(t, t_out, side="right") - 1, 0, t.size - 2)
    a = np.clip((t_out - t[j]) / (t[j + 1] - t[j]), 0.0, 1.0)[:, None]
    return values[j] * (1.0 - a) + values[j + 1] * a


def _timecodes(frames: np.ndarray, fps: int) -> np.ndarray:
    """``HH:MM:SS:FF.mmm`` of whole frame numbers at ``fps`` (``mmm`` the sub-frame, 000)."""
    k = np.asarray(frames, dtype=np.int64)
    sec = k // fps
    parts = [np.char.zfill((sec // 3600).astype(str), 2), ":",
             np.char.zfill((sec // 60 % 60).astype(str), 2), ":",
             np.char.zfill((sec % 60).astype(str), 2), ":",
             np.char.zfill((k % fps).astype(str), 2), ".000"]
    out = parts[0]
    for p in parts[1:]:
        out = np.char.add(out, p)
    return out


# --------------------------------------------------------------------------------------
# The CSV
# --------------------------------------------------------------------------------------

def write_arkit_csv(
    path: str | Path,
    time_s: np.ndarray,
    weights: np.ndarray,
    shape_names: Sequence[str],
    rate: float,
    *,
    head: np.ndarray | None = None,
    decimals: int = 6,
) -> dict:
    """Write a take as the Live Link Face app writes its CSV.

    Layout, as the app: ``Timecode, BlendShapeCount``, the 52 ARKit shapes
    (:data:`ARKIT_SHAPES` in PascalCase), then :data:`LIVE_LINK_ROTATIONS`; one row per
    frame at :data:`LIVE_LINK_FPS` (60) fps from ``time_s[0]`` to the take's last frame
    (:func:`live_link_frames`: the duration is the take's to within one 60 fps frame).
    ``Timecode`` is ``HH:MM:SS:FF.mmm``, ``FF`` the frame within the second at 60 fps
    (00–59) and ``mmm`` ``000``; ``BlendShapeCount`` is :data:`LIVE_LINK_COUNT` (61).

    Shapes (:func:`arkit_columns`, :func:`shape_values`): rig shapes in Live Link spelling
    (``browDown_L`` → ``BrowDownLeft``), split ``_L``/``_R`` pairs of ARKit's bilateral
    shapes by their max, shapes the rig lacks written as 0 (:func:`missing_arkit`), rig
    shapes without an ARKit name left out. Weights are resampled from ``rate`` by linear
    interpolation and clipped to [0, 1]; invalid frames first hold the last valid frame
    (:func:`lsfcorpus.corpus.weights.hold_last_valid`). Rotations are radians: the head's
    from ``head`` (:func:`head_angles`, resampled the same way; 0 without it), the eyes'
    from the eyeLook shapes (:func:`eye_rotations`).

    Parameters
    ----------
    path : str or Path
        Target ``.csv``, written atomically.
    time_s : (f,) float
        Capture frame times, s, non-negative and increasing.
    weights : (f, b) float
    shape_names : sequence of str, length b
    rate : float
        Capture frame rate, Hz.
    head : (f, 3) float, optional
        ``HeadYaw, HeadPitch, HeadRoll`` per capture frame, radians; NaN rows hold the last
        valid one.
    decimals : int
        Decimals written per value.

    Returns
    -------
    dict
        ``{"header": columns, "rows": frames written, "missing": ARKit shapes written as 0,
        "unmapped": rig shapes left out}``.

    Raises
    ------
    ValueError
        Shapes that disagree, times that are negative, non-finite or not increasing, or two
        shapes mapping to one column.
    """
    names = [str(s) for s in shape_names]
    rate = float(rate)
    w, _ = hold_last_valid(check_weights(weights, len(names), rate))
    t = _checked_times(time_s, w.shape[0])
    cols = arkit_columns(names)
    k = live_link_frames(t)
    t_out = k / LIVE_LINK_FPS
    shapes = np.clip(_resample(t, shape_values(w, cols), t_out), 0.0, 1.0)
    head_out = _head_columns(head, t, t_out)
    values = np.hstack([shapes, head_out, eye_rotations(shapes)])
    header = ["Timecode", "BlendShapeCount", *(c for c, _ in cols), *LIVE_LINK_ROTATIONS]
    atomic_write_text(path, _csv_text(header, k, values, decimals))
    return {"header": header, "rows": int(t_out.size), "missing": missing_arkit(names),
            "unmapped": unmapped_shapes(names)}


def _checked_times(time_s: np.ndarray, n_frames: int) -> np.ndarray:
    """``time_s`` as float64 ``(n_frames,)``; ValueError unless finite, >= 0, increasing."""
    t = np.asarray(time_s, dtype=np.float64)
    if t.shape != (n_frames,):
        raise ValueError(f"time_s must be ({n_frames},) like weights, got {t.shape}")
    if not (np.isfinite(t).all() and (t >= 0).all()):
        raise ValueError("time_s must be finite and non-negative")
    if (np.diff(t) <= 0).any():
        raise ValueError("time_s must increase")
    return t


def _head_columns(head: np.ndarray | None, time_s: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """``HeadYaw, HeadPitch, HeadRoll`` at ``t_out``: ``head`` (one row per capture frame)
    with failed frames held, unwrapped and resampled; zeros without it."""
    if head is None:
        return np.zeros((t_out.size, 3))
    h = np.asarray(head, dtype=np.float64)
    if h.shape != (time_s.size, 3):
        raise ValueError(f"head must be ({time_s.size}, 3) like weights, got {h.shape}")
    h, _ = hold_last_valid(h)
    return _resample(time_s, np.unwrap(h, axis=0), t_out)


def _csv_text(header: list[str], frames: np.ndarray, values: np.ndarray, decimals: int) -> str:
    """The CSV: ``Timecode`` of the 60 fps ``frames``, ``BlendShapeCount``, then ``values``
    (rows, 61) rounded to ``decimals`` (never ``-0.0``); one %-format over a repeated row
    template (pandas' ``to_csv`` text, 6x faster)."""
    values = np.round(np.asarray(values, dtype=np.float64), decimals) + 0.0  # no "-0.0"
    n, k = values.shape
    cells = np.empty((n, k + 2), dtype=object)
    cells[:, 0], cells[:, 1] = _timecodes(frames, LIVE_LINK_FPS), LIVE_LINK_COUNT
    cells[:, 2:] = values
    row = "%s,%d" + f",%.{int(decimals)}f" * k + "\n"
    return ",".join(header) + "\n" + (row * n) % tuple(cells.ravel().tolist())
