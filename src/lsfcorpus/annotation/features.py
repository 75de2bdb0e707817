"""Per-frame features for the annotation models: blendshape coefficients, optionally scaled.

Coefficients arrive as ``(n_frames, n_shapes)`` float arrays, mostly in [0, 1], with many
shapes sitting at exactly 0 for long spans and NaN rows where the solver flagged a frame
invalid. Two numerical hazards follow for Gaussian models, handled here and in ``train``:

* a shape that never moves on the training frames has zero variance: :class:`FeatureScaler`
  drops every dimension whose standard deviation over the training frames is below
  ``min_std`` (in coefficient units), so no model sees it;
* a shape that moves globally but not inside one class or one state still gives a zero
  variance inside that state: that is handled by the covariance floor of the models
  (:func:`lsfcorpus.annotation.train.default_covar_floor`), because hmmlearn ignores
  ``min_covar`` during fit (its issue #365).

The module also holds the small helpers every stage shares: which frames are valid, runs of
valid frames, and frame decimation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lsfcorpus.arrays import true_runs


def valid_frames(X: np.ndarray) -> np.ndarray:
    """Frames whose every coefficient is finite.

    Parameters
    ----------
    X : (n_frames, n_shapes) float

    Returns
    -------
    (n_frames,) bool
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"coefficients must be (n_frames, n_shapes), got shape {X.shape}")
    return np.isfinite(X).all(axis=1)


def runs(mask: np.ndarray, lengths: Sequence[int] | None = None) -> list[tuple[int, int]]:
    """Half-open ``(start, stop)`` ranges of the runs of True in ``mask``, as a list to loop
    over: :func:`lsfcorpus.arrays.true_runs` (the one home of run lengths; ``lengths``
    splits runs at hmmlearn's sequence boundaries).

    Examples
    --------
    >>> runs(np.array([True, True, False, True]))
    [(0, 2), (3, 4)]
    >>> runs(np.array([True, True, True, True]), lengths=[3, 1])
    [(0, 3), (3, 4)]
    """
    starts, stops = true_runs(mask, lengths)
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def smooth_features(F: np.ndarray, rate: float, sigma_s: float) -> np.ndarray:
    """Gaussian temporal smoothing of per-frame features, run by run of valid frames.

    Each run of valid (finite) frames is filtered on its own, with its edge values extended
    (scipy's ``mode="nearest"``), so nothing leaks across a gap; NaN rows stay NaN. The
    kernel is symmetric: no delay. The filter is scipy's ``gaussian_filter1d`` (kernel
    truncated at 4 standard deviations, normalised), written with NumPy: importing
    ``scipy.ndimage`` takes longer than annotating a take.

    Parameters
    ----------
    F : (n_frames, n_features) float
        Features; NaN rows are invalid frames.
    rate : float
        Frame rate in Hz.
    sigma_s : float
        Standard deviation of the Gaussian kernel in seconds; 0 returns a copy unchanged.

    Returns
    -------
    (n_frames, n_features) float
        A new array.

    Examples
    --------
    >>> F = np.array([[0.0], [0.0], [0.0], [3.0], [0.0], [0.0], [0.0], [np.nan], [1.0]])
    >>> smooth_features(F, rate=100.0, sigma_s=0.01).round(2).ravel().tolist()
    [0.01, 0.16, 0.73, 1.2, 0.73, 0.16, 0.01, nan, 1.0]
    """
    out = np.array(F, dtype=float, copy=True)
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate!r}")
    if sigma_s < 0:
        raise ValueError(f"sigma_s must be >= 0 seconds, got {sigma_s!r}")
    sigma = float(sigma_s) * float(rate)
    if sigma == 0:
        return out
    radius = int(4.0 * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=float)
    kernel = np.exp(-0.5 * (x / sigma) ** 2)
    kernel /= kernel.sum()
    for a, b in runs(valid_frames(out)):  # loop over runs of valid frames, not frames
        padded = np.pad(out[a:b], ((radius, radius), (0, 0)), mode="edge")
        windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * radius + 1, axis=0)
        out[a:b] = windows @ kernel  # (run, n_features, taps) @ (taps,): symmetric kernel
    return out


def split_runs(X: np.ndarray, mask: np.ndarray, min_length: int = 1) -> list[np.ndarray]:
    """The sub-sequences of ``X`` where ``mask`` is True (and every value finite).

    Parameters
    ----------
    X : (n_frames, n_features) float
    mask : (n_frames,) bool
    min_length : int
        Shorter runs are dropped.

    Returns
    -------
    list of (n_i, n_features) float arrays (copies)
    """
    X = np.asarray(X, dtype=float)
    mask = np.asarray(mask, dtype=bool) & valid_frames(X)
    return [X[a:b].copy() for a, b in runs(mask) if b - a >= min_length]


def decimate(X: np.ndarray, frame_step: int) -> np.ndarray:
    """Every ``frame_step``-th frame, starting with the first (a view)."""
    if int(frame_step) < 1:
        raise ValueError(f"frame_step must be a positive integer, got {frame_step!r}")
    return X[:: int(frame_step)]


def undecimate(values: np.ndarray, n_frames: int, frame_step: int) -> np.ndarray:
    """Hold each decimated value over the ``frame_step`` frames it stands for.

    Parameters
    ----------
    values : (ceil(n_frames / frame_step), ...) array
    n_frames : int
    frame_step : int

    Returns
    -------
    (n_frames, ...) array
    """
    return values[np.arange(n_frames) // int(frame_step)]


@dataclass
class FeatureScaler:
    """Column selection and optional standardisation fitted on training frames.

    ``transform(X) = (X[:, keep] - mean[keep]) / scale[keep]`` if ``standardise`` else
    ``X[:, keep]``.

    Attributes
    ----------
    mean : (n_shapes,) float
        Mean of each coefficient over the training frames.
    scale : (n_shapes,) float
        Standard deviation over the training frames (1 where the dimension is dropped).
    keep : (n_shapes,) bool
        Dimensions kept: standard deviation at least ``min_std``.
    standardise : bool
    min_std : float
        Threshold for a constant dimension, in coefficient units.
    names : list of str or None
        Optional shape names, for reports.
    """

    mean: np.ndarray
    scale: np.ndarray
    keep: np.ndarray
    standardise: bool = True
    min_std: float = 1e-3
    names: list[str] | None = None
    smooth_s: float = 0.0
    normalise: str = "none"
    range_quantile: float = 95.0
    range_floor: float = 0.05

    def __post_init__(self) -> None:
        if self.normalise not in NORMALISE:
            raise ValueError(f"normalise must be one of {NORMALISE}, got {self.normalise!r}")

    @property
    def rule(self) -> dict[str, Any]:
        """How an actor's normalisation is computed (:func:`fit_actor_norm`)."""
        return {"normalise": self.normalise, "range_quantile": float(self.range_quantile),
                "range_floor": float(self.range_floor)}

    def prepare(
        self, X: np.ndarray, rate: float | None = None, actor: ActorNorm | None = None
    ) -> np.ndarray:
        """Raw coefficients as the models see them before :meth:`transform`: normalised by
        the actor's statistics, then smoothed in time (the definition stored with the model).

        Raises
        ------
        ValueError
            Smoothing without a frame rate, or actor normalisation without ``actor``, or
            an ``actor`` made with another rule.
        """
        X = np.asarray(X, dtype=float)
        if self.normalise != "none":
            if actor is None:
                raise ValueError(f"the model's features are normalised per actor "
                                 f"('{self.normalise}'): pass actor= (fit_actor_norm of the "
                                 "actor's IE takes, or scaler.actor_norm)")
            if actor.rule != self.rule:
                raise ValueError(f"actor normalisation made with {actor.rule}, the model "
                                 f"expects {self.rule}: recompute it")
            X = actor.apply(X)
        if self.smooth_s > 0:
            if rate is None:
                raise ValueError(f"the model's features are smoothed ({self.smooth_s:g} s): "
                                 "pass the take's frame rate, rate=")
            X = smooth_features(X, rate, self.smooth_s)
        return X

    def features(
        self, X: np.ndarray, rate: float | None = None, actor: ActorNorm | None = None
    ) -> np.ndarray:
        """The model's features of raw coefficients: :meth:`prepare`, then :meth:`transform`."""
        return self.transform(self.prepare(X, rate, actor))

    def actor_norm(
        self, X_list: Sequence[np.ndarray], phase_list: Sequence[np.ndarray],
        actor: str | None = None,
    ) -> ActorNorm:
        """An actor's normalisation by this model's rule (:func:`fit_actor_norm`)."""
        return fit_actor_norm(X_list, phase_list, actor=actor, **self.rule)

    @property
    def n_features_in(self) -> int:
        """Number of coefficients expected by :meth:`transform`."""
        return int(self.mean.shape[0])

    @property
    def n_features_out(self) -> int:
        """Number of features produced by :meth:`transform`."""
        return int(self.keep.sum())

    def transform(self, X: np.ndarray) -> np.ndarray:
        """Select and scale columns; NaN rows stay NaN.

        Parameters
        ----------
        X : (n_frames, n_shapes) float

        Returns
        -------
        (n_frames, n_features_out) float
        """
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.n_features_in:
            raise ValueError(f"coefficients must be (n_frames, {self.n_features_in}), "
                             f"got shape {X.shape}")
        out = X[:, self.keep]
        if self.standardise:
            out = (out - self.mean[self.keep]) / self.scale[self.keep]
        return np.array(out, dtype=float)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable parameters (floats round-trip exactly)."""
        return {
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "keep": self.keep.astype(bool).tolist(),
            "standardise": bool(self.standardise),
            "min_std": float(self.min_std),
            "names": None if self.names is None else list(self.names),
            "smooth_s": float(self.smooth_s),
            **self.rule,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureScaler:
        """Inverse of :meth:`to_dict`."""
        return cls(
            mean=np.asarray(d["mean"], dtype=float),
            scale=np.asarray(d["scale"], dtype=float),
            keep=np.asarray(d["keep"], dtype=bool),
            standardise=bool(d["standardise"]),
            min_std=float(d["min_std"]),
            names=None if d.get("names") is None else list(d["names"]),
            smooth_s=float(d.get("smooth_s", 0.0)),
            normalise=str(d.get("normalise", "none")),
            range_quantile=float(d.get("range_quantile", 95.0)),
            range_floor=float(d.get("range_floor", 0.05)),
        )


def fit_feature_scaler(
    X_list: Sequence[np.ndarray],
    standardise: bool = True,
    *,
    min_std: float = 1e-3,
    names: Sequence[str] | None = None,
    smooth_s: float = 0.0,
    normalise: str = "none",
    range_quantile: float = 95.0,
    range_floor: float = 0.05,
) -> FeatureScaler:
    """Fit a :class:`FeatureScaler` on the valid frames of the training takes.

    Parameters
    ----------
    X_list : sequence of (n_frames_i, n_shapes) float
        Training coefficients; NaN rows are ignored.
    standardise : bool
        Subtract the mean and divide by the standard deviation of each kept dimension.
    min_std : float
        Dimensions whose standard deviation over the training frames is below this (in
        coefficient units) are dropped.
    names : sequence of str, optional
        Shape names.
    smooth_s, normalise, range_quantile, range_floor
        The rest of the feature definition, stored in the scaler (:meth:`FeatureScaler.
        prepare`); ``X_list`` must already be prepared that way.

    Returns
    -------
    FeatureScaler

    Raises
    ------
    ValueError
        No valid frame, inconsistent widths, or every dimension constant.
    """
    arrays = [np.asarray(x, dtype=float) for x in X_list]
    if not arrays:
        raise ValueError("fit_feature_scaler needs at least one take")
    widths = {a.shape[1] if a.ndim == 2 else -1 for a in arrays}
    if len(widths) != 1 or -1 in widths:
        raise ValueError(f"all takes must be (n_frames, n_shapes) with the same n_shapes, "
                         f"got shapes {[a.shape for a in arrays]}")
    data = np.concatenate([a[valid_frames(a)] for a in arrays])
    if data.shape[0] < 2:
        raise ValueError(f"fit_feature_scaler needs at least 2 valid frames, got {data.shape[0]}")
    mean = data.mean(axis=0)
    std = data.std(axis=0)
    keep = std >= min_std
    if not keep.any():
        raise ValueError(f"every one of the {data.shape[1]} coefficients is constant (std < "
                         f"{min_std:g}) on the training frames: nothing to model")
    scale = np.where(keep, std, 1.0)
    if names is not None and len(names) != data.shape[1]:
        raise ValueError(f"{len(names)} names for {data.shape[1]} coefficients")
    return FeatureScaler(mean=mean, scale=scale, keep=keep, standardise=bool(standardise),
                         min_std=float(min_std), names=None if names is None else list(names),
                         smooth_s=float(smooth_s), normalise=normalise,
                         range_quantile=float(range_quantile), range_floor=float(range_floor))


def fit_model_features(
    takes: Sequence[tuple[np.ndarray, float, ActorNorm | None]],
    *,
    standardise: bool = True,
    names: Sequence[str] | None = None,
    smooth_s: float = 0.0,
    normalise: str = "none",
    range_quantile: float = 95.0,
    range_floor: float = 0.05,
) -> tuple[FeatureScaler, list[np.ndarray]]:
    """The feature definition of a model set, fitted on its IE takes (the features stage).

    Each take's raw coefficients go through the definition's actor normalisation and
    smoothing (:meth:`FeatureScaler.prepare`); the selection and standardisation are then
    fitted on the valid frames of all of them (:func:`fit_feature_scaler`).

    Parameters
    ----------
    takes : sequence of (X, rate, actor normalisation or None)
        Raw coefficients of each IE take, its frame rate and its actor's normalisation.

    Returns
    -------
    scaler : FeatureScaler
    frames : list of (n_valid_i, n_shapes) float
        The prepared valid frames of each take it was fitted on.
    """
    rule = {"smooth_s": smooth_s, "normalise": normalise, "range_quantile": range_quantile,
            "range_floor": range_floor}
    frames = []
    for X, rate, norm in takes:
        X = np.asarray(X, dtype=float)
        definition = FeatureScaler(np.zeros(X.shape[1]), np.ones(X.shape[1]),
                                   np.ones(X.shape[1], bool), standardise=False, **rule)
        X = definition.prepare(X, rate, norm)
        frames.append(X[np.isfinite(X).all(1)])
    scaler = fit_feature_scaler(frames, standardise=standardise, names=names, **rule)
    return scaler, frames


#: Actor normalisations: none; subtract the actor's neutral pose; and divide by its range.
NORMALISE = ("none", "neutral", "range")


@dataclass
class ActorNorm:
    """One actor's coefficient normalisation: ``(X - offset) / scale`` per shape.

    Attributes
    ----------
    offset : (n_shapes,) float
        The actor's neutral pose (median over the neutral frames of its IE takes; 0 when
        ``normalise`` is "none").
    scale : (n_shapes,) float
        The actor's expression range (``range_quantile``-th percentile of
        ``|X - offset|`` over the peak frames of its IE takes, at least ``range_floor``; 1
        unless ``normalise`` is "range").
    normalise, range_quantile, range_floor
        The rule it was made with (:attr:`FeatureScaler.rule`).
    actor : str or None
    n_neutral, n_peak : int
        Frames the statistics come from.
    """

    offset: np.ndarray
    scale: np.ndarray
    normalise: str = "range"
    range_quantile: float = 95.0
    range_floor: float = 0.05
    actor: str | None = None
    n_neutral: int = 0
    n_peak: int = 0

    @property
    def rule(self) -> dict[str, Any]:
        """The rule it was made with."""
        return {"normalise": self.normalise, "range_quantile": float(self.range_quantile),
                "range_floor": float(self.range_floor)}

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Normalised coefficients (a new array; NaN rows stay NaN)."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.offset.size:
            raise ValueError(f"coefficients must be (n_frames, {self.offset.size}), "
                             f"got shape {X.shape}")
        return (X - self.offset) / self.scale


def fit_actor_norm(
    X_list: Sequence[np.ndarray],
    phase_list: Sequence[np.ndarray],
    *,
    normalise: str = "range",
    range_quantile: float = 95.0,
    range_floor: float = 0.05,
    actor: str | None = None,
) -> ActorNorm:
    """One actor's normalisation from its IE takes and their segmentation (phases).

    The neutral pose is the per-shape median over the ``"neutral"`` frames, the range the
    ``range_quantile``-th percentile of the distance to it over the ``"peak"`` frames
    (floored at ``range_floor``). Without neutral frames the offset is 0; without peak
    frames the scale is 1 (both noted in ``n_neutral`` / ``n_peak``).
    """
    if normalise not in NORMALISE:
        raise ValueError(f"normalise must be one of {NORMALISE}, got {normalise!r}")
    arrays = [np.asarray(x, dtype=float) for x in X_list]
    if not arrays or len(arrays) != len(phase_list):
        raise ValueError(f"{len(arrays)} coefficient arrays for {len(phase_list)} phase arrays")
    X = np.concatenate(arrays)
    ph = np.concatenate([np.asarray(p, dtype=object) for p in phase_list])
    if ph.shape != (X.shape[0],):
        raise ValueError(f"{ph.size} phases for {X.shape[0]} frames")
    ok = valid_frames(X)
    neutral, peak = ok & (ph == "neutral"), ok & (ph == "peak")
    offset = np.zeros(X.shape[1])
    scale = np.ones(X.shape[1])
    if normalise != "none" and neutral.any():
        offset = np.median(X[neutral], axis=0)
    if normalise == "range" and peak.any():
        spread = np.percentile(np.abs(X[peak] - offset), range_quantile, axis=0)
        scale = np.maximum(spread, range_floor)
    return ActorNorm(offset=offset, scale=scale, normalise=normalise,
                     range_quantile=float(range_quantile), range_floor=float(range_floor),
                     actor=actor, n_neutral=int(neutral.sum()), n_peak=int(peak.sum()))


def actor_norm_warning(norm: ActorNorm, has_ie_takes: bool) -> str | None:
    """Why an actor's normalisation is (partly) the identity, or None when it is complete."""
    if norm.normalise == "none" or not (norm.n_neutral == 0 or
                                        (norm.normalise == "range" and norm.n_peak == 0)):
        return None
    if not has_ie_takes:
        return ("no IE take (no segmentation): this actor's coefficients are not normalised "
                "(offset 0, scale 1)")
    return (f"{norm.n_neutral} neutral and {norm.n_peak} peak frames in the IE segmentation; "
            "the missing statistic is left at its identity (offset 0, scale 1)")
