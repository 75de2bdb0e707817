"""One head frame per actor (issue 10 §4): a checked rigid marker set and one reference shape.

Stabilisation (:func:`lsfcorpus.synthesis.stabilise.stabilise`) aligns every frame to a
reference shape of rigid markers. Chosen per take, two things go wrong on real data:

* head markers that are not rigid (Facial-Sing.c3d: root-5/6 move ~5 mm when the mouth
  opens) tilt the head frame with the expression;
* without head markers, the "least-moving" subset and its reference differ from take to
  take, so the takes of one actor are not in one head frame and the RBF retarget fitted on
  the actor's neutral maps the other takes wrongly.

:func:`head_frame` therefore works on *all* takes of one actor at once:

1. With ≥ 3 head markers (role ``head``), each one's rigidity is its *spread*: for every
   pair of head markers the p95 − p5 range of their distance over the frames (mm, after a
   5-frame moving mean against marker noise), and per marker the median of its pair ranges
   to the other kept head markers. The least rigid
   marker is dropped while its spread exceeds ``rigid_spread_mm`` and more than
   ``min_rigid`` remain (:func:`rigidity_check`).
2. With fewer than 3 head markers, one subset of ``n_rigid`` markers whose mutual
   distances vary least over all takes (:func:`~lsfcorpus.synthesis.stabilise.
   choose_rigid_markers` on frames pooled from every take) is used in every take.
3. One reference shape of the rigid markers (generalised-Procrustes median over the pooled
   frames, in its canonical frame: :func:`~lsfcorpus.synthesis.stabilise.rigid_reference`)
   so every take is aligned to the same head frame.

Distances are pose-invariant, so frames of takes in different head poses can be pooled
directly. At most ``max_frames`` evenly spaced frames per take are used, which keeps the
memory of a many-take actor small.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lsfcorpus.arrays import nanmedian
from lsfcorpus.config import default
from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.stabilise import choose_rigid_markers, nanpercentiles, rigid_reference

__all__ = [
    "RIGID_SPREAD_MM",
    "HeadFrame",
    "distance_spreads",
    "explain_rigid_error",
    "head_frame",
    "pool_frames",
    "rigidity_check",
]

#: Default largest spread (mm, p95 − p5 of smoothed distances) of a marker counted as rigid.
#: On Facial-Sing.c3d the four rigid root markers score 1.2–1.8 mm (slow wobble of the
#: head rig), root-5/6, which follow the mouth, 4.5 and 5.1 mm; the demo's rigid head
#: markers with 0.5 mm noise score 1.0 mm.
RIGID_SPREAD_MM = float(default("stabilise.rigid_spread_mm"))  # written in the schema

#: How the rigid set was chosen, as recorded in the JSON and the stabilised metadata.
FROM_HEAD = "head markers"
FROM_LEAST_MOVING = "least-moving markers"


def pool_frames(takes: Sequence[np.ndarray], max_frames: int = 2000) -> np.ndarray:
    """At most ``max_frames`` evenly spaced frames of every take, concatenated.

    Parameters
    ----------
    takes : sequence of ndarray, each (n_frames_i, n_markers, 3)
        The same markers (same columns) in every take, mm, NaN where occluded.
    max_frames : int
        Frames kept per take.

    Returns
    -------
    ndarray, shape (sum of kept frames, n_markers, 3)
    """
    if not takes:
        raise ValueError("no takes given")
    out = []
    for t in takes:
        pos = np.asarray(t, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[1] != np.shape(takes[0])[1]:
            raise ValueError(f"every take must be (n_frames, {np.shape(takes[0])[1]}, 3), "
                             f"got {pos.shape}")
        if pos.shape[0] > max_frames:
            pos = pos[np.linspace(0, pos.shape[0] - 1, max_frames).round().astype(np.int64)]
        out.append(pos)
    return np.concatenate(out, axis=0)


def _moving_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving mean along axis 0 ignoring NaN; NaN where the sample is NaN or fewer
    than half the window is valid. Vectorised with cumulative sums."""
    if window <= 1 or x.shape[0] == 0:
        return x
    ok = np.isfinite(x)
    zero = np.zeros((1, *x.shape[1:]))
    csum = np.concatenate([zero, np.cumsum(np.where(ok, x, 0.0), axis=0)])
    cnt = np.concatenate([zero, np.cumsum(ok, axis=0)])
    f, h = x.shape[0], window // 2
    lo = np.clip(np.arange(f) - h, 0, f)
    hi = np.clip(np.arange(f) + h + 1, 0, f)
    n = cnt[hi] - cnt[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (csum[hi] - csum[lo]) / n
    return np.where(ok & (n >= (window + 1) // 2), mean, np.nan)


def distance_spreads(
    takes: np.ndarray | Sequence[np.ndarray],
    idx: Sequence[int] | np.ndarray,
    *,
    smooth: int = 5,
) -> np.ndarray:
    """Pairwise distance spreads of markers ``idx``: p95 − p5 of each distance over frames.

    Each take's distance series is first smoothed by a centred moving mean over ``smooth``
    consecutive frames, so that white marker noise (the demo's 0.5 mm per coordinate alone
    gives a p95 − p5 of 2.3 mm) does not count as motion, while a marker that slides with
    the mouth over tenths of a second keeps its full range. Frames of all takes are then
    pooled (distances are pose-invariant).

    Parameters
    ----------
    takes : ndarray (n_frames, n_markers, 3), or a sequence of them (same markers)
        mm, NaN where occluded (a frame missing either marker does not count for the pair).
    idx : sequence of int, length k
    smooth : int
        Moving-mean window in frames (1: none).

    Returns
    -------
    ndarray, shape (k, k)
        mm; NaN on the diagonal and for pairs never seen together.
    """
    takes = [takes] if isinstance(takes, np.ndarray) else list(takes)
    idx = np.asarray(idx, dtype=np.int64)
    d = []
    for t in takes:
        p = np.asarray(t, dtype=np.float64)[:, idx]
        d.append(_moving_mean(np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1),
                              smooth))  # (f, k, k)
    lo, hi = nanpercentiles(np.concatenate(d), [5.0, 95.0])
    spread = hi - lo
    np.fill_diagonal(spread, np.nan)
    return spread


def _marker_spread(pair: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Per marker: median of its pair spreads to the kept markers other than itself."""
    sub = np.where(keep[None, :], pair, np.nan)
    return nanmedian(sub, axis=1)


def rigidity_check(
    positions: np.ndarray | Sequence[np.ndarray],
    idx: Sequence[int] | np.ndarray,
    *,
    rigid_spread_mm: float = RIGID_SPREAD_MM,
    min_rigid: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Drop the non-rigid markers of a supposedly rigid set, least rigid first.

    A marker's spread is the median, over the other kept markers, of the p95 − p5 range of
    its distance to them (:func:`distance_spreads`). The marker with the largest spread is
    dropped while that spread exceeds ``rigid_spread_mm`` and more than ``min_rigid``
    markers remain; the spreads are then recomputed. A single moving marker raises only
    its own pairs, so the median keeps it from blaming the rigid ones.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3), or a sequence of them (takes)
        mm, NaN where occluded; any head pose (distances are pose-invariant).
    idx : sequence of int, length k >= min_rigid
        The candidate rigid markers (columns of ``positions``).
    rigid_spread_mm : float
        Largest spread of a rigid marker, mm.
    min_rigid : int
        Never keep fewer markers than this.

    Returns
    -------
    keep : ndarray of bool, shape (k,)
        Markers kept as rigid.
    spread_mm : ndarray, shape (k,)
        Each marker's spread relative to the kept set (for a dropped marker: to all kept
        markers), mm; NaN for a marker never seen with the others.
    """
    idx = np.asarray(idx, dtype=np.int64).ravel()
    if not rigid_spread_mm > 0:
        raise InputError(None, "rigid_spread_mm", f"must be > 0 mm, got {rigid_spread_mm}",
                         "set stabilise.rigid_spread_mm to e.g. 2.5")
    pair = distance_spreads(positions, idx)
    keep = np.ones(idx.size, dtype=bool)
    while keep.sum() > min_rigid:
        score = np.where(keep, _marker_spread(pair, keep), -np.inf)
        score = np.where(np.isnan(score), np.inf, score)  # never seen with the others: worst
        worst = int(np.argmax(score))
        if score[worst] <= rigid_spread_mm:
            break
        keep[worst] = False
    return keep, _marker_spread(pair, keep)


@dataclass(frozen=True, eq=False)
class HeadFrame:
    """An actor's head frame: the rigid markers, how they were chosen, the reference shape.

    Attributes
    ----------
    rigid : tuple of str
        Labels of the rigid markers used in every take, in capture-column order.
    rigid_from : str
        ``"head markers"`` (role ``head``, rigidity-checked) or ``"least-moving markers"``.
    reference_mm : ndarray, shape (k, 3)
        Reference shape of ``rigid`` in its canonical frame, mm.
    spread_mm : dict of str to float
        Spread of every candidate (head markers; or the chosen markers), mm.
    dropped : tuple of str
        Head markers dropped as non-rigid.
    rigid_spread_mm : float
        The threshold used, mm.
    frame_margins : (float, float)
        Conditioning of the canonical frame (see ``canonical_frame``).
    n_takes, n_frames : int
        Takes given and frames used (after per-take sub-sampling).
    warnings : tuple of str
        One line per problem found (dropped markers, no head markers …).
    """

    rigid: tuple[str, ...]
    rigid_from: str
    reference_mm: np.ndarray
    spread_mm: dict[str, float]
    dropped: tuple[str, ...]
    rigid_spread_mm: float
    frame_margins: tuple[float, float]
    n_takes: int
    n_frames: int
    warnings: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict:
        """JSON-ready form (see :func:`HeadFrame.from_dict`)."""
        return {
            "rigid_markers": list(self.rigid),
            "rigid_from": self.rigid_from,
            "reference_mm": np.asarray(self.reference_mm).round(6).tolist(),
            "spread_mm": {k: _num(v) for k, v in self.spread_mm.items()},
            "dropped": list(self.dropped),
            "rigid_spread_mm": float(self.rigid_spread_mm),
            "frame_margins": [float(m) for m in self.frame_margins],
            "n_takes": int(self.n_takes),
            "n_frames": int(self.n_frames),
            "warnings": list(self.warnings),
        }

    @classmethod
    def from_dict(cls, doc: dict, path: str | None = None) -> HeadFrame:
        """Rebuild from :meth:`to_dict`; a missing or malformed key is an InputError."""
        try:
            ref = np.asarray(doc["reference_mm"], dtype=np.float64)
            rigid = tuple(str(x) for x in doc["rigid_markers"])
            if ref.shape != (len(rigid), 3) or len(rigid) < 3:
                raise ValueError(f"reference_mm is {ref.shape} for {len(rigid)} rigid markers")
            return cls(
                rigid=rigid,
                rigid_from=str(doc["rigid_from"]),
                reference_mm=ref,
                spread_mm={str(k): float("nan") if v is None else float(v)
                           for k, v in doc.get("spread_mm", {}).items()},
                dropped=tuple(doc.get("dropped", ())),
                rigid_spread_mm=float(doc.get("rigid_spread_mm", RIGID_SPREAD_MM)),
                frame_margins=tuple(doc.get("frame_margins", (float("nan"),) * 2)),
                n_takes=int(doc.get("n_takes", 0)),
                n_frames=int(doc.get("n_frames", 0)),
                warnings=tuple(doc.get("warnings", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(path, "head frame", f"not a head-frame JSON ({exc})",
                             "rebuild it with 'lsfcorpus head-frame'") from None


def _num(v: float) -> float | None:
    return None if not np.isfinite(v) else round(float(v), 4)


def head_frame(
    takes: Sequence[np.ndarray],
    labels: Sequence[str],
    roles: Sequence[str],
    *,
    rigid_spread_mm: float = RIGID_SPREAD_MM,
    n_rigid: int = 6,
    max_frames: int = 2000,
) -> HeadFrame:
    """The head frame shared by all takes of one actor (module docstring).

    Parameters
    ----------
    takes : sequence of ndarray, each (n_frames_i, n_markers, 3)
        Raw positions of every take of the actor, same marker columns, mm, NaN occluded.
    labels : sequence of str, length n_markers
    roles : sequence of str, length n_markers
        ``"head"`` or ``"face"`` per marker (the marker map's roles).
    rigid_spread_mm : float
        Largest spread of a rigid head marker, mm (:func:`rigidity_check`).
    n_rigid : int
        Markers chosen when fewer than 3 head markers exist.
    max_frames : int
        Frames used per take (evenly spaced).

    Returns
    -------
    HeadFrame
    """
    labels = [str(x) for x in labels]
    roles = [str(r) for r in roles]
    if len(labels) != len(roles):
        raise ValueError(f"{len(labels)} labels for {len(roles)} roles")
    sampled = [pool_frames([t], max_frames) for t in takes]
    pool = np.concatenate(sampled, axis=0)
    if pool.shape[1] != len(labels):
        raise ValueError(f"takes have {pool.shape[1]} markers, {len(labels)} labels given")
    head = np.flatnonzero(np.asarray(roles) == "head")
    notes: list[str] = []
    dropped: list[str] = []
    if head.size >= 3:
        keep, spread = rigidity_check(sampled, head, rigid_spread_mm=rigid_spread_mm)
        rigid = head[keep]
        spreads = {labels[i]: float(s) for i, s in zip(head, spread, strict=True)}
        for i, s, k in zip(head, spread, keep, strict=True):
            if not k:
                dropped.append(labels[i])
                why = (f"its distances to the other head markers spread {s:.2f} mm (p95-p5) > "
                       f"{rigid_spread_mm:g} mm" if np.isfinite(s)
                       else "it is never seen together with the other head markers")
                notes.append(f"head marker {labels[i]} is not rigid: {why}; dropped from "
                             "stabilisation")
        still = [f"{labels[i]} {s:.2f} mm" for i, s in zip(rigid, spread[keep], strict=True)
                 if s > rigid_spread_mm]
        if still:
            notes.append(f"the last 3 head markers are kept although not rigid ({', '.join(still)}"
                         f" > {rigid_spread_mm:g} mm): check the head markers")
        how = FROM_HEAD
    else:
        rigid = choose_rigid_markers(sampled, n=min(n_rigid, pool.shape[1]),
                                     quantiles=(5.0, 95.0))
        pair = distance_spreads(sampled, rigid)
        spread = _marker_spread(pair, np.ones(rigid.size, dtype=bool))
        spreads = {labels[i]: float(s) for i, s in zip(rigid, spread, strict=True)}
        notes.append(
            f"{head.size} head markers (role 'head'): the {rigid.size} least-moving markers of "
            f"the actor's {len(takes)} takes ({', '.join(labels[i] for i in rigid)}; spread "
            f"{np.nanmax(spread):.2f} mm at most) define its head frame in every take")
        how = FROM_LEAST_MOVING
    ref, margins = rigid_reference(pool[:, rigid])
    return HeadFrame(
        rigid=tuple(labels[i] for i in rigid),
        rigid_from=how,
        reference_mm=ref,
        spread_mm=spreads,
        dropped=tuple(dropped),
        rigid_spread_mm=float(rigid_spread_mm),
        frame_margins=margins,
        n_takes=len(takes),
        n_frames=int(pool.shape[0]),
        warnings=tuple(notes),
    )


def explain_rigid_error(
    exc: InputError,
    where: str | None,
    labels: Sequence[str],
    roles: Sequence[str],
    takes: Sequence[np.ndarray],
    marker_map: str,
) -> InputError:
    """A 'rigid markers' error with how often each head marker was seen; others unchanged.

    ``takes`` are the positions the rigid set was looked for in, ``marker_map`` the map's
    path (named in the fix).
    """
    if exc.field != "rigid markers":
        return exc
    cand = np.flatnonzero(np.asarray(roles) == "head")
    cand = cand if cand.size >= 3 else np.arange(len(labels))
    seen = 1.0 - np.concatenate([np.isnan(t[:, cand, 0]) for t in takes]).mean(axis=0)
    shown = ", ".join(f"{labels[i]} {f:.0%}" for i, f in zip(cand, seen, strict=True))
    return InputError(
        where,
        exc.field,
        f"{exc.problem} (seen in this fraction of frames: {shown})",
        f"{exc.fix}; if they were not captured, remove them from {marker_map} "
        "(the least-moving markers then stabilise the takes)",
    )
