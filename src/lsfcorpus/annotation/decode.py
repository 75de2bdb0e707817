"""Frame labels from the composite model: Viterbi path and forward-backward confidence.

Paper section 2.3: the annotation is the most probable state sequence of the composite model
(:mod:`lsfcorpus.annotation.composite`), frame by frame; a frame's label is its state's
class, the neutral classes all reading ``"neutral"``.

``confidence`` is the posterior probability, from forward-backward on the same model, of the
frame's *label*: the sum of the state posteriors over every state that reads that label (for
``"neutral"``, the states of all the ``neutral_<emotion>`` classes).

Invalid frames (any NaN coefficient) get label None, state -1 and confidence NaN. The take is
split at every run of invalid frames (and at ``lengths`` boundaries); each run of valid
frames is decoded as its own sequence, starting from the model's start probabilities, so no
label is inferred across a gap.

Features: ``annotate`` applies the feature definition stored with the model
(:meth:`~lsfcorpus.annotation.features.FeatureScaler.features`: the actor's normalisation,
temporal smoothing, then selection and standardisation), so raw coefficients decoded here
give the features the model was trained on; pass the take's ``rate`` (and the actor's
``actor`` normalisation when the model uses one).

Decoding (``composite.decoding``): ``"paper"`` is the composite's Viterbi path (eqs. 7-9);
``"duration"`` decodes the composite's label posteriors again under explicit label
durations learned from the IE takes (:mod:`lsfcorpus.annotation.durations`), so no label
run inside a take is shorter than its class's minimum duration.

With ``frame_step > 1`` each run is decoded on every ``frame_step``-th frame (the rate the
class models were trained at) and labels and confidences are held over the skipped frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lsfcorpus.annotation.composite import Composite
from lsfcorpus.annotation.durations import duration_decode, tempered
from lsfcorpus.annotation.emissions import viterbi_with_posteriors
from lsfcorpus.annotation.features import (
    ActorNorm,
    decimate,
    runs,
    undecimate,
    valid_frames,
)

#: Floor of a label posterior used as a duration-decoding score (log 1e-6 = -13.8 nats).
POSTERIOR_FLOOR = 1e-6


@dataclass
class Annotation:
    """Per-frame labels of one take.

    Attributes
    ----------
    label : (n_frames,) object
        Label per frame (an emotion or ``"neutral"``); None on invalid frames.
    state : (n_frames,) int
        Decoded state (composite state for the HMM, class index for the discriminative
        annotator); -1 on invalid frames.
    confidence : (n_frames,) float
        Posterior probability of the frame's label; NaN on invalid frames.
    class_name : (n_frames,) object
        The raw class (e.g. ``"neutral_joy"``); None on invalid frames.
    log_likelihood : float
        Sum over the decoded runs of ``log p(run)`` under the model (NaN if none).
    n_runs : int
        Number of runs of valid frames decoded.
    labels : list of str
        Column labels of ``log_posterior``.
    log_posterior : (n_frames, n_labels) float or None
        Log posterior of every label, before any temperature (NaN rows on invalid frames):
        what :func:`~lsfcorpus.annotation.durations.fit_temperature` calibrates.
    """

    label: np.ndarray
    state: np.ndarray
    confidence: np.ndarray
    class_name: np.ndarray
    log_likelihood: float
    n_runs: int
    labels: list[str] = field(default_factory=list)
    log_posterior: np.ndarray | None = None


def label_posteriors(post: np.ndarray, state_label_idx: np.ndarray, n_labels: int) -> np.ndarray:
    """Sum state posteriors per label.

    Parameters
    ----------
    post : (n_frames, n_states) float
    state_label_idx : (n_states,) int
        Label index of each state.
    n_labels : int

    Returns
    -------
    (n_frames, n_labels) float
    """
    onehot = np.zeros((state_label_idx.size, n_labels))
    onehot[np.arange(state_label_idx.size), state_label_idx] = 1.0
    return post @ onehot


def _state_of_label(
    lab: np.ndarray, st: np.ndarray, state_label_idx: np.ndarray, post: np.ndarray
) -> np.ndarray:
    """A composite state reading each frame's label: the Viterbi state where it agrees, else
    the most probable state of that label."""
    masked = np.where(state_label_idx[None, :] == lab[:, None], post, -1.0)
    best = np.argmax(masked, axis=1)
    return np.where(state_label_idx[st] == lab, st, best)


def annotate(
    composite: Composite,
    X: np.ndarray,
    *,
    lengths: Sequence[int] | None = None,
    frame_step: int | None = None,
    scaled: bool = False,
    rate: float | None = None,
    actor: ActorNorm | None = None,
    decoding: str | None = None,
    temperature: float = 1.0,
) -> Annotation:
    """Label every frame of a take with the composite model.

    Parameters
    ----------
    composite : Composite
    X : (n_frames, n_shapes) float
        Raw blendshape coefficients (``composite.scaler`` is applied), or already scaled
        features if ``scaled``. NaN rows are invalid frames.
    lengths : sequence of int, optional
        If ``X`` concatenates several takes: their lengths (no state crosses a boundary).
    frame_step : int, optional
        Decode every ``frame_step``-th frame (default ``composite.frame_step``).
    scaled : bool
        ``X`` is already in the model's feature space.
    rate : float, optional
        Frame rate of ``X`` (Hz); needed when the model's features are smoothed.
    actor : ActorNorm, optional
        The actor's normalisation; needed when the model's features use one.
    decoding : {"paper", "duration"}, optional
        Override ``composite.decoding``.
    temperature : float
        Calibration of the confidence (:func:`~lsfcorpus.annotation.durations.tempered`);
        the labels do not depend on it.

    Returns
    -------
    Annotation
    """
    X = np.asarray(X, dtype=float)
    valid = valid_frames(X)
    F = X if (scaled or composite.scaler is None) else composite.scaler.features(X, rate, actor)
    mode = composite.decoding if decoding is None else decoding
    if mode == "duration" and composite.durations is None:
        raise ValueError("this composite has no durations: decode it with decoding='paper'")
    model = composite.model
    if F.shape[1] != model.means_.shape[-1]:
        raise ValueError(f"features have {F.shape[1]} columns but the model expects "
                         f"{model.means_.shape[-1]} (pass raw coefficients with the composite's "
                         "scaler, or scaled features with scaled=True)")
    step = int(composite.frame_step if frame_step is None else frame_step)
    n = X.shape[0]
    labels_of_state = composite.state_label
    label_names, state_label_idx = np.unique(labels_of_state, return_inverse=True)
    dur = None if mode != "duration" else composite.durations.reorder(list(label_names))
    state = np.full(n, -1, dtype=np.int64)
    confidence = np.full(n, np.nan)
    log_post = np.full((n, label_names.size), np.nan)
    total_ll = 0.0
    spans = runs(valid, lengths)
    for a, b in spans:  # loop over runs of valid frames, not frames
        part = decimate(F[a:b], step)
        _, st, post, ll = viterbi_with_posteriors(model, part, blocks=composite.state_class)
        total_ll += ll
        lp = label_posteriors(post, state_label_idx, label_names.size)
        if dur is not None:
            lab, log_lp, _ = duration_decode(dur, np.log(np.maximum(lp, POSTERIOR_FLOOR)))
            st = _state_of_label(lab, st, state_label_idx, post)
        else:
            log_lp = np.log(np.maximum(lp, 1e-300))
        lp = tempered(log_lp, temperature)
        conf = lp[np.arange(st.size), state_label_idx[st]]
        log_post[a:b] = undecimate(log_lp, b - a, step)
        state[a:b] = undecimate(st, b - a, step)
        confidence[a:b] = undecimate(conf, b - a, step)
    label = np.full(n, None, dtype=object)
    class_name = np.full(n, None, dtype=object)
    ok = state >= 0
    label[ok] = labels_of_state[state[ok]]
    class_name[ok] = composite.state_class.astype(object)[state[ok]]
    return Annotation(label=label, state=state, confidence=confidence, class_name=class_name,
                      log_likelihood=float(total_ll) if spans else float("nan"),
                      n_runs=len(spans), labels=[str(v) for v in label_names],
                      log_posterior=log_post)
