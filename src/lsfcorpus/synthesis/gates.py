"""Quality gates after the solve (issue 10 §5): never silent garbage.

Per take: median and p95 marker residual (mm, avatar space), fraction of frames invalid and
the mean coefficient sum on the actor's neutral frames. :func:`gate_takes` compares them with
:class:`GateThresholds` (absolute, and relative to the actor's other takes) and names, for a
take that fails, the gates it failed and their most likely cause. Whether a failure stops the
workflow or only flags the take is the caller's choice (``on_fail``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lsfcorpus.config import default
from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.metrics import rest_coef_sum

__all__ = [
    "GATE_COLUMNS",
    "GateThresholds",
    "failure_message",
    "failure_summary",
    "gate_takes",
    "take_gate_stats",
]

ON_FAIL = ("stop", "flag")

#: Columns of the gate table, in order.
GATE_COLUMNS = [
    "actor",
    "take",
    "mode",
    "n_frames",
    "n_valid",
    "median_residual_mm",
    "p95_residual_mm",
    "invalid_fraction",
    "n_neutral_frames",
    "neutral_coef_sum",
    "neutral_coef_mean",
    "actor_median_residual_mm",
    "passed",
    "quality_flag",
    "cause",
]


@dataclass(frozen=True)
class GateThresholds:
    """Limits a take must stay within; ``None`` switches a gate off.

    ``median_residual_mm``: absolute limit on the take's median marker residual.
    ``actor_median_factor``: the take's median may not exceed this many times the median of
    the actor's other takes (nor ``relative_floor_mm``, below which differences are marker
    noise). ``p95_residual_mm``, ``max_invalid_fraction``: limits on the 95th percentile
    residual and on the fraction of unsolved frames. ``max_neutral_coef_mean``: limit on the
    mean coefficient per shape over the actor's neutral frames. Defaults: the schema's
    ``quality_gates``.
    """

    median_residual_mm: float | None = default("quality_gates.median_residual_mm")
    actor_median_factor: float | None = default("quality_gates.actor_median_factor")
    relative_floor_mm: float = default("quality_gates.relative_floor_mm")
    p95_residual_mm: float | None = default("quality_gates.p95_residual_mm")
    max_invalid_fraction: float | None = default("quality_gates.max_invalid_fraction")
    max_neutral_coef_mean: float | None = default("quality_gates.max_neutral_coef_mean")
    on_fail: str = default("quality_gates.on_fail")

    def __post_init__(self) -> None:
        if self.on_fail not in ON_FAIL:
            raise InputError(
                None,
                "quality_gates.on_fail",
                f"'{self.on_fail}' is not one of {list(ON_FAIL)}",
                "use 'stop' (fail the workflow) or 'flag' (keep going, flag the take)",
            )


def take_gate_stats(
    actor: str,
    take: str,
    X: np.ndarray,
    residual_mm: np.ndarray,
    valid: np.ndarray,
    neutral: np.ndarray | None,
    mode: str = "",
) -> dict[str, float | int | str]:
    """The gate numbers of one solved take.

    Parameters
    ----------
    X : ndarray, shape (n_frames, b)
        Solved coefficients.
    residual_mm : ndarray, shape (n_frames,)
        Per-frame marker residual (the solve table's ``marker_rmse_mm``).
    valid : ndarray of bool, shape (n_frames,)
        Frames the solver solved.
    neutral : ndarray of bool, shape (n_frames,), or None
        The actor's neutral frames in this take (manual label ``neutral``, or every frame of
        the neutral take); None when unknown.
    """
    X = np.asarray(X, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(X).all(axis=1)
    res = np.asarray(residual_mm, dtype=np.float64)[valid]
    res = res[np.isfinite(res)]
    n = len(X)
    rows = None if neutral is None else np.asarray(neutral, dtype=bool) & valid
    total = rest_coef_sum(X, rows)
    return {
        "actor": actor,
        "take": take,
        "mode": mode,
        "n_frames": int(n),
        "n_valid": int(valid.sum()),
        "median_residual_mm": float(np.median(res)) if res.size else float("nan"),
        "p95_residual_mm": float(np.percentile(res, 95)) if res.size else float("nan"),
        "invalid_fraction": float(1.0 - valid.mean()) if n else 1.0,
        "n_neutral_frames": 0 if rows is None else int(rows.sum()),
        "neutral_coef_sum": total,
        "neutral_coef_mean": total / X.shape[1] if X.shape[1] else float("nan"),
    }


def _over(value: float, limit: float | None) -> bool:
    """True when a gate is on and the value exceeds it (an unknown value never passes a
    residual or invalid gate: a take with no solved frame is garbage)."""
    return limit is not None and (not np.isfinite(value) or value > limit)


def _others_median(medians: np.ndarray) -> np.ndarray:
    """For each take, the median of the actor's *other* takes' medians (NaN if it has none):
    with two or three takes the plain median would include the bad take itself."""
    out = np.full(len(medians), np.nan)
    for i in range(len(medians)):
        rest = np.delete(medians, i)
        rest = rest[np.isfinite(rest)]
        if rest.size:
            out[i] = np.median(rest)
    return out


def gate_takes(stats: pd.DataFrame | Sequence[dict], thresholds: GateThresholds) -> pd.DataFrame:
    """Apply the gates to per-take stats (rows of :func:`take_gate_stats`).

    Returns the table with ``actor_median_residual_mm`` (median of the actor's other takes),
    ``passed``, ``quality_flag`` (failed gate names joined by ``;``, empty when passed) and
    ``cause`` (the likely cause of a failure, empty when passed), columns
    :data:`GATE_COLUMNS`.
    """
    df = pd.DataFrame(list(stats) if not isinstance(stats, pd.DataFrame) else stats).copy()
    if df.empty:
        return pd.DataFrame(columns=GATE_COLUMNS)
    t = thresholds
    df["actor_median_residual_mm"] = np.nan
    for _, idx in df.groupby("actor", sort=False).groups.items():
        med = df.loc[idx, "median_residual_mm"].to_numpy(float)
        df.loc[idx, "actor_median_residual_mm"] = _others_median(med)
    flags, causes = [], []
    for row in df.itertuples(index=False):
        failed: list[str] = []
        if _over(row.invalid_fraction, t.max_invalid_fraction):
            failed.append("invalid_fraction")
        if _over(row.median_residual_mm, t.median_residual_mm):
            failed.append("median_residual_mm")
        ref = row.actor_median_residual_mm
        if (
            t.actor_median_factor is not None
            and np.isfinite(ref)
            and row.median_residual_mm > t.actor_median_factor * max(ref, t.relative_floor_mm)
        ):
            failed.append("actor_median_factor")
        if _over(row.p95_residual_mm, t.p95_residual_mm):
            failed.append("p95_residual_mm")
        if t.max_neutral_coef_mean is not None and row.neutral_coef_mean > t.max_neutral_coef_mean:
            failed.append("max_neutral_coef_mean")
        flags.append(";".join(failed))
        causes.append(_likely_cause(failed, row, df, t) if failed else "")
    df["quality_flag"] = flags
    df["passed"] = [not f for f in flags]
    df["cause"] = causes
    return df[GATE_COLUMNS].reset_index(drop=True)


def _likely_cause(failed: list[str], row, df: pd.DataFrame, t: GateThresholds) -> str:
    """The most likely reason a take failed, from which gates failed and how its actor's
    other takes fare."""
    if failed[0] == "invalid_fraction":
        return (
            "too few face markers visible in most frames: check that the marker map's labels "
            "are the capture's, and the capture's occlusions (solve.min_visible sets the limit)"
        )
    if "median_residual_mm" in failed or "actor_median_factor" in failed:
        others = df[(df.actor == row.actor) & (df.take != row.take)]["median_residual_mm"]
        limit = t.median_residual_mm if t.median_residual_mm is not None else np.inf
        if len(others) and (others.to_numpy(float) > limit).all():
            return (
                "every take of this actor is off, so the cause is shared: the units (capture "
                "units, rig_units), the marker map's vertices, or the head frame (without head "
                "markers each take is stabilised on its own rigid set; give the map head markers)"
            )
        if len(others):
            return (
                "this take alone is off: its head stabilisation (head markers that slid or "
                "moved with the face: see its stabilise log's rigid residual) or markers "
                "swapped or relabelled in this capture"
            )
        return (
            "check the head frame (head markers, stabilise log), the marker map's vertices "
            "and the units (capture units, rig_units)"
        )
    if "p95_residual_mm" in failed:
        return (
            "some frames fit badly: marker swaps or spikes in the capture, or head markers "
            "that move with the face in those frames (stabilise log)"
        )
    return (
        "the face does not rest on its neutral frames: check the actor's neutral pose (neutral "
        "take or neutral annotations, results/neutral/<actor>.json) and the solve mode (the "
        "paper's bounds energy pushes coefficients off 0)"
    )


_WHAT = {
    "invalid_fraction": ("fraction of frames invalid", "max_invalid_fraction", ""),
    "median_residual_mm": ("median marker residual", "median_residual_mm", " mm"),
    "actor_median_factor": ("median marker residual", "actor_median_factor", " mm"),
    "p95_residual_mm": ("p95 marker residual", "p95_residual_mm", " mm"),
    "max_neutral_coef_mean": (
        "mean coefficient per shape on neutral frames",
        "max_neutral_coef_mean",
        "",
    ),
}


def failure_message(row: pd.Series | dict, thresholds: GateThresholds) -> str:
    """One line naming the take, its first failed gate with number and threshold, the other
    failed gates and the likely cause."""
    row = dict(row)
    names = [n for n in str(row["quality_flag"]).split(";") if n]
    parts = []
    for name in names:
        what, key, unit = _WHAT[name]
        value = {
            "invalid_fraction": row["invalid_fraction"],
            "max_neutral_coef_mean": row["neutral_coef_mean"],
            "p95_residual_mm": row["p95_residual_mm"],
        }.get(name, row["median_residual_mm"])
        if name == "actor_median_factor":
            ref = max(row["actor_median_residual_mm"], thresholds.relative_floor_mm)
            limit = f"{thresholds.actor_median_factor:g} x {ref:.2f} mm (the actor's other takes)"
            if "median_residual_mm" in names:  # same number: say it once
                parts[-1] += f" and > {limit} (quality_gates.{key})"
                continue
        else:
            limit = f"{getattr(thresholds, key):g}{unit}"
        parts.append(f"{what} {value:.3g}{unit} > {limit} (quality_gates.{key})")
    return f"{row['actor']}/{row['take']}: {'; '.join(parts)}; likely cause: {row['cause']}"


def failure_summary(table: pd.DataFrame, thresholds: GateThresholds) -> tuple[list[str], str]:
    """The failing rows' messages, and the one line a ``stop`` gate raises with: the first
    failing take's message and the other failing takes named."""
    failed = table[~table["passed"]]
    messages = [failure_message(row, thresholds) for _, row in failed.iterrows()]
    if not messages:
        return messages, ""
    more = (
        f" ({len(failed) - 1} more failing: "
        + ", ".join(f"{a}/{t}" for a, t in failed[["actor", "take"]].to_numpy()[1:])
        + ")"
        if len(failed) > 1
        else ""
    )
    return messages, messages[0] + more
