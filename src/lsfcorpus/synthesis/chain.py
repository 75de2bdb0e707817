"""The synthesis chain of one take, start to finish, for a quick look (issue 11 §5).

The workflow runs the chain as separate rules, per actor where a stage pools takes
(``workflow/rules/synthesis.smk``)::

    head frame -> stabilise -> neutral -> retarget (eq. 1) -> strengths -> solve (eqs. 2-6)
    -> quality gates

:func:`synthesise_take` runs the same stage functions on one take, the take being its own
actor: its head frame, its neutral pose (the neutral take if it is named so, else its
quietest frames), strengths cross-validated on it. Its coefficients are written as
``lsfcorpus solve`` writes them (:func:`lsfcorpus.synthesis.solve.solve_table`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus.arrays import nanmedian
from lsfcorpus.errors import InputError
from lsfcorpus.io.markermap import MarkerMap
from lsfcorpus.io.markers import Markers
from lsfcorpus.io.rig import Rig
from lsfcorpus.synthesis.gates import GateThresholds, gate_takes, take_gate_stats
from lsfcorpus.synthesis.headframe import RIGID_SPREAD_MM, HeadFrame
from lsfcorpus.synthesis.neutral import (
    NeutralReference,
    NeutralTake,
    actor_neutral,
    quietest_frames,
)
from lsfcorpus.synthesis.retarget import KERNELS, check_scale, fit_retarget
from lsfcorpus.synthesis.solve import SPARSE_MODES, SolveParams, SolveResult, solve_frames
from lsfcorpus.synthesis.stabilise import stabilise_take
from lsfcorpus.synthesis.strengths import StrengthChoice, choose_strengths

__all__ = ["STAGES", "TakeSynthesis", "synthesise_take"]

#: The stages in the order the chain runs them, with what each produces.
STAGES = (
    ("head-frame", "the rigid head markers (rigidity-checked) and their reference shape"),
    ("stabilise", "markers in the head-fixed frame, short gaps filled"),
    ("neutral", "the neutral pose (neutral take, annotated neutral or quietest frames)"),
    ("retarget", "face markers in avatar space (eq. 1, RBF fitted on the neutral pose)"),
    ("strengths", "tikhonov, l1, temporal_s by leave-markers-out cross-validation"),
    ("solve", "per-frame blendshape coefficients (eqs. 2-6, the mode's energy)"),
    ("gates", "median and p95 marker residual, invalid frames, coefficients at rest"),
)


@dataclass(frozen=True, eq=False)
class TakeSynthesis:
    """Everything the chain made of one take.

    Attributes
    ----------
    take : str
        Take name.
    rate : float
        Frame rate, Hz.
    head_frame : HeadFrame
        Rigid markers and reference shape used to stabilise.
    stabilised : ndarray, shape (n_frames, n_markers, 3)
        Mapped markers in the head-fixed frame, mm, gaps up to ``max_gap_s`` filled.
    rigid_residual_mm : ndarray, shape (n_frames,)
        Per-frame RMS residual of the rigid fit, mm.
    neutral : NeutralReference
        The neutral pose and how it was chosen.
    neutral_frames : ndarray of bool, shape (n_frames,)
        The frames the neutral pose came from (the gates' frames at rest).
    targets : ndarray, shape (n_frames, m, 3)
        Face markers in avatar space, mm (the solve's targets).
    strengths : StrengthChoice or None
        The cross-validated strengths (None for modes without them).
    params : SolveParams
        The parameters solved with.
    result : SolveResult
        Coefficients and per-frame diagnostics.
    gates : DataFrame
        One row of :data:`lsfcorpus.synthesis.gates.GATE_COLUMNS`.
    rotation : ndarray, shape (n_frames, 3, 3), optional
        The stabilisation's rotations ``R_i`` (stabilised = ``R_i @ raw + t_i``).
    """

    take: str
    rate: float
    head_frame: HeadFrame
    stabilised: np.ndarray
    rigid_residual_mm: np.ndarray
    neutral: NeutralReference
    neutral_frames: np.ndarray
    targets: np.ndarray
    strengths: StrengthChoice | None
    params: SolveParams
    result: SolveResult
    gates: pd.DataFrame
    rotation: np.ndarray | None = None

    def strengths_record(self) -> dict:
        """What a solve table records of its strengths (``lsfcorpus solve`` metadata)."""
        rec = {k: getattr(self.params, k) for k in ("tikhonov", "l1", "temporal_s")}
        c = self.strengths
        rec.update(
            chosen_by=c.chosen_by if c else "defaults",
            cv_error_mm=c.cv_error_mm if c else float("nan"),
            cv_error_temporal_mm=c.cv_error_temporal_mm if c else float("nan"),
            cv_error_min_mm=c.cv_error_min_mm if c else float("nan"),
            rule=c.rule if c else None,
            n_folds=c.n_folds if c else None,
            n_frames=c.n_frames if c else None,
        )
        return rec


def synthesise_take(
    take: Markers,
    marker_map: MarkerMap,
    rig: Rig,
    *,
    name: str | None = None,
    max_gap_s: float = 0.1,
    lowpass_hz: float = 0.0,
    filter_order: int = 4,
    n_rigid: int = 6,
    rigid_spread_mm: float = RIGID_SPREAD_MM,
    kernel: str = KERNELS[0],
    params: SolveParams | None = None,
    tikhonov: float | None = None,
    l1: float | None = None,
    temporal_s: float | None = None,
    n_folds: int = 10,
    cv_frames: int = 600,
    cv_temporal_frames: int = 1000,
    seed: int = 0,
    cv_rule: str = "min",
    gram: Callable[[np.ndarray], np.ndarray] | None = None,
    thresholds: GateThresholds | None = None,
    progress: Callable[[str], None] | None = None,
) -> TakeSynthesis:
    """Run head frame, stabilise, neutral, retarget, strengths, solve and gates on one take.

    Parameters
    ----------
    take : Markers
        The raw capture (mm, NaN where occluded); its markers must include the map's.
    marker_map : MarkerMap
        Checked against the capture and the rig by the caller
        (:func:`lsfcorpus.io.markermap.check_marker_map`).
    rig : Rig
        The avatar.
    name : str, optional
        Take name (default: the capture's file stem).
    max_gap_s, lowpass_hz, filter_order, n_rigid, rigid_spread_mm
        As for ``lsfcorpus stabilise`` (``lowpass_hz`` 0: no filter).
    kernel : str
        The retarget's RBF kernel (:data:`lsfcorpus.synthesis.retarget.KERNELS`).
    params : SolveParams, optional
        Solve mode and parameters (default ``SolveParams()``: the default mode).
    tikhonov, l1, temporal_s : float, optional
        Fixed strengths; None: cross-validated on the take (``sparse``/``temporal`` modes).
    n_folds, cv_frames, cv_temporal_frames, seed, cv_rule
        The cross-validation (:func:`lsfcorpus.synthesis.strengths.choose_strengths`).
    gram : callable, optional
        ``gram(marker_vertices) -> G`` (b, b), the thin-shell matrix; called only by modes
        that use it (``paper``, ``thinshell``).
    thresholds : GateThresholds, optional
        Gate limits (default ``GateThresholds(on_fail="flag")``: measured, never raised).
    progress : callable, optional
        Called with one line per stage.

    Returns
    -------
    TakeSynthesis

    Raises
    ------
    InputError
        No rigid markers, no neutral position for a face marker, a units mismatch, too few
        face markers to cross-validate, or a mode needing a thin-shell matrix without
        ``gram``.
    """
    say = progress or (lambda line: None)
    name = name or (Path(take.path).stem if take.path else "take")
    params = SolveParams() if params is None else params
    take = take.select(marker_map.markers)
    labels = list(take.labels)

    st = stabilise_take(take.positions, labels, marker_map.roles, take.rate,
                        max_gap_s=max_gap_s, lowpass_hz=lowpass_hz, filter_order=filter_order,
                        n_rigid=n_rigid, rigid_spread_mm=rigid_spread_mm)
    hf, pos = st.head_frame, st.positions
    for w in hf.warnings:
        say(f"warning: {w}")
    say(f"head-frame: {len(hf.rigid)} rigid markers ({hf.rigid_from}: {', '.join(hf.rigid)}), "
        f"dropped {list(hf.dropped) or 'none'}")
    say(f"stabilise: rigid residual median {st.rigid_residual_mm_median:.2f} mm, missing "
        f"{100 * st.missing_fraction_raw:.1f}% -> {100 * st.missing_fraction_filled:.1f}%")

    ref = actor_neutral([NeutralTake(name, "other", pos)], labels,
                        fix="check these markers in the capture, or remove them from the "
                            "marker map")
    neutral_frames = (np.ones(take.n_frames, dtype=bool) if ref.method == "neutral-take"
                      else quietest_frames([pos])[0])
    say(f"neutral: {ref.method}, {ref.n_frames} frames")

    face = marker_map.face()
    idx = [labels.index(lab) for lab in face.markers]
    source = ref.pose[idx]
    rest, basis = rig.neutral[face.vertices], rig.deltas[:, face.vertices, :]
    check_scale(source, rest, rig.units, rig.path, str(take.path or name))
    targets = fit_retarget(source, rest, kernel=kernel)(pos[:, idx])
    say(f"retarget: {len(idx)} face markers onto {rig.neutral.shape[0]:,} vertices")

    choice = None
    if params.mode in SPARSE_MODES:
        try:
            choice = choose_strengths(
                [targets], [take.rate], rest, basis, params, tikhonov=tikhonov, l1=l1,
                temporal_s=temporal_s, n_folds=n_folds, max_frames=cv_frames,
                temporal_frames=cv_temporal_frames, seed=seed, rule=cv_rule,
                progress=lambda line: say(f"strengths: {line}"))
        except ValueError as exc:
            raise InputError(None, "face markers", str(exc),
                             "check the marker map and the capture's gaps, or fix the strengths "
                             "(--tikhonov, --l1, --temporal-s)") from None
        tau = choice.temporal_s if params.mode == "temporal" else params.temporal_s
        params = replace(params, tikhonov=choice.tikhonov, l1=choice.l1, temporal_s=tau)
    G = gram(face.vertices) if gram is not None and params.effective_alphas[1] > 0 else None
    res = solve_frames(targets, rest, basis, G, params, rate=take.rate)
    say(f"solve: mode {params.mode}, median residual "
        f"{nanmedian(res.residual_mm):.2f} mm, "
        f"{int((~res.valid).sum())} frames invalid")

    thresholds = GateThresholds(on_fail="flag") if thresholds is None else thresholds
    stats = take_gate_stats(name, name, res.X, res.residual_mm, res.valid, neutral_frames,
                            mode=params.mode)
    gates = gate_takes([stats], thresholds)
    return TakeSynthesis(
        take=name, rate=float(take.rate), head_frame=hf, stabilised=pos,
        rigid_residual_mm=st.fit.residual_mm, neutral=ref, neutral_frames=neutral_frames,
        targets=targets, strengths=choice, params=params, result=res, gates=gates,
        rotation=st.fit.rotation,
    )
