"""Corpus stages: corpus, manifest, verify, diff, report, elan, preview, export, check-config,
check-study."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from lsfcorpus.cli import add_config_arg, cache_dir, progress, rig_args
from lsfcorpus.errors import InputError

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd

    from lsfcorpus.io.rig import Rig


def register(sub: argparse._SubParsersAction) -> None:
    """Add the corpus sub-commands."""
    _add_corpus(sub)
    _add_manifest(sub)
    _add_verify(sub)
    _add_diff(sub)
    _add_report(sub)
    _add_elan(sub)
    _add_preview(sub)
    _add_export(sub)
    _add_check_config(sub)
    _add_check_study(sub)
    _add_models_from(sub)


def _add_corpus(sub: argparse._SubParsersAction) -> None:
    """The ``corpus`` command."""
    p = sub.add_parser("corpus", help="write the frame and segment corpora (Parquet)")
    p.add_argument("--coefficients", nargs="+", required=True, help="solve tables, one per take")
    p.add_argument(
        "--annotations", nargs="*", default=[],
        help="annotate tables, same order; none (with --annotation-skipped) for a "
             "synthesis-only corpus, whose label columns are null")
    p.add_argument(
        "--annotation-skipped", default=None, metavar="WHY",
        help="the study is not annotated, because WHY: recorded in the corpus metadata "
             "(annotation_skipped) and shown in the report")
    p.add_argument(
        "--gates", nargs="*", default=[], help="gate tables (lsfcorpus gate): flags takes"
    )
    p.add_argument("--specs", nargs="+", required=True, help="actor:take:type:emotion, same order")
    p.add_argument("--rig", required=True,
                   help="rig folder the takes were solved with (recorded in the corpus metadata)")
    add_config_arg(p, "--rig-neutral", "rig_neutral",
                   help="file name of the neutral mesh inside the rig folder (recorded in the "
                        "metadata; default: %(default)s)")
    add_config_arg(p, "--rig-units", "rig_units",
                   help="length unit of the rig's OBJ files (mm, cm, m; recorded in the metadata; "
                        "default: %(default)s)")
    p.add_argument("--frames", required=True, help="output folder of the frame dataset")
    p.add_argument("--segments", required=True, help="output segments Parquet file")
    p.set_defaults(func=cmd_corpus)


def _add_manifest(sub: argparse._SubParsersAction) -> None:
    """The ``manifest`` command."""
    p = sub.add_parser("manifest", help="hash every input and output into MANIFEST.json")
    p.add_argument("--corpus", required=True, help="the corpus folder (results/corpus)")
    p.add_argument("--inputs", nargs="*", default=[], help="the study's inputs to list")
    p.add_argument("--outputs", nargs="*", default=[], help="other outputs to list")
    p.add_argument("--study", default=".", metavar="DIR",
                   help="the study folder: inputs and other outputs are recorded relative to "
                        "it, and it relative to the corpus (default: the current folder)")
    p.add_argument("--config-json", default="{}", help="the resolved config, as JSON")
    p.add_argument("--gates", nargs="*", default=[], help="gate tables: recorded per take")
    p.add_argument("--usage", nargs="*", default=None, metavar="JSON",
                   help="the usage records of the jobs that built the corpus (lsfcorpus "
                        "--usage-out): their wall and CPU seconds are recorded as 'build'")
    p.add_argument("--out", required=True, help="CORPUS/MANIFEST.json")
    p.set_defaults(func=cmd_manifest)


def _add_verify(sub: argparse._SubParsersAction) -> None:
    """The ``verify`` command."""
    p = sub.add_parser("verify", help="recompute a corpus' hashes and report any drift")
    p.add_argument("corpus", help="the corpus folder (with its MANIFEST.json)")
    p.add_argument("--root", default=None, metavar="STUDY",
                   help="the study folder the inputs are read in (default: the one the "
                        "manifest records, relative to the corpus)")
    p.add_argument("--outputs-only", action="store_true",
                   help="check only the corpus folder's own files, not the study's inputs "
                        "and other outputs")
    p.set_defaults(func=cmd_verify)


def _add_diff(sub: argparse._SubParsersAction) -> None:
    """The ``diff`` command."""
    p = sub.add_parser(
        "diff", help="what changed between two corpus versions (exit 1 when they differ)")
    p.add_argument("a", help="the first corpus folder")
    p.add_argument("b", help="the second corpus folder")
    p.add_argument("--json", action="store_true", help="print the differences as JSON")
    p.set_defaults(func=cmd_diff)


def _add_report(sub: argparse._SubParsersAction) -> None:
    """The ``report`` command."""
    p = sub.add_parser("report", help="write the self-contained HTML evaluation report")
    p.add_argument("--results", default="results",
                   help="results folder the report is built from (default: %(default)s)")
    p.add_argument("--metrics", default="reports/metrics.json",
                   help="metrics JSON of lsfcorpus evaluate; when absent the report has no scores "
                        "(default: %(default)s)")
    p.add_argument("--out", required=True, help="HTML report to write (self-contained)")
    p.set_defaults(func=cmd_report)


def _add_elan(sub: argparse._SubParsersAction) -> None:
    """The ``elan`` command."""
    p = sub.add_parser("elan", help="write a take's ELAN file for review and correction")
    p.add_argument("annotations", help="annotate table (pooled models) of the take")
    p.add_argument("--segments", default=None, help="IE segmentation table, if any")
    p.add_argument("--capture", default=None,
                   help="capture to link: the media, or with --preview a secondary file")
    p.add_argument("--preview", default=None, metavar="MP4",
                   help="the take's preview video (lsfcorpus preview) to link as the media")
    add_config_arg(p, "--tier", "annotation_tier", help="manual tier name")
    p.add_argument("--labels", nargs="+", required=True,
                   help="vocabulary of the emotion tiers; other labels are an error")
    add_config_arg(p, "--review-below", "annotate.review_confidence", type=float,
                   help="confidence (0-1) under which a labelled frame is marked for review "
                        "(default: %(default)s)")
    p.add_argument("--participant", default=None,
                   help="written as every tier's PARTICIPANT, e.g. the actor (default: none)")
    p.add_argument("--out", required=True, help="ELAN file to write (.eaf)")
    p.set_defaults(func=cmd_elan)


def _add_preview(sub: argparse._SubParsersAction) -> None:
    """The ``preview`` command."""
    p = sub.add_parser(
        "preview", help="a take's preview video for ELAN: the avatar posed by its coefficients, "
                        "on the .eaf's clock (MP4, H.264)")
    _take_rig_args(p)
    add_config_arg(p, "--fps", "elan.preview.fps", type=float, help="video frames per second")
    add_config_arg(p, "--size", "elan.preview.size", type=int, help="video height in pixels (even)")
    p.add_argument("--out", required=True, help="output .mp4")
    p.set_defaults(func=cmd_preview)


def _add_export(sub: argparse._SubParsersAction) -> None:
    """The ``export`` command."""
    p = sub.add_parser("export", help="a take's animation as glTF (.glb) and ARKit-style CSV")
    _take_rig_args(p)
    p.add_argument("--glb", required=True,
                   help="glTF binary to write (.glb): the rig with one morph target per shape, "
                        "animated by the coefficients")
    p.add_argument("--csv", required=True,
                   help="ARKit-style CSV to write (Live Link Face columns, 60 fps)")
    p.add_argument(
        "--stabilised", default=None,
        help="the take's stabilise table: the CSV's head rotation comes from its rigid "
             "transform (needs --marker-map); without it the head columns are 0")
    p.add_argument("--marker-map", default=None,
                   help="marker map of the take: turns the head frame into the rig's axes")
    p.set_defaults(func=cmd_export)


def _add_check_config(sub: argparse._SubParsersAction) -> None:
    """The ``check-config`` command."""
    p = sub.add_parser(
        "check-config", help="validate a config file against the schema; check its paths exist")
    p.add_argument("config", help="config file to check (YAML)")
    p.add_argument("--directory", default=".", metavar="DIR",
                   help="study folder the config's relative paths are read from, as "
                        "snakemake --directory (default: the current folder)")
    p.set_defaults(func=cmd_check_config)


def _add_check_study(sub: argparse._SubParsersAction) -> None:
    """The ``check-study`` command."""
    p = sub.add_parser(
        "check-study",
        help="list a study's actors, takes, annotations, frame rates and mapped markers, and "
             "stop on what the workflow cannot build (the workflow runs the same check)")
    p.add_argument("config", help="the study's config file (YAML)")
    p.add_argument("--directory", default=".", metavar="DIR",
                   help="study folder the config's relative paths are read from, as "
                        "snakemake --directory (default: the current folder)")
    p.set_defaults(func=cmd_check_study)


def _add_models_from(sub: argparse._SubParsersAction) -> None:
    """The ``models-from`` command."""
    p = sub.add_parser(
        "models-from",
        help="record where the models labelling this study came from (config models_from)")
    p.add_argument("models", help="the models_from value: a model set, corpus or study folder")
    p.add_argument("--out", required=True,
                   help="provenance JSON (results/annotate/models_from.json)")
    p.set_defaults(func=cmd_models_from)


def _take_rig_args(p: argparse.ArgumentParser) -> None:
    """The take and rig arguments of preview and export: the solve table and its rig."""
    p.add_argument("coefficients", help="solve table of the take")
    rig_args(p, rig_help="the rig folder the take was solved with")


def cmd_corpus(args: argparse.Namespace) -> None:
    """Gather every take's coefficients and labels into the corpus."""
    from lsfcorpus.corpus.stages import build_corpus

    if bool(args.annotations) == bool(args.annotation_skipped):
        raise InputError(
            None,
            "--annotations/--annotation-skipped",
            "give the annotate tables, or (a synthesis-only corpus) why there are none",
            "pass --annotations or --annotation-skipped, not both",
        )
    annotations = args.annotations or [None] * len(args.coefficients)
    if not len(args.coefficients) == len(annotations) == len(args.specs):
        raise InputError(
            None,
            "--coefficients/--annotations/--specs",
            "lists of different lengths",
            "give one of each per take",
        )
    t0 = time.perf_counter()
    built = build_corpus(
        args.frames, args.segments, args.coefficients, annotations, args.specs, rig=args.rig,
        rig_units=args.rig_units, rig_neutral=args.rig_neutral, gates=args.gates,
        annotation_skipped=args.annotation_skipped)
    flagged = built.flagged
    n = sum(built.counts.values())
    note = f", {len(flagged)} flagged by the quality gates: {sorted(flagged)}" if flagged else ""
    if args.annotation_skipped:
        note += f"; not labelled: annotation skipped: {args.annotation_skipped}"
    progress(
        "corpus", f"{built.n_takes} takes of {len(built.counts)} actors{note}", n,
        time.perf_counter() - t0
    )


def cmd_manifest(args: argparse.Namespace) -> None:
    """Write MANIFEST.json for a corpus folder."""
    from lsfcorpus.corpus.dataset import corpus_frames
    from lsfcorpus.corpus.manifest import (
        build_manifest,
        quality_summary,
        read_gates,
        write_manifest,
    )
    from lsfcorpus.io.usage import build_cost

    config = json.loads(args.config_json)
    quality = quality_summary(read_gates(args.gates)) if args.gates else None
    build = (build_cost(args.usage, n_frames=corpus_frames(args.corpus))
             if args.usage is not None else None)
    man = build_manifest(
        args.corpus, args.inputs, config, extra_outputs=args.outputs, root=args.study,
        quality=quality, build=build,
    )
    path = write_manifest(args.corpus, man)
    if Path(args.out).resolve() != path.resolve():
        raise InputError(
            args.out, "--out", "the manifest lives in the corpus folder", f"use --out {path}"
        )
    progress(
        "manifest",
        f"corpus version {man['corpus_version']}: {len(man['inputs'])} inputs, "
        f"{len(man['outputs'])} outputs"
        + (f"; built by {build['n_jobs']} jobs in {build['cpu_s']:,.0f} CPU-s "
           f"({build['frames_per_cpu_s'] or 0:,.0f} frames per CPU-second)" if build else ""),
    )


def cmd_verify(args: argparse.Namespace) -> None:
    """Exit 1 and list the drift when any hash differs from the manifest; say which files
    were not checked (the study's, when the corpus came without it)."""
    from lsfcorpus.corpus.manifest import verify_report

    r = verify_report(args.corpus, root=args.root, outputs_only=args.outputs_only)
    checked = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in r.checked.items())
    skipped = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in r.skipped.items() if n)
    if args.outputs_only:
        note = f"; not checked (--outputs-only): {skipped}" if skipped else ""
    elif not r.study_present:
        note = (f"; inputs not present: the study is not at {r.study} ({skipped} not "
                "checked; give --root STUDY to check them)")
    else:
        note = f" (study {r.study})"
    if r.problems:
        print(f"corpus {r.version}: {len(r.problems)} problem(s) in {checked}{note}",
              file=sys.stderr)
        for line in r.problems:
            print(f"  {line}", file=sys.stderr)
        raise SystemExit(1)
    print(f"corpus {r.version}: every hash matches the manifest: {checked}{note}")


def cmd_diff(args: argparse.Namespace) -> None:
    """Print what changed between two corpus folders; exit 1 when they differ (as diff)."""
    from lsfcorpus.corpus.manifest import diff, format_diff

    d = diff(args.a, args.b)
    print(json.dumps(d, indent=1) if args.json else format_diff(d))
    if not d["equal"]:
        raise SystemExit(1)


def cmd_models_from(args: argparse.Namespace) -> None:
    """Hash the borrowed model set and name the corpus version of the study that trained it."""
    from lsfcorpus.corpus.manifest import models_provenance
    from lsfcorpus.io.atomic import atomic_write_text

    doc = models_provenance(args.models)
    atomic_write_text(Path(args.out), json.dumps(doc, indent=1, sort_keys=True) + "\n")
    t = doc["trained_in"]
    progress("models-from", f"{doc['folder']}: corpus {t['corpus_version']}"
             + ("" if t["verified"] else f" (not verified: {t.get('note')})"))


def cmd_report(args: argparse.Namespace) -> None:
    """Render reports/evaluation.html from what the stages wrote."""
    from lsfcorpus.report.html import write_report

    t0 = time.perf_counter()
    write_report(args.results, args.metrics, args.out)
    progress("report", str(args.out), seconds=time.perf_counter() - t0)


def cmd_elan(args: argparse.Namespace) -> None:
    """ELAN tiers: automatic labels, confidence, review spans, IE segmentation, manual labels."""
    from lsfcorpus.corpus.stages import annotated_take_eaf
    from lsfcorpus.io.tables import read_table

    df, meta = read_table(args.annotations)
    phase = read_table(args.segments)[0]["phase"].to_numpy(object) if args.segments else None
    tiers = annotated_take_eaf(
        args.out, df, meta, phase=phase, labels=args.labels, source=args.annotations,
        review_below=args.review_below, manual_tier=args.tier, media=args.capture,
        preview=args.preview, participant=args.participant)
    progress("elan", f"{args.out}: " + ", ".join(f"{k} {len(v)}" for k, v in tiers.items()))


def _take_and_rig(args: argparse.Namespace) -> tuple[pd.DataFrame, dict, Rig, np.ndarray]:
    """A take's solve table, its metadata, the rig it was solved with (``--rig``) and the
    coefficients ``(n_frames, n_shapes)`` (float64, a copy)."""
    from lsfcorpus.io.rig import load_rig
    from lsfcorpus.io.tables import read_table

    df, meta = read_table(args.coefficients)
    rig = load_rig(args.rig, neutral=args.rig_neutral, units=args.rig_units,
                   cache_dir=cache_dir(args))
    if list(rig.shape_names) != meta["shapes"]:
        raise InputError(
            args.coefficients,
            "shapes",
            "solved with another rig than --rig",
            "rerun 'solve' with this rig",
        )
    return df, meta, rig, df[[f"bs_{s}" for s in meta["shapes"]]].to_numpy(float, copy=True)


def cmd_preview(args: argparse.Namespace) -> None:
    """The take's preview MP4: frame i shows the avatar at i / fps from the take's start."""
    from lsfcorpus.cli import naming
    from lsfcorpus.report.video import ffmpeg_exe, write_preview

    t0 = time.perf_counter()
    ffmpeg_exe()  # before any work, and not blamed on the take
    df, meta, rig, X = _take_and_rig(args)
    if "valid" in df:
        X[~df["valid"].to_numpy(bool)] = float("nan")  # bridged, not drawn
    with naming(args.coefficients):
        info = write_preview(args.out, rig.neutral, rig.faces, rig.deltas, X, meta["rate"],
                             fps=args.fps, size=args.size, threads=args.threads or 1)
    progress(
        "preview",
        f"{args.out}: {info['frames']} frames of {info['width']}x{info['height']} at "
        f"{info['fps']:g} fps ({info['duration_s']:.2f} s)",
        len(df),
        time.perf_counter() - t0,
    )


def cmd_export(args: argparse.Namespace) -> None:
    """glTF 2.0 binary with morph targets and a weights animation, and a Live Link Face CSV."""
    from lsfcorpus.corpus.gltf import write_glb
    from lsfcorpus.corpus.livelink import write_arkit_csv

    t0 = time.perf_counter()
    df, meta, rig, weights = _take_and_rig(args)
    head = _export_head(args, len(df), rig.neutral) if args.stabilised else None
    info = write_glb(
        args.glb,
        rig.neutral,
        rig.faces,
        rig.deltas,
        rig.shape_names,
        weights,
        meta["rate"],
        name=Path(args.coefficients).stem,
    )
    csv = write_arkit_csv(args.csv, df["time_s"].to_numpy(), weights, rig.shape_names,
                          meta["rate"], head=head)
    progress(
        "export",
        f"{args.glb}: {info['bytes'] / 1e6:.1f} MB, {info['held_frames']} invalid frames held; "
        f"{args.csv}: {csv['rows']} rows at 60 fps, written as 0 (not in the rig): "
        f"{csv['missing'] or 'none'}, left out (no ARKit name): {csv['unmapped'] or 'none'}",
        len(df),
        time.perf_counter() - t0,
    )


def _export_head(args: argparse.Namespace, n_frames: int, rig_neutral: np.ndarray) -> np.ndarray:
    """HeadYaw/Pitch/Roll per frame from the stabilise table and the marker map."""
    from lsfcorpus.corpus.livelink import stabilised_head_angles
    from lsfcorpus.io.markermap import read_marker_map
    from lsfcorpus.io.tables import read_table

    if not args.marker_map:
        raise InputError(None, "--marker-map", "--stabilised needs the take's marker map",
                         "pass --marker-map")
    st, st_meta = read_table(args.stabilised)
    if len(st) != n_frames:
        raise InputError(args.stabilised, "frames",
                         f"{len(st)} frames, the coefficients have {n_frames}",
                         "rerun 'stabilise' and 'solve' for this take")
    mm = read_marker_map(args.marker_map)
    labels = [lab for lab in st_meta.get("labels", []) if lab in mm.markers]
    vertices = [int(mm.vertices[mm.markers.index(lab)]) for lab in labels]
    try:
        return stabilised_head_angles(st, labels, vertices, rig_neutral)
    except ValueError as exc:
        raise InputError(args.stabilised, "rigid transform", str(exc),
                         "rerun 'stabilise' for this take") from None


def cmd_check_config(args: argparse.Namespace) -> None:
    """Validate a config, check that its paths exist, and print it with defaults filled in."""
    import yaml

    from lsfcorpus.config import check_config_paths, load_config

    config = load_config(args.config)
    check_config_paths(config, args.config, args.directory)
    print(yaml.safe_dump(config, sort_keys=False), end="")


def cmd_check_study(args: argparse.Namespace) -> None:
    """Print the study check; the first problem found is the error (exit 2)."""
    from lsfcorpus.config import load_config
    from lsfcorpus.io.study import check_study

    result = check_study(load_config(args.config), args.config, args.directory)
    print("\n".join(result.summary()))
    if result.problems:
        raise result.problems[0]
