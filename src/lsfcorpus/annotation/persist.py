"""Saving and loading annotation models as plain parameters (no pickle).

One ``.npz`` file per object: the parameter arrays, plus one entry ``__meta__`` holding a
JSON document (a 0-d unicode array, readable with ``allow_pickle=False``) with the object's
kind, its scalar fields, the format version and the versions of lsfcorpus, hmmlearn and
NumPy that wrote it. Files are written atomically (:mod:`lsfcorpus.io.atomic`).

Supported objects: :class:`~lsfcorpus.annotation.train.TrainResult`,
:class:`~lsfcorpus.annotation.composite.Composite`,
:class:`~lsfcorpus.annotation.features.FeatureScaler`,
:class:`~lsfcorpus.annotation.discriminative.DiscriminativeModel`,
:class:`~lsfcorpus.annotation.features.ActorNorm`, and a bare
``GMMHMM``/``FastGMMHMM`` (loaded as ``FastGMMHMM``).

``load_model(path, inference=True)`` gives every HMM back as a
:class:`~lsfcorpus.annotation.emissions.MixtureChain` instead: same parameters and decoding,
without importing hmmlearn's model classes and scikit-learn (about a second of start-up,
paid by every annotate job otherwise). Those are imported only when a training object is
saved or loaded for training.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path
from typing import Any

import hmmlearn  # the package alone (its version); hmmlearn.hmm is imported where needed
import numpy as np

import lsfcorpus
from lsfcorpus.annotation.composite import Composite
from lsfcorpus.annotation.discriminative import DiscriminativeModel
from lsfcorpus.annotation.emissions import MixtureChain
from lsfcorpus.annotation.features import ActorNorm, FeatureScaler
from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_path

FORMAT = "lsfcorpus-model"
FORMAT_VERSION = 1
_PARAMS = ("startprob_", "transmat_", "weights_", "means_", "covars_")
_HYPER = ("min_covar", "n_iter", "tol", "algorithm", "implementation", "repair",
          "exact_var_below", "chunk_size")


def _clean(x: Any) -> Any:
    """JSON-safe copy: NaN/inf as strings, numpy scalars as Python scalars."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, float | np.floating):
        v = float(x)
        return v if math.isfinite(v) else repr(v)
    return x


def _unclean_float(x: Any) -> float:
    return float(x)  # float("nan"), float("inf") parse the repr strings


def _model_to(prefix: str, model: Any, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    for name in _PARAMS:
        arrays[f"{prefix}{name}"] = np.asarray(getattr(model, name), dtype=float)
    floor = getattr(model, "covar_floor", None)
    if floor is not None:
        arrays[f"{prefix}covar_floor"] = np.asarray(floor, dtype=float)
    meta = {"n_components": int(model.n_components), "n_mix": int(model.n_mix),
            "covariance_type": model.covariance_type}
    for h in _HYPER:
        if hasattr(model, h):
            meta[h] = _clean(getattr(model, h))
    return meta


def _model_from(
    prefix: str, meta: dict[str, Any], arrays: Any, inference: bool = False
) -> Any:
    """A stored HMM as a ``FastGMMHMM``, or as a ``MixtureChain`` when ``inference``."""
    if inference:
        model = MixtureChain(
            *(np.asarray(arrays[f"{prefix}{n}"]) for n in _PARAMS),
            covariance_type=meta["covariance_type"],
            **{h: meta[h] for h in ("chunk_size", "exact_var_below") if h in meta},
        )
        if model.n_components != meta["n_components"] or model.n_mix != meta["n_mix"]:
            raise ValueError("stored model size does not match its parameter arrays")
        return model
    from lsfcorpus.annotation.gmmhmm import make_model

    kwargs = {h: meta[h] for h in _HYPER if h in meta}
    if "tol" in kwargs:
        kwargs["tol"] = _unclean_float(kwargs["tol"])
    floor_key = f"{prefix}covar_floor"
    if floor_key in arrays:
        f = np.asarray(arrays[floor_key], dtype=float)
        kwargs["covar_floor"] = float(f) if f.ndim == 0 else f
    model = make_model(*(np.asarray(arrays[f"{prefix}{n}"]) for n in _PARAMS),
                       covariance_type=meta["covariance_type"], **kwargs)
    if model.n_components != meta["n_components"] or model.n_mix != meta["n_mix"]:
        raise ValueError("stored model size does not match its parameter arrays")
    return model


def _scaler_to(prefix: str, scaler: FeatureScaler, arrays: dict[str, np.ndarray]) -> dict:
    arrays[f"{prefix}mean"] = scaler.mean
    arrays[f"{prefix}scale"] = scaler.scale
    arrays[f"{prefix}keep"] = scaler.keep.astype(bool)
    return {"standardise": bool(scaler.standardise), "min_std": float(scaler.min_std),
            "names": scaler.names, "smooth_s": float(scaler.smooth_s), **scaler.rule}


def _scaler_from(prefix: str, meta: dict[str, Any], arrays: Any) -> FeatureScaler:
    return FeatureScaler(mean=np.asarray(arrays[f"{prefix}mean"], dtype=float),
                         scale=np.asarray(arrays[f"{prefix}scale"], dtype=float),
                         keep=np.asarray(arrays[f"{prefix}keep"], dtype=bool),
                         standardise=bool(meta["standardise"]), min_std=float(meta["min_std"]),
                         names=meta.get("names"), smooth_s=float(meta.get("smooth_s", 0.0)),
                         normalise=str(meta.get("normalise", "none")),
                         range_quantile=float(meta.get("range_quantile", 95.0)),
                         range_floor=float(meta.get("range_floor", 0.05)))


def _durations_to(obj: Any) -> dict[str, Any] | None:
    d = getattr(obj, "durations", None)
    return None if d is None else d.to_dict()


def _durations_from(meta: dict[str, Any]) -> Any:
    from lsfcorpus.annotation.durations import DurationModel

    d = meta.get("durations")
    return None if d is None else DurationModel.from_dict(d)


def _encode(obj: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any]
    if isinstance(obj, Composite):
        meta = {
            "kind": "composite",
            "model": _model_to("model/", obj.model, arrays),
            "state_class": [str(s) for s in obj.state_class],
            "classes": list(obj.classes), "prob_out": float(obj.prob_out),
            "frame_step": int(obj.frame_step), "padded": dict(obj.padded),
            "scaler": None if obj.scaler is None else _scaler_to("scaler/", obj.scaler, arrays),
            "decoding": obj.decoding, "durations": _durations_to(obj),
        }
    elif isinstance(obj, FeatureScaler):
        meta = {"kind": "feature_scaler", "scaler": _scaler_to("scaler/", obj, arrays)}
    elif isinstance(obj, DiscriminativeModel):
        arrays["coef"] = obj.coef
        arrays["intercept"] = obj.intercept
        arrays["log_prior"] = obj.log_prior
        meta = {"kind": "discriminative", "classes": list(obj.classes),
                "prob_out": float(obj.prob_out), "method": obj.method,
                "frame_step": int(obj.frame_step), "n_train": dict(obj.n_train),
                "scaler": _scaler_to("scaler/", obj.scaler, arrays),
                "decoding": obj.decoding, "durations": _durations_to(obj)}
    elif isinstance(obj, ActorNorm):
        arrays["offset"] = obj.offset
        arrays["scale"] = obj.scale
        meta = {"kind": "actor_norm", **obj.rule, "actor": obj.actor,
                "n_neutral": int(obj.n_neutral), "n_peak": int(obj.n_peak)}
    else:
        # Only training objects need hmmlearn's model classes and scikit-learn (about a
        # second of start-up): the features and actor-norm jobs save without them.
        from hmmlearn.hmm import GMMHMM

        from lsfcorpus.annotation.train import TrainResult

        if isinstance(obj, TrainResult):
            meta = {
                "kind": "train_result",
                "model": _model_to("model/", obj.model, arrays),
                "log_likelihood": obj.log_likelihood, "converged": bool(obj.converged),
                "history": list(obj.history), "seed": int(obj.seed),
                "warnings": list(obj.warnings), "fallback": obj.fallback,
                "status": obj.status, "class_name": obj.class_name,
                "n_frames": int(obj.n_frames), "n_states": int(obj.n_states),
                "n_mix": int(obj.n_mix), "repairs": dict(obj.repairs),
                "attempts": list(obj.attempts), "selection": obj.selection, "bic": obj.bic,
            }
        elif isinstance(obj, GMMHMM):
            meta = {"kind": "gmmhmm", "model": _model_to("model/", obj, arrays)}
        else:
            raise TypeError(f"cannot save a {type(obj).__name__}; supported: TrainResult, "
                            "Composite, FeatureScaler, DiscriminativeModel, ActorNorm, "
                            "GMMHMM")
    meta.update(format=FORMAT, format_version=FORMAT_VERSION,
                lsfcorpus_version=lsfcorpus.__version__, hmmlearn_version=hmmlearn.__version__,
                numpy_version=np.__version__)
    return _clean(meta), arrays


def save_model(path: str | Path, obj: Any) -> Path:
    """Save an annotation model to ``path`` (``.npz``; written atomically).

    Parameters
    ----------
    path : path
        Target file (conventionally ending in ``.npz``).
    obj : TrainResult, Composite, FeatureScaler, DiscriminativeModel or GMMHMM

    Returns
    -------
    Path
    """
    meta, arrays = _encode(obj)
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, __meta__=np.array(json.dumps(meta)), **arrays)
    return path


def load_model(path: str | Path, *, inference: bool = False) -> Any:
    """Load an object written by :func:`save_model`.

    Parameters
    ----------
    path : path
    inference : bool
        Give HMMs back as :class:`~lsfcorpus.annotation.emissions.MixtureChain` (decoding
        only, fast to import) instead of ``FastGMMHMM`` (which can be trained further).

    Returns
    -------
    TrainResult, Composite, FeatureScaler, DiscriminativeModel, FastGMMHMM or MixtureChain

    Raises
    ------
    InputError
        Missing file, not an lsfcorpus model file, or a newer format version.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "model file not found",
                         "run the training stage that writes it, or check the path")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(path, None, f"not a readable .npz model file ({exc})",
                         "delete it and re-run the stage that writes it") from exc
    if "__meta__" not in arrays:
        raise InputError(path, "__meta__", "no lsfcorpus metadata in this .npz",
                         "save models with lsfcorpus.annotation.persist.save_model")
    meta = json.loads(str(arrays.pop("__meta__")))
    if meta.get("format") != FORMAT:
        raise InputError(path, "format", f"unknown format {meta.get('format')!r}",
                         "save models with lsfcorpus.annotation.persist.save_model")
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise InputError(path, "format_version",
                         f"written by a newer lsfcorpus (format {meta['format_version']}, "
                         f"this one reads {FORMAT_VERSION})", "upgrade lsfcorpus or retrain")
    kind = meta.get("kind")
    if kind == "train_result":
        from lsfcorpus.annotation.train import TrainResult

        return TrainResult(
            model=_model_from("model/", meta["model"], arrays, inference),
            log_likelihood=_unclean_float(meta["log_likelihood"]),
            converged=bool(meta["converged"]),
            history=[_unclean_float(h) for h in meta["history"]],
            seed=int(meta["seed"]), warnings=list(meta["warnings"]),
            fallback=meta["fallback"], status=meta["status"], class_name=meta["class_name"],
            n_frames=int(meta["n_frames"]), n_states=int(meta["n_states"]),
            n_mix=int(meta["n_mix"]), repairs=dict(meta["repairs"]),
            attempts=[{**a, "log_likelihood": _unclean_float(a["log_likelihood"])}
                      for a in meta["attempts"]],
            selection=meta["selection"],
            bic=_unclean_float(meta["bic"]),
        )
    if kind == "composite":
        sc = meta["scaler"]
        return Composite(
            model=_model_from("model/", meta["model"], arrays, inference),
            state_class=np.asarray(meta["state_class"], dtype=str),
            classes=list(meta["classes"]), prob_out=float(meta["prob_out"]),
            scaler=None if sc is None else _scaler_from("scaler/", sc, arrays),
            frame_step=int(meta["frame_step"]), padded=dict(meta["padded"]),
            decoding=meta.get("decoding", "paper"), durations=_durations_from(meta),
        )
    if kind == "feature_scaler":
        return _scaler_from("scaler/", meta["scaler"], arrays)
    if kind == "discriminative":
        return DiscriminativeModel(
            classes=list(meta["classes"]), coef=np.asarray(arrays["coef"], dtype=float),
            intercept=np.asarray(arrays["intercept"], dtype=float),
            log_prior=np.asarray(arrays["log_prior"], dtype=float),
            scaler=_scaler_from("scaler/", meta["scaler"], arrays),
            prob_out=float(meta["prob_out"]), method=meta["method"],
            frame_step=int(meta["frame_step"]), n_train=dict(meta["n_train"]),
            decoding=meta.get("decoding", "paper"), durations=_durations_from(meta),
        )
    if kind == "actor_norm":
        return ActorNorm(offset=np.asarray(arrays["offset"], dtype=float),
                         scale=np.asarray(arrays["scale"], dtype=float),
                         normalise=meta["normalise"],
                         range_quantile=float(meta["range_quantile"]),
                         range_floor=float(meta["range_floor"]), actor=meta.get("actor"),
                         n_neutral=int(meta["n_neutral"]), n_peak=int(meta["n_peak"]))
    if kind == "gmmhmm":
        return _model_from("model/", meta["model"], arrays, inference)
    raise InputError(path, "kind", f"unknown model kind {kind!r}",
                     "save models with lsfcorpus.annotation.persist.save_model")


def model_set_info(
    folder: str | Path, name: str, takes: list[str], rate_hz: float | None, emotions: list[str]
) -> dict[str, Any]:
    """The provenance stored beside a model set (``model_set.json``): what trained it (the
    training takes ``actor/take``, their frame rate, the emotions), its feature definition
    and the package versions, so another study can label with it (config ``models_from``)
    and say where its labels came from. The corpus version of the training study is not
    known yet when the models are written: that study's MANIFEST.json lists this file."""
    from lsfcorpus.io.modelset import INFO, npz_meta

    comp = npz_meta(Path(folder) / "composite.npz")
    scaler = comp.get("scaler") or {}
    return {
        "format": "lsfcorpus-model-set",
        "format_version": 1,
        "file": INFO,
        "model_set": name,
        "emotions": list(emotions),
        "classes": list(comp["classes"]),
        "actors": sorted({t.split("/")[0] for t in takes}),
        "training_takes": sorted(takes),
        "rate_hz": rate_hz,
        "feature_definition": {k: scaler.get(k) for k in
                               ("normalise", "range_quantile", "range_floor", "smooth_s",
                                "standardise")},
        "decoding": comp.get("decoding"),
        "lsfcorpus_version": lsfcorpus.__version__,
        "hmmlearn_version": hmmlearn.__version__,
        "numpy_version": np.__version__,
    }
