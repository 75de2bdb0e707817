"""The neutral reference pose of an actor (issue 3 §3).

The rule, in order of precedence:

1. **A neutral take**: if the actor has takes named neutral (``take_type`` ``"neutral"``,
   the configured ``neutral_take`` name, or by default a name with ``neutral`` as a word,
   e.g. ``actor1_neutral``), the per-coordinate median of all their frames.
2. **Annotated neutral frames**: else, if any take carries a manual neutral mask, the
   median of those frames.
3. **The quietest frames of the IE takes**: else the median of the frames chosen by
   :func:`quietest_frames` over the IE takes (over all takes if there is no IE take and
   ``fallback_all_takes``).

"Quietest" is defined in two steps:

- *Still*: in each take, the frames whose speed (RMS over markers of the central
  frame-to-frame displacement, mm/frame) is at most the take's ``speed_quantile``
  quantile. These are holds: neutral holds, but also held expressions.
- *Common*: an IE take alternates neutral with one emotion, and every IE take shares the
  neutral while each emotion appears in only one. Among the pooled still frames of all IE
  takes the neutral is therefore the dominant pose. Starting from the pooled median, the
  still frames closest to the current median (RMS marker distance, mm), as many as
  ``quiet_fraction`` of all the frames, are kept and the median recomputed, a few times
  (a trimmed, mode-seeking median). With a single IE take this reduces to "closest to the
  take's median among its holds".

Positions must be stabilised (same head-fixed frame in every take: see
:mod:`lsfcorpus.synthesis.stabilise`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from lsfcorpus.arrays import nanmedian
from lsfcorpus.errors import InputError

__all__ = [
    "NeutralReference",
    "NeutralTake",
    "actor_neutral",
    "is_neutral_take",
    "neutral_reference",
    "quietest_frames",
]

_NEUTRAL_NAME = re.compile(r"(?:^|[^a-z])neutral(?:$|[^a-z])", re.IGNORECASE)


@dataclass(frozen=True, eq=False)
class NeutralTake:
    """One take offered to :func:`neutral_reference`.

    Attributes
    ----------
    name : str
        Take name.
    take_type : str
        ``"IE"``, ``"SE"``, ``"neutral"`` or anything else (case-insensitive).
    positions : ndarray, shape (n_frames, n_markers, 3)
        Stabilised marker positions, mm, NaN where occluded.
    neutral_mask : ndarray of bool, shape (n_frames,), optional
        Frames annotated neutral by hand.
    """

    name: str
    take_type: str
    positions: np.ndarray
    neutral_mask: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class NeutralReference:
    """An actor's neutral pose and how it was chosen.

    Attributes
    ----------
    pose : ndarray, shape (n_markers, 3)
        mm; NaN for markers missing in every chosen frame.
    method : str
        ``"neutral-take"``, ``"annotated-frames"``, ``"quietest-ie-frames"`` or
        ``"quietest-frames"`` (no IE take: all takes used).
    n_frames : int
        Frames the median was taken over.
    sources : tuple of (str, int)
        (take name, frames used from it), for the takes that contributed.
    missing : ndarray of int64
        Indices of markers with a NaN pose (the caller should raise naming them).
    """

    pose: np.ndarray
    method: str
    n_frames: int
    sources: tuple[tuple[str, int], ...]
    missing: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def is_neutral_take(name: str, take_type: str) -> bool:
    """True if the take is a neutral take: type ``neutral`` or ``neutral`` as a word in the name.

    Examples
    --------
    >>> is_neutral_take("actor1_neutral", "other"), is_neutral_take("joy_IE", "IE")
    (True, False)
    """
    return take_type.strip().lower() == "neutral" or bool(_NEUTRAL_NAME.search(name))


def _speed(pos: np.ndarray) -> np.ndarray:
    """(f,) RMS over markers of the central displacement (mm/frame); NaN at the ends."""
    f = pos.shape[0]
    out = np.full(f, np.nan)
    if f < 3:
        return out
    d2 = np.sum(((pos[2:] - pos[:-2]) / 2.0) ** 2, axis=-1)  # (f-2, m), NaN if either missing
    ok = ~np.isnan(d2)
    with np.errstate(invalid="ignore", divide="ignore"):
        out[1:-1] = np.sqrt(np.where(ok, d2, 0.0).sum(axis=1) / ok.sum(axis=1))
    return out


def _rms_distance(frames: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(n,) RMS over markers visible in both of the distance frame - pose, mm."""
    d2 = np.sum((frames - pose[None]) ** 2, axis=-1)
    ok = ~np.isnan(d2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.where(ok, d2, 0.0).sum(axis=1) / ok.sum(axis=1))


def quietest_frames(
    positions: Sequence[np.ndarray],
    *,
    quiet_fraction: float = 0.1,
    speed_quantile: float = 0.3,
    min_visible: float = 0.8,
    n_iter: int = 3,
) -> list[np.ndarray]:
    """Choose the quietest frames of a set of takes (module docstring: still, then common).

    Parameters
    ----------
    positions : sequence of ndarray, each (n_frames_i, n_markers, 3)
        Stabilised takes, mm.
    quiet_fraction : float
        Fraction of all the takes' frames chosen (the still frames closest to the mode);
        at most the number of still frames.
    speed_quantile : float
        Per take, frames with speed at most this quantile of the take's speeds are still.
    min_visible : float
        Frames with fewer visible markers than this fraction are never chosen.
    n_iter : int
        Trim-and-re-median steps.

    Returns
    -------
    list of ndarray of bool, each (n_frames_i,)
        The chosen frames of every take.
    """
    if not 0 < speed_quantile <= 1 or not 0 < quiet_fraction <= 1:
        raise ValueError("speed_quantile and quiet_fraction must be in (0, 1]")
    still: list[np.ndarray] = []
    for pos in positions:
        vis = (~np.isnan(pos).any(axis=-1)).mean(axis=1)
        sp = _speed(pos)
        ok = (vis >= min_visible) & np.isfinite(sp)
        mask = np.zeros(pos.shape[0], dtype=bool)
        if ok.any():
            mask[ok] = sp[ok] <= np.quantile(sp[ok], speed_quantile)
        still.append(mask)
    if not any(m.any() for m in still):
        return still
    pooled = np.concatenate([pos[m] for pos, m in zip(positions, still, strict=True)])
    owner = np.concatenate([np.full(int(m.sum()), i) for i, m in enumerate(still)])
    index = np.concatenate([np.nonzero(m)[0] for m in still])
    keep = np.ones(pooled.shape[0], dtype=bool)
    pose = nanmedian(pooled, axis=0)
    n_total = sum(pos.shape[0] for pos in positions)
    n_keep = min(pooled.shape[0], max(1, int(np.ceil(quiet_fraction * n_total))))
    for _ in range(max(1, n_iter)):
        dist = _rms_distance(pooled, pose)
        dist = np.where(np.isnan(dist), np.inf, dist)
        keep = np.zeros(pooled.shape[0], dtype=bool)
        keep[np.argsort(dist, kind="stable")[:n_keep]] = True
        pose = nanmedian(pooled[keep], axis=0)
    out = [np.zeros(pos.shape[0], dtype=bool) for pos in positions]
    for i in np.unique(owner[keep]):
        out[int(i)][index[keep & (owner == i)]] = True
    return out


def neutral_reference(
    takes: Sequence[NeutralTake],
    *,
    neutral_take: str | None = None,
    quiet_fraction: float = 0.1,
    speed_quantile: float = 0.3,
    min_visible: float = 0.8,
    fallback_all_takes: bool = True,
) -> NeutralReference:
    """The actor's neutral pose by the rule of issue 3 §3 (module docstring).

    Parameters
    ----------
    takes : sequence of NeutralTake
        All takes of one actor, stabilised, same marker order.
    neutral_take : str, optional
        Name of the neutral take (config); default: :func:`is_neutral_take`.
    quiet_fraction, speed_quantile, min_visible
        Passed to :func:`quietest_frames`.
    fallback_all_takes : bool
        With no neutral take, no annotation and no IE take, use the quietest frames of
        all takes (method ``"quietest-frames"``); if False, raise.

    Returns
    -------
    NeutralReference

    Raises
    ------
    InputError
        No takes, takes with different marker counts, or nothing to choose from.
    """
    takes = list(takes)
    if not takes:
        raise InputError(None, "takes", "no takes for the neutral reference",
                         "give the actor at least one take")
    pos = [np.asarray(t.positions, dtype=np.float64) for t in takes]
    m = pos[0].shape[1]
    for t, p in zip(takes, pos, strict=True):
        if p.ndim != 3 or p.shape[1:] != (m, 3):
            raise InputError(None, f"take {t.name!r}",
                             f"positions must be (n_frames, {m}, 3), got {p.shape}",
                             "give every take of an actor the same markers in the same order")

    if neutral_take is not None:
        neutral = [i for i, t in enumerate(takes)
                   if t.name == neutral_take or t.take_type.strip().lower() == "neutral"]
    else:
        neutral = [i for i, t in enumerate(takes) if is_neutral_take(t.name, t.take_type)]
    if neutral:
        masks = {i: np.ones(pos[i].shape[0], dtype=bool) for i in neutral}
        method = "neutral-take"
    else:
        annotated = {}
        for i, t in enumerate(takes):
            if t.neutral_mask is not None:
                mask = np.asarray(t.neutral_mask, dtype=bool).ravel()
                if mask.shape != (pos[i].shape[0],):
                    raise InputError(None, f"take {t.name!r} neutral_mask",
                                     f"{mask.size} values for {pos[i].shape[0]} frames",
                                     "give one neutral flag per frame")
                if mask.any():
                    annotated[i] = mask
        if annotated:
            masks, method = annotated, "annotated-frames"
        else:
            ie = [i for i, t in enumerate(takes) if t.take_type.strip().upper() == "IE"]
            method = "quietest-ie-frames"
            if not ie:
                if not fallback_all_takes:
                    raise InputError(None, "takes",
                                     "no neutral take, no neutral annotation and no IE take",
                                     "name a take neutral, annotate neutral frames, or "
                                     "include the IE takes")
                ie, method = list(range(len(takes))), "quietest-frames"
            chosen = quietest_frames([pos[i] for i in ie], quiet_fraction=quiet_fraction,
                                     speed_quantile=speed_quantile, min_visible=min_visible)
            masks = {i: c for i, c in zip(ie, chosen, strict=True) if c.any()}
            if not masks:
                raise InputError(None, "takes", "no frame is still and visible enough to be "
                                 "a neutral candidate",
                                 "fill marker gaps first, or lower min_visible")
    frames = np.concatenate([pos[i][mk] for i, mk in masks.items()])
    pose = nanmedian(frames, axis=0)
    missing = np.nonzero(np.isnan(pose).any(axis=1))[0].astype(np.int64)
    sources = tuple((takes[i].name, int(mk.sum())) for i, mk in masks.items())
    return NeutralReference(pose=pose, method=method, n_frames=int(frames.shape[0]),
                            sources=sources, missing=missing)


def actor_neutral(
    takes: Sequence[NeutralTake],
    labels: Sequence[str],
    *,
    neutral_take: str | None = None,
    quiet_fraction: float = 0.1,
    where: str | None = None,
    fix: str = "check these markers in the captures, or remove them from the marker map",
) -> NeutralReference:
    """The neutral stage: :func:`neutral_reference` over an actor's takes, every marker placed.

    A take named ``neutral_take`` counts as the neutral take whatever its type. Raises
    InputError (file ``where``, with ``fix``) naming the ``labels`` of markers missing in
    every neutral frame.
    """
    takes = [replace(t, take_type="neutral") if neutral_take is not None
             and t.name == neutral_take else t for t in takes]
    ref = neutral_reference(takes, neutral_take=neutral_take, quiet_fraction=quiet_fraction)
    if len(ref.missing):
        raise InputError(
            where,
            "neutral pose",
            f"markers {[labels[i] for i in ref.missing]} are missing in every neutral frame",
            fix,
        )
    return ref
