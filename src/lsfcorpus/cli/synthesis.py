"""Synthesis stages: demo, head-frame, stabilise, neutral, thinshell, retarget, solve, quality,
map-markers."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lsfcorpus.cli import add_config_arg, cache_dir, naming, progress, rig_args
from lsfcorpus.config import default, key_schema
from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_path, atomic_write_text


def register(sub: argparse._SubParsersAction) -> None:
    """Add the synthesis sub-commands, one small function each (options that the workflow fills
    from the config take their defaults from the schema: :func:`lsfcorpus.cli.add_config_arg`)."""
    _add_demo(sub)
    _add_stabilise(sub)
    _add_head_frame(sub)
    _add_neutral(sub)
    _add_thinshell(sub)
    _add_retarget(sub)
    _add_solve(sub)
    _add_strengths(sub)
    _add_quality(sub)
    _add_gate(sub)
    _add_quality_table(sub)
    _add_synthesise(sub)
    _add_map_markers(sub)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    """The ``demo`` command."""
    p = sub.add_parser("demo", help="write the built-in demo rig, captures and marker map")
    p.add_argument(
        "--config", default=None, help="config whose seed, emotions and demo block to use"
    )
    p.add_argument("--out", default=None, help="folder to write (default: the config's demo.out)")
    p.add_argument("--force", action="store_true", help="rewrite even when the folder exists")
    p.set_defaults(func=cmd_demo)


def _add_stabilise(sub: argparse._SubParsersAction) -> None:
    """The ``stabilise`` command."""
    p = sub.add_parser("stabilise", help="read a take, remove rigid head motion, fill short gaps")
    p.add_argument("capture", help="marker file (.c3d, .trc or .csv)")
    p.add_argument("--marker-map", required=True,
                   help="marker map CSV (marker,vertex,role; lsfcorpus map-markers)")
    p.add_argument("--out", required=True,
                   help="stabilised take table to write (Parquet, mm, with the rigid transform "
                        "per frame)")
    _stabilise_args(p)
    p.add_argument(
        "--head-frame",
        default=None,
        help="the actor's head-frame JSON (from 'head-frame'); default: this take's own",
    )
    add_config_arg(p, "--csv-units", "markers.csv_units",
                   help="length unit of plain CSV marker files (mm, cm, m; C3D and TRC carry "
                        "their own; default: %(default)s)")
    p.set_defaults(func=cmd_stabilise)


def _add_head_frame(sub: argparse._SubParsersAction) -> None:
    """The ``head-frame`` command."""
    p = sub.add_parser(
        "head-frame", help="one rigid marker set and reference shape for all takes of an actor"
    )
    p.add_argument("captures", nargs="+", help="marker files of every take of one actor")
    p.add_argument("--marker-map", required=True,
                   help="marker map CSV (marker,vertex,role; lsfcorpus map-markers)")
    add_config_arg(p, "--n-rigid", "stabilise.n_rigid", type=int,
                   help="markers chosen when there are < 3 head markers")
    _rigid_spread_arg(p)
    add_config_arg(p, "--max-frames", "stabilise.head_frame_frames", type=int,
                   help="frames used per take")
    add_config_arg(p, "--csv-units", "markers.csv_units",
                   help="length unit of plain CSV marker files (mm, cm, m; C3D and TRC carry "
                        "their own; default: %(default)s)")
    p.add_argument("--out", required=True, help="head-frame JSON to write")
    p.set_defaults(func=cmd_head_frame)


def _add_neutral(sub: argparse._SubParsersAction) -> None:
    """The ``neutral`` command."""
    p = sub.add_parser("neutral", help="choose an actor's neutral reference pose")
    p.add_argument("takes", nargs="+", help="stabilised take tables of one actor")
    p.add_argument("--specs", nargs="+", required=True, help="take:type:annotation per table")
    add_config_arg(p, "--neutral-take", "neutral.take",
                   help="stem of a take recorded as neutral; used when the actor has it (default: "
                        "%(default)s)")
    add_config_arg(p, "--quiet-fraction", "neutral.quiet_fraction", type=float,
                   help="fraction of the quietest IE frames whose median is the neutral pose when "
                        "there is no neutral take or neutral annotation (default: %(default)s)")
    add_config_arg(p, "--tier", "annotation_tier",
                   help="tier of the manual annotation that holds the emotion labels (default: "
                        "%(default)s)")
    p.add_argument(
        "--labels", nargs="+", default=None, help="allowed manual labels (checked when given)"
    )
    p.add_argument("--out", required=True,
                   help="neutral pose JSON to write (pose_mm per marker, and how it was chosen)")
    p.set_defaults(func=cmd_neutral)


def _add_thinshell(sub: argparse._SubParsersAction) -> None:
    """The ``thinshell`` command."""
    p = sub.add_parser("thinshell", help="precompute the thin-shell Gram matrix G (eq. 5)")
    rig_args(p)
    p.add_argument("--marker-map", required=True,
                   help="marker map CSV (marker,vertex,role; lsfcorpus map-markers)")
    add_config_arg(p, "--k-s", "solve.k_s", type=float,
                   help="stretching stiffness k_s in A = -k_s L + k_b L^2 (default: %(default)s)")
    add_config_arg(p, "--k-b", "solve.k_b", type=float,
                   help="bending stiffness k_b in A = -k_s L + k_b L^2 (default: %(default)s)")
    p.add_argument("--out", required=True,
                   help="Gram matrix G to write (.npz, with the marker vertices, shape names, k_s "
                        "and k_b)")
    p.set_defaults(func=cmd_thinshell)


def _add_retarget(sub: argparse._SubParsersAction) -> None:
    """The ``retarget`` command."""
    p = sub.add_parser("retarget", help="map stabilised markers onto the avatar (eq. 1)")
    p.add_argument("stabilised", help="stabilised take table (lsfcorpus stabilise)")
    p.add_argument("--neutral", required=True,
                   help="the actor's neutral pose JSON (lsfcorpus neutral)")
    rig_args(p)
    p.add_argument("--marker-map", required=True,
                   help="marker map CSV (marker,vertex,role; lsfcorpus map-markers)")
    _kernel_arg(p)
    p.add_argument("--out", required=True,
                   help="retargeted take table to write (Parquet: face markers in avatar space, "
                        "mm)")
    p.set_defaults(func=cmd_retarget)


def _kernel_arg(p: argparse.ArgumentParser) -> None:
    add_config_arg(p, "--kernel", "retarget.kernel",
                   choices=key_schema("retarget.kernel")["enum"],
                   help="RBF kernel of the retarget: cubic (r^3, eq. 1 as written) or "
                        "thin_plate_spline (r^2 log r) (default: %(default)s)")


def _add_solve(sub: argparse._SubParsersAction) -> None:
    """The ``solve`` command."""
    p = sub.add_parser("solve", help="solve per-frame blendshape coefficients (eqs. 2-6)")
    _solve_input_args(p)
    p.add_argument("--mode", default=None, choices=SOLVE_MODES,
                   help=f"solve mode (default: the schema's solve.mode, {_SOLVE_MODE!r}); "
                        "'both' is the former name of 'paper'")
    _solve_args(p)
    p.add_argument("--strengths", default=None,
                   help="the actor's strengths JSON (lsfcorpus strengths): its tikhonov, l1 "
                        "and temporal_s are used unless given here")
    p.add_argument("--out", required=True,
                   help="coefficient table to write (Parquet: one bs_<shape> column per "
                        "blendshape, residual and validity per frame)")
    p.set_defaults(func=cmd_solve)


def _add_strengths(sub: argparse._SubParsersAction) -> None:
    """The ``strengths`` command."""
    p = sub.add_parser("strengths",
                       help="choose the solve strengths of one actor by leave-markers-out "
                            "cross-validation")
    p.add_argument("retargeted", nargs="+", help="the actor's retargeted take tables")
    rig_args(p)
    p.add_argument("--marker-map", required=True,
                   help="marker map CSV (marker,vertex,role; lsfcorpus map-markers)")
    p.add_argument("--mode", default=None, choices=SOLVE_MODES,
                   help="solve mode; temporal_s is cross-validated only for 'temporal'")
    _solve_args(p)
    add_config_arg(p, "--folds", "solve.cv_folds", type=int, help="marker (and frame) folds")
    _cv_rule_arg(p)
    add_config_arg(p, "--frames", "solve.cv_frames", type=int,
                   help="frames of the per-frame search (a regular subsample of the takes)")
    add_config_arg(p, "--temporal-frames", "solve.cv_temporal_frames", type=int,
                   help="consecutive frames of the temporal_s search")
    add_config_arg(p, "--seed", "seed", type=int, help="seed of the marker folds")
    p.add_argument("--out", required=True, help="strengths JSON to write")
    p.set_defaults(func=cmd_strengths)


def _cv_rule_arg(p: argparse.ArgumentParser) -> None:
    # The schema's enum (equal to strengths.CV_RULES, tests/test_defaults.py): no numerical
    # import while the parser is built.
    add_config_arg(p, "--cv-rule", "solve.cv_rule", choices=key_schema("solve.cv_rule")["enum"],
                   help="how the strengths search picks tikhonov and l1: min, the lowest "
                        "held-out error; one_se, the sparsest within one standard error of it "
                        "(default: %(default)s)")


def _add_quality(sub: argparse._SubParsersAction) -> None:
    """The ``quality`` command."""
    p = sub.add_parser("quality", help="solve one take in every mode and measure each")
    _solve_input_args(p)
    p.add_argument("--truth", default=None, help="ground-truth table (demo takes)")
    p.add_argument(
        "--solve",
        default=None,
        help="the take's production solve table: its mode is the default row, its parameters "
        "(strengths included) are shared by every mode, its cross-validated error is reported",
    )
    p.add_argument("--mode", default=None, help="default mode when --solve is not given")
    p.add_argument("--stabilised", default=None,
                   help="the take's stabilised table and (--neutral-pose) its actor's neutral "
                        "pose: with both, the take is also retargeted with the other kernel "
                        "than the retargeted table's and solved in the default mode (one more "
                        "row)")
    p.add_argument("--neutral-pose", default=None, help="the actor's neutral pose JSON")
    add_config_arg(p, "--window-s", "quality.window_s", type=_seconds_or_all,
                   help="seconds of consecutive frames compared around the take's most "
                        "expressive and around its quietest frame, or 'all' for every frame "
                        "(default: %(default)s)")
    _neutral_args(p)
    _solve_args(p)
    p.add_argument("--out", required=True,
                   help="quality table to write (CSV, one row per solve mode)")
    p.add_argument("--peak-out", required=True,
                   help="JSON to write with the take's most expressive frame solved in every mode "
                        "(the figure of quality-table)")
    p.add_argument("--markers-out", default=None,
                   help="CSV to write with each marker's residual in the default mode (median "
                        "and p95 mm, fraction of frames seen, rest position): where the "
                        "residual comes from")
    p.set_defaults(func=cmd_quality)


def _add_gate(sub: argparse._SubParsersAction) -> None:
    """The ``gate`` command."""
    p = sub.add_parser("gate", help="quality gates of an actor's solved takes (stop or flag)")
    p.add_argument("coefficients", nargs="+", help="solve tables of one actor's takes")
    p.add_argument("--specs", nargs="+", required=True, help="take:type:annotation per table")
    p.add_argument("--actor", default=None, help="actor name (default: the tables' folder)")
    add_config_arg(p, "--neutral-take", "neutral.take",
                   help="stem of the actor's neutral take: all its frames are neutral frames "
                        "(default: %(default)s)")
    add_config_arg(p, "--tier", "annotation_tier",
                   help="tier of the manual annotation that holds the emotion labels (default: "
                        "%(default)s)")
    p.add_argument("--labels", nargs="+", default=None, help="allowed manual labels")
    for name, what in _GATE_OPTIONS.items():
        p.add_argument(
            f"--{name.replace('_', '-')}", type=_limit, default=argparse.SUPPRESS,
            help=f"{what} ('off' disables; default: the GateThresholds value)",
        )
    add_config_arg(p, "--on-fail", "quality_gates.on_fail", choices=["stop", "flag"],
                   help="stop: exit 2 naming the first failing take; flag: write the gate table "
                        "with the failing takes flagged (default: %(default)s)")
    p.add_argument("--out", required=True, help="gate table (CSV)")
    p.set_defaults(func=cmd_gate)


def _add_quality_table(sub: argparse._SubParsersAction) -> None:
    """The ``quality-table`` command."""
    p = sub.add_parser("quality-table", help="gather per-take quality and render the mode figure")
    p.add_argument("tables", nargs="+", help="per-take quality tables (lsfcorpus quality --out)")
    p.add_argument("--peaks", nargs="+", required=True,
                   help="their peak-frame JSON files (lsfcorpus quality --peak-out)")
    rig_args(p)
    p.add_argument("--out", required=True, help="table of every take's quality to write (CSV)")
    p.add_argument("--figure", required=True,
                   help="solve-mode figure to write (PNG): the most expressive IE peak frame in "
                        "every mode")
    p.add_argument("--markers", nargs="*", default=[],
                   help="per-take marker residual tables (lsfcorpus quality --markers-out)")
    p.add_argument("--markers-out", default=None,
                   help="table of every take's marker residuals to write (CSV; with --markers)")
    p.set_defaults(func=cmd_quality_table)


def _add_synthesise(sub: argparse._SubParsersAction) -> None:
    """The ``synthesise`` command."""
    p = sub.add_parser(
        "synthesise",
        help="one take through the whole synthesis chain, for a quick look: coefficients, "
        ".glb, ARKit CSV and a contact sheet",
    )
    p.add_argument("capture", help="marker file of the take (.c3d, .trc or .csv)")
    rig_args(p)
    p.add_argument("--marker-map", required=True, help="marker map CSV (lsfcorpus map-markers)")
    p.add_argument("--out", required=True, help="folder to write <take>.parquet, .glb, "
                   ".arkit.csv and .contact.png into")
    add_config_arg(p, "--csv-units", "markers.csv_units",
                   help="length unit of plain CSV marker files (mm, cm, m; C3D and TRC carry "
                        "their own; default: %(default)s)")
    _stabilise_args(p)
    _kernel_arg(p)
    p.add_argument("--mode", default=None, choices=SOLVE_MODES,
                   help=f"solve mode (default: the schema's solve.mode, {_SOLVE_MODE!r})")
    _solve_args(p)
    # A quick look: half the workflow's strengths search (README, "One take, quickly");
    # the temporal_s search dominates the run time.
    p.add_argument("--folds", type=int, default=max(2, default("solve.cv_folds") // 2),
                   help="marker folds of the strengths search (default: half the schema's "
                        "solve.cv_folds, %(default)s)")
    _cv_rule_arg(p)
    add_config_arg(p, "--frames", "solve.cv_frames", type=int,
                   help="frames of the per-frame search (default: %(default)s)")
    p.add_argument("--temporal-frames", type=int, default=default("solve.cv_temporal_frames") // 2,
                   help="consecutive frames of the temporal_s search (default: half the "
                        "schema's solve.cv_temporal_frames, %(default)s)")
    add_config_arg(p, "--seed", "seed", type=int, help="seed of the marker folds")
    add_config_arg(p, "--k-s", "solve.k_s", type=float, help="thin-shell stretching (paper modes)")
    add_config_arg(p, "--k-b", "solve.k_b", type=float, help="thin-shell bending (paper modes)")
    for name, what in _GATE_OPTIONS.items():
        p.add_argument(
            f"--{name.replace('_', '-')}", type=_limit, default=argparse.SUPPRESS,
            help=f"{what} ('off' disables; default: the GateThresholds value)",
        )
    p.add_argument("--contact-frames", type=int, default=6,
                   help="frames on the contact sheet (0: no sheet)")
    p.set_defaults(func=cmd_synthesise)


def _add_map_markers(sub: argparse._SubParsersAction) -> None:
    """The ``map-markers`` command."""
    p = sub.add_parser("map-markers", help="propose a marker map for a capture and a rig")
    p.add_argument("capture", help="marker file of one take of the actor (.c3d, .trc or .csv)")
    rig_args(p)
    p.add_argument(
        "--frame",
        type=int,
        default=None,
        help="frame to align (default: the take's neutral pose from its quietest frames)",
    )
    p.add_argument(
        "--min-seen",
        type=float,
        default=0.5,
        help="drop marker slots visible in fewer than this fraction of frames",
    )
    add_config_arg(p, "--n-rigid", "stabilise.n_rigid", type=int,
                   help="rigid markers when --head is not given")
    _rigid_spread_arg(p)
    p.add_argument(
        "--marker-offset-mm",
        type=float,
        default=3.0,
        help="how far marker centres sit outside the skin",
    )
    p.add_argument("--correspondence", nargs="*", default=[], metavar="MARKER=VERTEX",
                   help="known pairs (0-based vertex of the rig's neutral OBJ; at least 3): the "
                        "fit starts from them and keeps them fixed (default: an automatic "
                        "alignment)")
    p.add_argument(
        "--head",
        nargs="*",
        default=None,
        help="labels of head markers (default: the least-moving markers)",
    )
    add_config_arg(p, "--csv-units", "markers.csv_units",
                   help="length unit of plain CSV marker files (mm, cm, m; C3D and TRC carry "
                        "their own; default: %(default)s)")
    p.add_argument(
        "--far-mm", type=float, default=10.0,
        help="face markers farther than this from their vertex are marked to check",
    )
    axes = [f"{sign}{ax}" for ax in "xyz" for sign in "+-"]
    p.add_argument("--rig-up", choices=axes, default="+y",
                   help="the rig's up axis, for the up/front prior of the automatic fit")
    p.add_argument("--rig-front", choices=axes, default="+z",
                   help="the rig's front axis (the way the face looks); a minus sign needs "
                        "'=': --rig-front=-z")
    p.add_argument("--no-orientation-prior", action="store_true",
                   help="fit by cost alone, without the up/front prior")
    p.add_argument("--out", required=True, help="marker map CSV to write")
    p.add_argument("--report", default=None,
                   help="per-marker check table (default: beside --out, <stem>.report.csv)")
    p.add_argument("--no-report", action="store_true", help="do not write the check table")
    p.add_argument("--picture", default=None,
                   help="front and side picture of the map on the rig (default: beside --out, "
                        "<stem>.png)")
    p.add_argument("--no-picture", action="store_true", help="do not draw the picture")
    p.set_defaults(func=cmd_map_markers)


def _stabilise_args(p: argparse.ArgumentParser) -> None:
    """Gap filling, low-pass and rigid-set options shared by ``stabilise`` and ``synthesise``."""
    add_config_arg(p, "--max-gap-s", "stabilise.max_gap_s", type=float,
                   help="longest occlusion gap filled by interpolation, s; longer gaps stay "
                        "missing (default: %(default)s)")
    add_config_arg(p, "--lowpass-hz", "stabilise.lowpass_hz", type=float,
                   help="0 switches the filter off")
    add_config_arg(p, "--filter-order", "stabilise.filter_order", type=int,
                   help="Butterworth order of the low-pass filter (with --lowpass-hz; default: "
                        "%(default)s)")
    add_config_arg(p, "--n-rigid", "stabilise.n_rigid", type=int,
                   help="markers chosen (the least-moving ones) as the rigid set when the marker "
                        "map has fewer than 3 head markers (default: %(default)s)")
    _rigid_spread_arg(p)


def _rigid_spread_arg(p: argparse.ArgumentParser) -> None:
    # 2.5 = lsfcorpus.synthesis.headframe.RIGID_SPREAD_MM (not imported at parser build).
    add_config_arg(
        p, "--rigid-spread-mm", "stabilise.rigid_spread_mm", type=float,
        help="largest spread (p95-p5 of distances to the other head markers, mm) of a rigid "
        "head marker; less rigid ones are left out of stabilisation",
    )


#: The solve modes, as the schema's ``solve.mode`` lists them (lsfcorpus.synthesis.solve.MODES
#: and 'both', its former name for 'paper'; not imported here: it loads numba).
SOLVE_MODES = list(key_schema("solve.mode")["enum"])
_SOLVE_MODE = key_schema("solve.mode")["default"]

_SOLVE_OPTIONS = {
    "tikhonov": "Tikhonov strength of sparse/temporal, or 'auto' (strengths file / CV)",
    "l1": "l1 sparsity strength of sparse/temporal, or 'auto'",
    "temporal_s": "roughness time constant of temporal, s, or 'auto'",
    "l_inf": "lower coefficient bound of eq. 4",
    "l_sup": "upper coefficient bound of eq. 4",
    "s": "softness of the bounds energy, coefficient units",
    "alpha_bounds": "weight of the bounds energy (dimensionless)",
    "alpha_thinshell": "weight of the thin-shell energy (dimensionless)",
    "min_visible": "fewer visible markers make a frame invalid (fraction below 1, else count)",
}


_GATE_OPTIONS = {
    "median_residual_mm": "fail a take whose median marker residual exceeds this (mm)",
    "actor_median_factor": "fail a take whose median is this many times its actor's other takes",
    "relative_floor_mm": "medians below this never fail the relative test (mm)",
    "p95_residual_mm": "fail a take whose 95th percentile marker residual exceeds this (mm)",
    "max_invalid_fraction": "fail a take with a larger fraction of unsolved frames",
    "max_neutral_coef_mean": (
        "fail a take whose mean coefficient per shape on neutral frames is above this"
    ),
}


def _limit(text: str) -> float | None:
    """A gate threshold: a number, or 'off' / 'none' / 'null' for no limit."""
    if text.strip().lower() in ("off", "none", "null"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number or 'off': {text!r}") from None


def _neutral_args(p: argparse.ArgumentParser) -> None:
    """Where a take's neutral frames come from: its manual annotation or the neutral take."""
    p.add_argument("--annotation", default=None, help="manual annotation of the take")
    add_config_arg(p, "--tier", "annotation_tier",
                   help="tier of the manual annotation that holds the emotion labels (default: "
                        "%(default)s)")
    p.add_argument("--labels", nargs="+", default=None, help="allowed manual labels")
    add_config_arg(p, "--neutral-take", "neutral.take", help="stem of the actor's neutral take")


def take_spec(spec: str) -> tuple[str, str, str]:
    """``take:type:annotation`` (``--specs`` of ``neutral`` and ``gate``) as a triple; type
    and annotation may be left out (``singing_01``, ``IE_joy:IE``): type ``other``, none."""
    take, _, rest = spec.partition(":")
    take_type, _, annotation = rest.partition(":")
    if not take.strip():
        raise InputError(
            None, "--specs", f"'{spec}' names no take",
            "give take:type:annotation per table, e.g. IE_joy:IE:captures/alice/IE_joy.eaf, "
            "singing_01:other: or just singing_01",
        )
    return take, take_type or "other", annotation


def _neutral_mask(
    take: str, annotation: str | None, n_frames: int, rate: float, tier: str, labels,
    neutral_take: str,
) -> np.ndarray | None:
    """The actor's neutral frames in a take, as ``cmd_neutral`` finds them: every frame of
    the neutral take, else the frames manually labelled ``neutral``; None when unknown."""
    from lsfcorpus.cli import annotation_warning
    from lsfcorpus.io.annotations import manual_neutral_frames

    if take == neutral_take:
        return np.ones(n_frames, dtype=bool)
    return manual_neutral_frames(annotation or None, tier, n_frames, rate, labels=labels,
                                 warn=annotation_warning)


def _solve_input_args(p: argparse.ArgumentParser) -> None:
    """The inputs of solve and quality (read by :func:`_solve_inputs`): a retargeted take, G,
    the rig and the marker map."""
    p.add_argument("retargeted", help="retargeted take table (lsfcorpus retarget)")
    p.add_argument("--gram", required=True,
                   help="thin-shell Gram matrix .npz of this rig and marker map (lsfcorpus "
                        "thinshell)")
    rig_args(p)
    p.add_argument("--marker-map", required=True,
                   help="marker map CSV (marker,vertex,role; lsfcorpus map-markers)")


def _solve_args(p: argparse.ArgumentParser) -> None:
    """Options of the solve; unset ones take the library's SolveParams defaults (not imported
    here: it loads numba, which every other stage would then pay for at start-up)."""
    for name, what in _SOLVE_OPTIONS.items():
        p.add_argument(
            f"--{name.replace('_', '-')}",
            type=_number_or_auto if name in _STRENGTHS else float,
            default=None,
            help=f"{what} (default: the SolveParams value)",
        )


_STRENGTHS = ("tikhonov", "l1", "temporal_s")


def _seconds_or_all(text: str) -> float | None:
    """A sample length in seconds (> 0), or 'all' / 'null' for every frame (None)."""
    if text.strip().lower() in ("all", "null", "none"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number nor 'all'") from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a number of seconds > 0, or 'all'")
    return value


def _number_or_auto(text: str) -> float | None:
    """A strength on the command line: a number, or 'auto' (None: chosen elsewhere)."""
    if text == "auto":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number nor 'auto'") from None


def _solve_params(args: argparse.Namespace, mode: str | None, strengths: dict | None = None):
    """SolveParams from the command line; strengths not given there come from ``strengths``
    (an actor's strengths JSON), else the SolveParams defaults."""
    from lsfcorpus.synthesis.solve import SolveParams

    given = {k: getattr(args, k) for k in _SOLVE_OPTIONS if getattr(args, k) is not None}
    for k in _STRENGTHS:
        if k not in given and strengths and strengths.get(k) is not None:
            given[k] = float(strengths[k])
    if mode is not None:
        given["mode"] = mode
    return SolveParams(**given)


def _read_strengths(path: str | None) -> dict | None:
    """An actor's strengths JSON (lsfcorpus strengths), checked."""
    if path is None:
        return None
    try:
        doc = json.loads(Path(path).read_text())
        for k in _STRENGTHS:
            float(doc[k])
    except FileNotFoundError:
        raise InputError(path, None, "file not found", "run 'lsfcorpus strengths' first") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, "tikhonov/l1/temporal_s", f"not a strengths file ({exc})",
                         "write it again with 'lsfcorpus strengths'") from None
    return doc


def _load_rig(args: argparse.Namespace):
    from lsfcorpus.io.rig import load_rig

    return load_rig(args.rig, neutral=args.rig_neutral, units=args.rig_units,
                    cache_dir=cache_dir(args))



def _face_map(path: str, rig=None, labels=None):
    """Read and check a marker map; the vertex range is checked only once the rig is known."""
    from lsfcorpus.io.markermap import check_marker_map, read_marker_map

    mm = read_marker_map(path)
    if labels is None:
        labels = mm.markers
    if rig is None:
        negative = [
            f"{m}->{v}" for m, v in zip(mm.markers, mm.vertices.tolist(), strict=True) if v < 0
        ]
        if negative:
            raise InputError(
                path,
                "vertex",
                f"negative vertex indices: {negative}",
                "use 0-based vertex indices of the rig's neutral OBJ",
            )
    n_vertices = len(rig.neutral) if rig is not None else int(mm.vertices.max()) + 1
    check_marker_map(mm, labels, n_vertices, path)
    return mm


def cmd_demo(args: argparse.Namespace) -> None:
    """Write the demo corpus unless it already exists."""
    from lsfcorpus.config import load_config, validate_config
    from lsfcorpus.demo.captures import generate_demo

    cfg = load_config(args.config) if args.config else validate_config({})
    demo = cfg["demo"]
    out = Path(args.out or demo["out"])
    if (out / "captures").is_dir() and not args.force:
        progress("demo", f"{out} exists, kept (use --force to rewrite)")
        return
    t0 = time.perf_counter()
    generate_demo(
        out,
        seed=cfg["seed"],
        n_actors=demo["n_actors"],
        rate=demo["rate_hz"],
        noise_mm=demo["noise_mm"],
        duration_scale=demo["duration_scale"],
        emotions=tuple(cfg["emotions"]),
    )
    progress("demo", f"written to {out}", seconds=time.perf_counter() - t0)


def _read_head_frame(path: str):
    """An actor's head frame written by ``head-frame``."""
    from lsfcorpus.synthesis.headframe import HeadFrame

    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, None, "no such file", "run 'lsfcorpus head-frame' first") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(
            path, None, f"not JSON ({exc})", "rebuild it with 'lsfcorpus head-frame'"
        ) from None
    return HeadFrame.from_dict(doc, path)


def _head_frame_warnings(stage: str, where: str, hf) -> None:
    for w in hf.warnings:
        progress(stage, f"{where}: warning: {w}")


def cmd_stabilise(args: argparse.Namespace) -> None:
    """Read a take, keep the mapped markers, stabilise, fill short gaps, filter.

    With ``--head-frame`` the take is aligned to the actor's shared reference shape with the
    actor's rigid markers; without it, the take is its own head frame (single-take use)."""
    from lsfcorpus.io.markers import read_markers
    from lsfcorpus.io.tables import markers_to_frame, write_table
    from lsfcorpus.synthesis.headframe import explain_rigid_error
    from lsfcorpus.synthesis.stabilise import rigid_transform_columns, stabilise_take

    t0 = time.perf_counter()
    take = read_markers(args.capture, csv_units=args.csv_units)
    mm = _face_map(args.marker_map, labels=take.labels)
    take = take.select(mm.markers)
    pos = take.positions
    labels = list(take.labels)
    hf = None
    if args.head_frame:
        hf = _read_head_frame(args.head_frame)
        absent = [lab for lab in hf.rigid if lab not in labels]
        if absent:
            raise InputError(
                args.head_frame,
                "rigid_markers",
                f"rigid markers {absent} are not in {args.marker_map}",
                "rebuild the head frame with this marker map",
            )
    with naming(args.capture):
        try:
            st = stabilise_take(
                pos, labels, mm.roles, take.rate, head_frame=hf, max_gap_s=args.max_gap_s,
                lowpass_hz=args.lowpass_hz, filter_order=args.filter_order,
                n_rigid=args.n_rigid, rigid_spread_mm=args.rigid_spread_mm,
            )
        except InputError as exc:
            raise explain_rigid_error(exc, args.capture, labels, mm.roles, [pos],
                                      args.marker_map) from None
    if hf is None:
        _head_frame_warnings("stabilise", args.capture, st.head_frame)
    hf = st.head_frame
    df = markers_to_frame(st.positions, take.labels, take.rate)
    df.insert(2, "rigid_residual_mm", st.fit.residual_mm)
    df = df.assign(**rigid_transform_columns(st.fit.rotation, st.fit.translation))
    meta = {
        "stage": "stabilise",
        "source": str(args.capture),
        "rate": take.rate,
        "labels": labels,
        "roles": list(mm.roles),
        "units": "mm",
        "rigid_markers": list(hf.rigid),
        "rigid_from": hf.rigid_from,
        "rigid_dropped": list(hf.dropped),
        "rigid_spread_mm": {k: (v if np.isfinite(v) else None) for k, v in hf.spread_mm.items()},
        "head_frame": str(args.head_frame) if args.head_frame else "this take",
        "max_gap_s": args.max_gap_s,
        "lowpass_hz": args.lowpass_hz,
        "missing_fraction_raw": st.missing_fraction_raw,
        "missing_fraction_filled": st.missing_fraction_filled,
        "rigid_residual_mm_median": st.rigid_residual_mm_median,
    }
    write_table(args.out, df, meta)
    progress(
        "stabilise",
        f"{args.capture}: rigid residual median "
        f"{meta['rigid_residual_mm_median']:.2f} mm ({hf.rigid_from}: {', '.join(hf.rigid)}; "
        f"head frame {meta['head_frame']}), missing "
        f"{100 * st.missing_fraction_raw:.1f}% -> {100 * st.missing_fraction_filled:.1f}%",
        take.n_frames,
        time.perf_counter() - t0,
    )


def cmd_head_frame(args: argparse.Namespace) -> None:
    """One rigid marker set and one reference shape for every take of an actor."""
    from lsfcorpus.io.markers import read_markers
    from lsfcorpus.synthesis.headframe import explain_rigid_error, head_frame, pool_frames

    t0 = time.perf_counter()
    takes, n_total, mm = [], 0, None
    for path in args.captures:
        take = read_markers(path, csv_units=args.csv_units)
        mm = _face_map(args.marker_map, labels=take.labels)
        # Keep only the frames used: the full take is dropped before the next is read.
        takes.append(pool_frames([take.select(mm.markers).positions], args.max_frames))
        n_total += take.n_frames
    actor = str(Path(args.captures[0]).parent)
    with naming(actor):
        try:
            hf = head_frame(
                takes,
                mm.markers,
                mm.roles,
                rigid_spread_mm=args.rigid_spread_mm,
                n_rigid=args.n_rigid,
                max_frames=args.max_frames,
            )
        except InputError as exc:
            raise explain_rigid_error(exc, actor, mm.markers, mm.roles, takes,
                                      args.marker_map) from None
    doc = {
        "stage": "head-frame",
        "captures": [str(p) for p in args.captures],
        "marker_map": str(args.marker_map),
        "labels": list(mm.markers),
        "units": "mm",
        **hf.to_dict(),
    }
    atomic_write_text(args.out, json.dumps(doc, indent=1))
    _head_frame_warnings("head-frame", actor, hf)
    progress(
        "head-frame",
        f"{args.out}: {len(hf.rigid)} rigid markers ({hf.rigid_from}: {', '.join(hf.rigid)}), "
        f"dropped {list(hf.dropped) or 'none'}, {len(takes)} takes",
        n_total,
        time.perf_counter() - t0,
    )


def cmd_neutral(args: argparse.Namespace) -> None:
    """Pick the actor's neutral pose from a neutral take, neutral annotations or quiet frames."""
    from lsfcorpus.cli import annotation_warning
    from lsfcorpus.io.annotations import manual_neutral_frames
    from lsfcorpus.io.tables import frame_to_markers, read_table
    from lsfcorpus.synthesis.neutral import NeutralTake, actor_neutral

    if len(args.specs) != len(args.takes):
        raise InputError(
            None,
            "--specs",
            f"{len(args.specs)} specs for {len(args.takes)} takes",
            "give one take:type:annotation per table",
        )
    takes, labels, sources = [], None, []
    for path, spec in zip(args.takes, args.specs, strict=True):
        name, take_type, ann = take_spec(spec)
        df, meta = read_table(path)
        labels = labels or meta["labels"]
        if meta["labels"] != labels:
            raise InputError(
                path,
                "labels",
                "takes of one actor carry different marker sets",
                "use one marker map per actor",
            )
        pos = frame_to_markers(df, labels)
        sources.append(str(meta.get("source") or path))
        mask = manual_neutral_frames(ann or None, args.tier, len(df), meta["rate"],
                                     labels=args.labels, warn=annotation_warning)
        takes.append(NeutralTake(name=name, take_type=take_type, positions=pos, neutral_mask=mask))
    actor_folder = str(Path(sources[0]).parent) if sources else None
    with naming(actor_folder):
        ref = actor_neutral(takes, labels, neutral_take=args.neutral_take,
                            quiet_fraction=args.quiet_fraction, where=actor_folder)
    doc = {
        "labels": labels,
        "pose_mm": np.asarray(ref.pose).tolist(),
        "method": ref.method,
        "n_frames": int(ref.n_frames),
        "sources": [list(src) for src in ref.sources],
    }
    atomic_write_text(args.out, json.dumps(doc, indent=1, allow_nan=True))
    progress("neutral", f"{args.out}: {ref.method}", ref.n_frames)


def cmd_thinshell(args: argparse.Namespace) -> None:
    """Build G = ABuᵀABu for the rig and the face markers of the map (eq. 5)."""
    from lsfcorpus.synthesis.thinshell import thinshell_gram_cached

    t0 = time.perf_counter()
    rig = _load_rig(args)
    mm = _face_map(args.marker_map, rig=rig).face()
    G = thinshell_gram_cached(
        rig.neutral,
        rig.faces,
        rig.deltas,
        mm.vertices,
        args.k_s,
        args.k_b,
        cache_dir=cache_dir(args),
    )
    with atomic_path(args.out) as tmp:
        np.savez(
            tmp,
            G=G,
            marker_vertices=mm.vertices,
            shape_names=np.array(rig.shape_names),
            k_s=args.k_s,
            k_b=args.k_b,
        )
    progress(
        "thinshell",
        f"{rig.neutral.shape[0]:,} vertices, {len(rig.shape_names)} shapes, "
        f"{len(mm.markers)} face markers",
        seconds=time.perf_counter() - t0,
    )


def cmd_retarget(args: argparse.Namespace) -> None:
    """RBF from the actor's neutral markers to their avatar vertices, applied to every frame."""
    from lsfcorpus.io.tables import frame_to_markers, markers_to_frame, read_table, write_table
    from lsfcorpus.synthesis.retarget import check_scale, fit_retarget

    t0 = time.perf_counter()
    df, meta = read_table(args.stabilised)
    neutral = json.loads(Path(args.neutral).read_text())
    rig = _load_rig(args)
    mm = _face_map(args.marker_map, rig=rig, labels=meta["labels"]).face()
    face_labels = list(mm.markers)
    source = _neutral_source(neutral, face_labels, args.neutral)
    target = rig.neutral[mm.vertices]
    check_scale(source, target, args.rig_units, args.rig, meta.get("source") or args.stabilised)
    with naming(args.neutral):
        rbf = fit_retarget(source, target, kernel=args.kernel)
    pos = frame_to_markers(df, face_labels)
    out = rbf(pos)
    table = markers_to_frame(out, face_labels, meta["rate"])
    meta = {
        **meta,
        "stage": "retarget",
        "labels": face_labels,
        "space": "avatar",
        "roles": ["face"] * len(face_labels),
        "neutral": neutral["method"],
        "kernel": args.kernel,
    }
    write_table(args.out, table, meta)
    progress("retarget", str(args.stabilised), len(df), time.perf_counter() - t0)


def _neutral_source(neutral: dict, face_labels: list[str], path: str) -> np.ndarray:
    """The face markers' neutral positions (m, 3) from a neutral pose JSON (``path``)."""
    missing = [lab for lab in face_labels if lab not in neutral["labels"]]
    if missing:
        raise InputError(path, "labels", f"no neutral pose for markers {missing}",
                         "rebuild the actor's neutral pose with this marker map")
    idx = [neutral["labels"].index(lab) for lab in face_labels]
    source = np.asarray(neutral["pose_mm"], dtype=float)[idx]
    bad = [lab for lab, row in zip(face_labels, source, strict=True) if not np.isfinite(row).all()]
    if bad:
        raise InputError(
            path,
            "pose_mm",
            f"no neutral position for markers {bad}",
            "these markers are missing in every neutral frame; drop them from the "
            "marker map or record a neutral take",
        )
    return source


def _kernel_variant(args: argparse.Namespace, meta: dict, mm, rest: np.ndarray,
                    time_s: np.ndarray):
    """(label, targets of frames) of the take retargeted with the other kernel than the
    retargeted table's (``quality``; a table without a recorded kernel is from before the
    choice, eq. 1's cubic): a function of the frames the comparison reads (the kernel's
    evaluation is the costly part); None without ``--stabilised`` and ``--neutral-pose``."""
    from lsfcorpus.io.tables import frame_to_markers, read_table
    from lsfcorpus.synthesis.retarget import KERNELS, fit_retarget

    if bool(args.stabilised) != bool(args.neutral_pose):
        raise InputError(None, "--stabilised/--neutral-pose", "only one of the two given",
                         "give both (the kernel comparison row) or neither")
    if not args.stabilised:
        return None
    other = next(k for k in KERNELS if k != meta.get("kernel", "cubic"))
    df, _ = read_table(args.stabilised)
    if len(df) != len(time_s) or not np.allclose(df["time_s"].to_numpy(float), time_s):
        raise InputError(args.stabilised, "time_s", f"{len(df)} frames not at the retargeted "
                         f"take's {len(time_s)} times", "give the stabilised table of the same "
                         "take")
    labels = list(mm.markers)
    source = _neutral_source(json.loads(Path(args.neutral_pose).read_text()), labels,
                             args.neutral_pose)
    with naming(args.neutral_pose):
        rbf = fit_retarget(source, rest, kernel=other)
    positions = frame_to_markers(df, labels)
    return f"{other} retarget", lambda frames: rbf(positions[frames])


def _rig_basis(rig, mm) -> tuple[np.ndarray, np.ndarray]:
    return rig.neutral[mm.vertices], rig.deltas[:, mm.vertices, :]


def _solve_inputs(args: argparse.Namespace):
    """What ``solve`` and ``quality`` read: the retargeted take, the rig, its face map, G
    (checked against the rig's shapes), the targets and the rig basis at the markers."""
    from lsfcorpus.io.tables import frame_to_markers, read_table

    df, meta = read_table(args.retargeted)
    rig = _load_rig(args)
    mm = _face_map(args.marker_map, rig=rig).face()
    G = np.load(args.gram)["G"]
    if G.shape != (len(rig.shape_names),) * 2:
        raise InputError(
            args.gram,
            "G",
            f"thin-shell matrix is {G.shape} for a rig of {len(rig.shape_names)} shapes",
            "rerun 'thinshell' with this rig",
        )
    targets = frame_to_markers(df, list(mm.markers))
    rest, basis = _rig_basis(rig, mm)
    return df, meta, rig, mm, G, targets, rest, basis


def cmd_solve(args: argparse.Namespace) -> None:
    """Per-frame coefficients for one retargeted take."""
    from lsfcorpus.arrays import nanmedian
    from lsfcorpus.io.tables import write_table
    from lsfcorpus.synthesis.solve import solve_frames, solve_metadata, solve_table

    t0 = time.perf_counter()
    df, meta, rig, mm, G, targets, rest, basis = _solve_inputs(args)
    strengths = _read_strengths(args.strengths)
    params = _solve_params(args, args.mode, strengths)
    with naming(args.retargeted):
        res = solve_frames(targets, rest, basis, G, params, rate=meta["rate"])
    out_meta = solve_metadata(
        res, params, rig.shape_names, rate=meta["rate"], source=meta.get("source"),
        n_markers=len(mm.markers), strengths=_strengths_record(params, strengths, args),
    )
    write_table(args.out, solve_table(res, rig.shape_names, df["time_s"].to_numpy()), out_meta)
    n_invalid = int((~res.valid).sum())
    progress(
        "solve",
        f"{args.retargeted}: mode {params.mode}, median residual "
        f"{nanmedian(res.residual_mm):.2f} mm, {n_invalid} frames flagged invalid",
        len(df),
        time.perf_counter() - t0,
    )


def _solved_table(path: str | None, rig, meta: dict):
    """The corpus solve of a take as ``{mode: SolveResult}`` (the quality stage measures it
    as it is instead of solving the default mode a second time); empty without a table."""
    if not path or not meta.get("params"):
        return {}
    from lsfcorpus.io.tables import read_table
    from lsfcorpus.synthesis.solve import SolveParams, solve_result_from_table

    df, _ = read_table(path)
    res = solve_result_from_table(df, rig.shape_names, meta.get("iterations_mean", 0.0))
    return {SolveParams(mode=meta["params"]["mode"]).mode: res}


def _strengths_record(params, strengths: dict | None, args: argparse.Namespace) -> dict:
    """What the solve output records of its strengths: the values used, where they came from
    and the cross-validated marker error of the actor's strengths file."""
    rec = {k: getattr(params, k) for k in _STRENGTHS}
    src = strengths or {}
    rec["chosen_by"] = "command line" if any(getattr(args, k) is not None for k in _STRENGTHS) \
        else src.get("chosen_by", "defaults")
    for k in ("cv_error_mm", "cv_error_temporal_mm", "cv_error_min_mm", "rule", "n_folds",
              "n_frames"):
        rec[k] = src.get(k, float("nan") if k.startswith("cv") else None)
    if args.strengths:
        rec["file"] = str(args.strengths)
    return rec


def cmd_strengths(args: argparse.Namespace) -> None:
    """Cross-validate the solve strengths of one actor over its retargeted takes."""
    from lsfcorpus.io.tables import frame_to_markers, read_table
    from lsfcorpus.synthesis.strengths import choose_strengths

    t0 = time.perf_counter()
    rig = _load_rig(args)
    mm = _face_map(args.marker_map, rig=rig).face()
    rest, basis = _rig_basis(rig, mm)
    takes, rates = [], []
    for path in args.retargeted:
        df, meta = read_table(path)
        takes.append(frame_to_markers(df, list(mm.markers)))
        rates.append(float(meta["rate"]))
    params = _solve_params(args, args.mode)
    with naming(str(Path(args.retargeted[0]).parent)):
        try:
            choice = choose_strengths(
                takes, rates, rest, basis, params, tikhonov=args.tikhonov, l1=args.l1,
                temporal_s=args.temporal_s, n_folds=args.folds, max_frames=args.frames,
                temporal_frames=args.temporal_frames, seed=args.seed, rule=args.cv_rule,
                progress=lambda line: progress("strengths", line))
        except ValueError as exc:
            raise InputError(None, "face markers", str(exc),
                             "check the marker map and the captures' gaps") from None
    doc = {"mode": params.mode, "takes": [str(p) for p in args.retargeted], **choice.to_dict()}
    atomic_write_text(args.out, json.dumps(doc, indent=1, allow_nan=True))
    progress("strengths", f"{args.out}: tikhonov {choice.tikhonov:g}, l1 {choice.l1:g}, "
             f"temporal_s {choice.temporal_s:g} ({choice.chosen_by}); held-out marker error "
             f"{choice.cv_error_mm:.3f} mm", choice.n_frames, time.perf_counter() - t0)


def cmd_quality(args: argparse.Namespace) -> None:
    """Solve one take in every mode and measure each against the truth when known."""
    from dataclasses import replace

    from lsfcorpus.io.tables import read_meta, read_table
    from lsfcorpus.synthesis.quality import marker_quality, production_mode, take_quality

    t0 = time.perf_counter()
    df, meta, rig, mm, G, targets, rest, basis = _solve_inputs(args)
    truth = None
    if args.truth:
        tdf, _ = read_table(args.truth)
        names = [f"bs_{n}" for n in rig.shape_names]
        if all(n in tdf.columns for n in names) and len(tdf) == len(df):
            truth = tdf[names].to_numpy(dtype=float)
    actor, take = Path(args.retargeted).parent.name, Path(args.retargeted).stem
    solve_meta = read_meta(args.solve) if args.solve else {}
    default_mode, used = production_mode(solve_meta.get("params"), args.mode)
    base = _solve_params(args, default_mode)
    if used:
        base = replace(base, **used)
    neutral = _neutral_mask(
        take, args.annotation, len(df), meta["rate"], args.tier, args.labels, args.neutral_take
    )
    q = take_quality(
        actor, take, targets, rest, basis, G, base, default_mode, X_true=truth,
        neutral=neutral, rate=meta["rate"], solved=_solved_table(args.solve, rig, solve_meta),
        strengths=solve_meta.get("strengths"),
        variant=_kernel_variant(args, meta, mm, rest, df["time_s"].to_numpy(float)),
        window_s=args.window_s,
    )
    per_marker = None
    if args.markers_out:  # computed before anything is written: all outputs or none
        per_marker = marker_quality(list(mm.markers), q.default.X, targets, rest, basis)
        per_marker.insert(0, "take", take)
        per_marker.insert(0, "actor", actor)
    with atomic_path(args.out) as tmp:
        q.table.to_csv(tmp, index=False, float_format="%.6g")
    atomic_write_text(args.peak_out, json.dumps(q.peak))
    if per_marker is not None:
        with atomic_path(args.markers_out) as tmp:
            per_marker.to_csv(tmp, index=False, float_format="%.6g")
    n_sample = int(q.table["n_frames"].iloc[0]) if len(q.table) else 0
    progress(
        "quality",
        f"{args.retargeted}: {len(q.results)} modes on {n_sample:,} of {len(df):,} frames "
        "(solve s: " + ", ".join(f"{m} {t:.2f}" for m, t in q.seconds.items()) + ")",
        n_sample * len(q.seconds),
        time.perf_counter() - t0,
    )


def cmd_quality_table(args: argparse.Namespace) -> None:
    """Concatenate per-take quality tables; render the regularisation-mode figure."""
    import pandas as pd

    from lsfcorpus.report.meshrender import render_modes, vertex_errors
    from lsfcorpus.synthesis.quality import error_reference, figure_peak

    if args.markers_out and not args.markers:
        raise InputError(None, "--markers", "lists no per-take marker tables, but --markers-out "
                         "is given", "pass the tables of 'lsfcorpus quality --markers-out'")
    if args.markers and not args.markers_out:
        raise InputError(None, "--markers-out", "not given: nowhere to write the gathered "
                         "marker tables", "add --markers-out results/quality/marker_residuals.csv")
    table = pd.concat([pd.read_csv(p) for p in args.tables], ignore_index=True)
    ids = {"actor": str, "take": str, "marker": str}  # "007" stays "007"
    markers = (pd.concat([pd.read_csv(p, dtype=ids) for p in args.markers], ignore_index=True)
               if args.markers else None)  # read before anything is written
    with atomic_path(args.out) as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    if markers is not None:
        with atomic_path(args.markers_out) as tmp:
            markers.to_csv(tmp, index=False, float_format="%.6g")
    best = figure_peak([json.loads(Path(p).read_text()) for p in args.peaks])
    rig = _load_rig(args)
    coeffs = {mode: np.asarray(c) for mode, c in best["coefficients"].items()}
    captions = {mode: best["captions"][mode] for mode in coeffs}
    reference, against = error_reference(best, table)
    with atomic_path(args.figure) as tmp:
        render_modes(
            rig.neutral,
            rig.faces,
            rig.deltas,
            coeffs,
            captions,
            tmp,
            title=f"{best['actor']} {best['take']} frame {best['frame']}",
            errors=vertex_errors(rig.neutral, rig.deltas, coeffs, reference),
            error_label=f"vertex distance to {against} (mm)",
            # At most 1,040 px wide: shown at its own size in the report, 13 px numbers.
            panel_size_in=min(2.1, 10.4 / len(coeffs)),
            dpi=100,
            font_px=13,
        )
    progress("quality-table", f"{len(table)} rows; figure of {best['actor']}/{best['take']}")


def cmd_gate(args: argparse.Namespace) -> None:
    """Gate an actor's solved takes: one line naming the first failing take and exit 2
    (``--on-fail stop``), or the gate table with the failing takes flagged (``flag``)."""
    from lsfcorpus.io.tables import read_table
    from lsfcorpus.synthesis.gates import (
        GateThresholds,
        failure_summary,
        gate_takes,
        take_gate_stats,
    )

    if len(args.specs) != len(args.coefficients):
        raise InputError(
            None,
            "--specs",
            f"{len(args.specs)} specs for {len(args.coefficients)} tables",
            "give one take:type:annotation per solve table",
        )
    # Unset options are absent from args (SUPPRESS); 'off' ones are present as None.
    given = {k: getattr(args, k) for k in _GATE_OPTIONS if hasattr(args, k)}
    thresholds = GateThresholds(on_fail=args.on_fail, **given)
    stats, paths = [], {}
    for path, spec in zip(args.coefficients, args.specs, strict=True):
        take, _take_type, ann = take_spec(spec)
        actor = args.actor or Path(path).parent.name
        df, meta = read_table(path)
        X = df[[f"bs_{s}" for s in meta["shapes"]]].to_numpy(np.float64)
        neutral = _neutral_mask(
            take, ann or None, len(df), meta["rate"], args.tier, args.labels, args.neutral_take
        )
        stats.append(
            take_gate_stats(
                actor,
                take,
                X,
                df["marker_rmse_mm"].to_numpy(np.float64),
                df["valid"].to_numpy(bool),
                neutral,
                mode=str((meta.get("params") or {}).get("mode", "")),
            )
        )
        paths[(actor, take)] = path
    table = gate_takes(stats, thresholds)
    failed = table[~table["passed"]]
    messages, summary = failure_summary(table, thresholds)
    if len(failed) and thresholds.on_fail == "stop":
        first = failed.iloc[0]
        raise InputError(
            paths[(first["actor"], first["take"])],
            "quality gate",
            summary,
            "fix the cause and run again; to keep going with the take flagged in the corpus "
            "and the report, set quality_gates: {on_fail: flag}",
        )
    if thresholds.max_neutral_coef_mean is not None and not table["n_neutral_frames"].any():
        progress("gate", f"warning: {args.actor or 'actor'}: no neutral frames (no take named "
                 f"'{args.neutral_take}', no frame annotated 'neutral'): the neutral-coefficient "
                 "gate (max_neutral_coef_mean) has nothing to measure and passes")
    with atomic_path(args.out) as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    for line in messages:
        progress("gate", f"warning: flagged {line}")
    progress(
        "gate",
        f"{args.out}: {len(table) - len(failed)} of {len(table)} takes pass"
        + (f", {len(failed)} flagged" if len(failed) else ""),
    )


def _beside(out: str, suffix: str) -> str:
    """``marker_map.csv`` -> ``marker_map<suffix>`` (the map's companion files)."""
    p = Path(out)
    return str(p.with_name(p.stem + suffix))


def _axis(name: str) -> tuple[float, float, float]:
    """``"+y"`` -> (0, 1, 0), ``"-z"`` -> (0, 0, -1)."""
    v = [0.0, 0.0, 0.0]
    v["xyz".index(name[1])] = 1.0 if name[0] == "+" else -1.0
    return v[0], v[1], v[2]


def _correspondences(args: argparse.Namespace, labels) -> dict[str, int]:
    """``--correspondence MARKER=VERTEX`` pairs, checked against the capture's labels."""
    corr = {}
    for item in args.correspondence:
        label, _, vertex = item.partition("=")
        if not vertex.isdigit() or label not in labels:
            raise InputError(
                args.capture,
                "--correspondence",
                f"'{item}' is not MARKER=VERTEX with a marker of the capture",
                f"write e.g. --correspondence {labels[0]}=8123",
            )
        corr[label] = int(vertex)
    return corr


def _map_summary(args: argparse.Namespace, tm) -> None:
    """The progress lines of ``map-markers``: what was mapped and what to check."""
    from lsfcorpus.synthesis.mapping import ALIGNMENT_ROW

    to_check = [f"{m} ({c})" for m, c in zip(tm.table["marker"], tm.table["check"], strict=True)
                if c != "ok" and m != ALIGNMENT_ROW]
    summary = {k: tm.report[k] for k in ("method", "median_mm", "max_mm") if k in tm.report}
    progress(
        "map-markers",
        f"{args.out}: {len(tm.rows)} markers from the {tm.pose_from}; "
        f"dropped (seen in < {args.min_seen:.0%} of frames): "
        f"{[lab for lab, _ in tm.dropped] or 'none'}; "
        f"head: {tm.head} (not rigid: {[f'{m} {s:.2f} mm' for m, s in tm.non_rigid] or 'none'}); "
        f"{summary}. Check it before use.",
    )
    if to_check:
        progress("map-markers", f"{len(to_check)} markers to check: " + "; ".join(to_check))
    inside = [m for m, c in zip(tm.table["marker"], tm.table["check"], strict=True)
              if "inside the avatar" in c]
    if inside:
        progress(
            "map-markers",
            f"{args.capture}: warning: head markers {inside} lie inside the avatar: the "
            "automatic alignment is likely upside down or turned. Look at the picture; give "
            "3 or more --correspondence MARKER=VERTEX pairs (README, Marker map)",
        )


def cmd_map_markers(args: argparse.Namespace) -> None:
    """Propose a marker map for a take and a rig; write the map, its check table and picture."""
    from lsfcorpus.io.markers import read_markers
    from lsfcorpus.synthesis.mapping import map_take

    take = read_markers(args.capture, csv_units=args.csv_units)
    corr = _correspondences(args, take.labels)
    rig = _load_rig(args)
    with naming(args.capture):
        tm = map_take(
            take, rig.neutral, rig.faces, frame=args.frame, min_seen=args.min_seen,
            head_labels=args.head or None, n_rigid=args.n_rigid,
            rigid_spread_mm=args.rigid_spread_mm, correspondences=corr or None,
            marker_offset_mm=args.marker_offset_mm, far_mm=args.far_mm,
            rig_up=None if args.no_orientation_prior else _axis(args.rig_up),
            rig_front=None if args.no_orientation_prior else _axis(args.rig_front),
        )
    for line in tm.report.get("warnings", []):
        progress("map-markers", f"{args.capture}: warning: alignment: {line}")
    for label, s in tm.non_rigid:
        progress(
            "map-markers",
            f"{args.capture}: warning: head marker {label} is not rigid: its distances "
            f"to the other head markers spread {s:.2f} mm (p95-p5) > {args.rigid_spread_mm:g} "
            "mm; stabilisation leaves it out (column rigid_spread_mm of the map)",
        )
    with atomic_path(args.out) as tmp:
        tm.rows.to_csv(tmp, index=False, float_format="%.3f")
    written = [args.out]
    if not args.no_report:
        table = args.report or _beside(args.out, ".report.csv")
        with atomic_path(table) as tmp:
            tm.table.to_csv(tmp, index=False, float_format="%.3f")
        written.append(table)
    if not args.no_picture:
        from lsfcorpus.report.meshrender import render_marker_map

        picture = args.picture or _beside(args.out, ".png")
        checks = dict(zip(tm.table["marker"], tm.table["check"], strict=True))
        rep = tm.report
        render_marker_map(
            rig.neutral, rig.faces, tm.aligned_mm, tm.rows["vertex"].to_numpy(),
            list(tm.rows["marker"]), list(tm.rows["role"]),
            [checks[m] != "ok" for m in tm.rows["marker"]], picture,
            title=f"{Path(args.capture).name} on {Path(args.rig).name}: {len(tm.rows)} markers "
                  f"({rep['method']} alignment of the {tm.pose_from})\nface markers to their "
                  f"vertex: median {rep['median_mm']:.1f} mm, max {rep['max_mm']:.1f} mm",
            warnings=rep.get("warnings", []),
        )
        written.append(picture)
    _map_summary(args, tm)
    progress("map-markers", "wrote " + ", ".join(written))


def _animation_files(args: argparse.Namespace, syn, rig, mm, time_s, name: str, paths: dict
                     ) -> tuple[dict, list[str]]:
    """``synthesise``'s .glb, ARKit CSV (with the head angles) and contact sheet; returns
    write_glb's info and the files written (the solve table first)."""
    from lsfcorpus.corpus.gltf import write_glb
    from lsfcorpus.corpus.livelink import marker_head_angles, write_arkit_csv
    from lsfcorpus.report.meshrender import render_contact_sheet
    from lsfcorpus.synthesis.stabilise import TRANSFORM_COLUMNS, rigid_transform_columns

    res = syn.result
    weights = res.X
    info = write_glb(paths[".glb"], rig.neutral, rig.faces, rig.deltas, rig.shape_names,
                     weights, syn.rate, name=name)
    quat = rigid_transform_columns(syn.rotation, np.zeros((len(syn.rotation), 3)))
    head = marker_head_angles(syn.stabilised, np.column_stack([quat[c] for c in
                                                               TRANSFORM_COLUMNS[:4]]),
                              mm.vertices, rig.neutral)
    write_arkit_csv(paths[".arkit.csv"], time_s, weights, rig.shape_names, syn.rate,
                    head=head)
    written = [str(paths[k]) for k in (".parquet", ".glb", ".arkit.csv")]
    if args.contact_frames > 0 and res.valid.any():
        frames = render_contact_sheet(
            rig.neutral, rig.faces, rig.deltas, rig.shape_names, res.X, syn.rate,
            paths[".contact.png"], n_frames=args.contact_frames,
            title=f"{name} ({args.capture}): mode {syn.params.mode}")
        written.append(f"{paths['.contact.png']} (frames {', '.join(map(str, frames))})")
    return info, written


def cmd_synthesise(args: argparse.Namespace) -> None:
    """One take through head frame, stabilise, neutral, retarget, strengths, solve and the
    gates (lsfcorpus.synthesis.chain); writes the solve table, .glb, ARKit CSV and a
    contact sheet into --out."""
    from lsfcorpus.io.markers import read_markers
    from lsfcorpus.io.tables import write_table
    from lsfcorpus.synthesis.chain import synthesise_take
    from lsfcorpus.synthesis.gates import GateThresholds, failure_message
    from lsfcorpus.synthesis.solve import solve_metadata, solve_table
    from lsfcorpus.synthesis.thinshell import thinshell_gram_cached

    t0 = time.perf_counter()
    take = read_markers(args.capture, csv_units=args.csv_units)
    rig = _load_rig(args)
    mm = _face_map(args.marker_map, rig=rig, labels=take.labels)
    name = Path(args.capture).stem
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(out, None, "not a folder", "give --out a folder (it is created)")
    out.mkdir(parents=True, exist_ok=True)
    progress("synthesise", f"{args.capture}: {take.n_frames:,} frames at {take.rate:g} Hz, "
             f"{len(mm.markers)} mapped markers ({len(mm.face().markers)} face); rig "
             f"{len(rig.shape_names)} shapes")
    given = {k: getattr(args, k) for k in _GATE_OPTIONS if hasattr(args, k)}
    thresholds = GateThresholds(on_fail="flag", **given)
    with naming(args.capture):
        syn = synthesise_take(
            take, mm, rig, name=name, max_gap_s=args.max_gap_s, lowpass_hz=args.lowpass_hz,
            filter_order=args.filter_order, n_rigid=args.n_rigid,
            rigid_spread_mm=args.rigid_spread_mm, kernel=args.kernel,
            params=_solve_params(args, args.mode),
            tikhonov=args.tikhonov, l1=args.l1, temporal_s=args.temporal_s,
            n_folds=args.folds, cv_frames=args.frames, cv_temporal_frames=args.temporal_frames,
            seed=args.seed, cv_rule=args.cv_rule, thresholds=thresholds,
            gram=lambda v: thinshell_gram_cached(rig.neutral, rig.faces, rig.deltas, v,
                                                 args.k_s, args.k_b, cache_dir=cache_dir(args)),
            progress=lambda line: progress("synthesise", line),
        )
    res, params = syn.result, syn.params
    meta = {
        **solve_metadata(res, params, rig.shape_names, rate=syn.rate, source=str(args.capture),
                         n_markers=len(mm.face().markers), strengths=syn.strengths_record()),
        "chain": {
            "command": "synthesise",
            "marker_map": str(args.marker_map),
            "rigid_markers": list(syn.head_frame.rigid),
            "rigid_from": syn.head_frame.rigid_from,
            "rigid_dropped": list(syn.head_frame.dropped),
            "neutral": syn.neutral.method,
            "kernel": args.kernel,
            "gates": syn.gates.iloc[0].to_dict(),
        },
    }
    table = solve_table(res, rig.shape_names, take.time_s)
    paths = {k: out / f"{name}{k}" for k in (".parquet", ".glb", ".arkit.csv", ".contact.png")}
    write_table(paths[".parquet"], table, meta)
    info, written = _animation_files(args, syn, rig, mm, take.time_s, name, paths)
    g = syn.gates.iloc[0]
    progress(
        "synthesise",
        f"gates: median residual {g['median_residual_mm']:.2f} mm, p95 "
        f"{g['p95_residual_mm']:.2f} mm, invalid {100 * g['invalid_fraction']:.1f}% of frames, "
        f"mean coefficient at rest {g['neutral_coef_mean']:.3f} ({g['n_neutral_frames']} "
        f"neutral frames): {'pass' if g['passed'] else 'FAIL'}",
    )
    if not g["passed"]:
        progress("synthesise", f"warning: {failure_message(g, thresholds)}")
    progress("synthesise", f"{info['held_frames']} invalid frames held in the animation; wrote "
             + ", ".join(written), take.n_frames, time.perf_counter() - t0)
