"""Corpus stages: corpus, manifest, verify, diff, report, elan, export, check-config,
check-study."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from lsfcorpus.cli import progress
from lsfcorpus.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the corpus sub-commands."""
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
    p.add_argument("--rig", required=True)
    p.add_argument("--rig-neutral", default="neutral.obj")
    p.add_argument("--rig-units", default="cm")
    p.add_argument("--frames", required=True, help="output folder of the frame dataset")
    p.add_argument("--segments", required=True, help="output segments Parquet file")
    p.set_defaults(func=cmd_corpus)

    p = sub.add_parser("manifest", help="hash every input and output into MANIFEST.json")
    p.add_argument("--corpus", required=True)
    p.add_argument("--inputs", nargs="*", default=[])
    p.add_argument("--outputs", nargs="*", default=[], help="other outputs to list")
    p.add_argument("--config-json", default="{}")
    p.add_argument("--gates", nargs="*", default=[], help="gate tables: recorded per take")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_manifest)

    p = sub.add_parser("verify", help="recompute a corpus' hashes and report any drift")
    p.add_argument("corpus")
    p.add_argument("--root", default=".", help="folder the manifest's input paths are relative to")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("diff", help="what changed between two corpus versions")
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_diff)

    p = sub.add_parser("report", help="write the self-contained HTML evaluation report")
    p.add_argument("--results", default="results")
    p.add_argument("--metrics", default="reports/metrics.json")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("elan", help="write a take's ELAN file for review and correction")
    p.add_argument("annotations", help="annotate table (pooled models) of the take")
    p.add_argument("--segments", default=None, help="IE segmentation table, if any")
    p.add_argument("--capture", default=None, help="capture to link as media")
    p.add_argument("--tier", default="emotion", help="manual tier name")
    p.add_argument("--labels", nargs="+", required=True)
    p.add_argument("--review-below", type=float, default=0.6)
    p.add_argument("--participant", default=None)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_elan)

    p = sub.add_parser("export", help="a take's animation as glTF (.glb) and ARKit-style CSV")
    p.add_argument("coefficients", help="solve table of the take")
    p.add_argument("--rig", required=True)
    p.add_argument("--rig-neutral", default="neutral.obj")
    p.add_argument("--rig-units", default="cm")
    p.add_argument("--cache-dir", default="results/cache/rig")
    p.add_argument("--glb", required=True)
    p.add_argument("--csv", required=True)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser(
        "check-config", help="validate a config file against the schema; check its paths exist")
    p.add_argument("config")
    p.add_argument("--directory", default=".", metavar="DIR",
                   help="study folder the config's relative paths are read from, as "
                        "snakemake --directory (default: the current folder)")
    p.set_defaults(func=cmd_check_config)

    p = sub.add_parser(
        "check-study",
        help="list a study's actors, takes, annotations, frame rates and mapped markers, and "
             "stop on what the workflow cannot build (the workflow runs the same check)")
    p.add_argument("config")
    p.add_argument("--directory", default=".", metavar="DIR",
                   help="study folder the config's relative paths are read from, as "
                        "snakemake --directory (default: the current folder)")
    p.set_defaults(func=cmd_check_study)


def cmd_corpus(args: argparse.Namespace) -> None:
    """Gather every take's coefficients and labels into the corpus."""
    from lsfcorpus.corpus.dataset import TakeFrames, corpus_metadata, unlabelled, write_corpus
    from lsfcorpus.io.tables import read_table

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
    flags = _gate_flags(args.gates)
    takes, shapes, rates = [], None, {}
    for coef, ann, spec in zip(args.coefficients, annotations, args.specs, strict=True):
        actor, take, take_type, emotion = spec.split(":")
        if args.gates and (actor, take) not in flags:
            raise InputError(
                args.gates[0],
                "take",
                f"no quality gate row for {actor}/{take}",
                "rerun 'gate' for the actor's current takes",
            )
        c, meta = read_table(coef)
        a = unlabelled(len(c)) if ann is None else read_table(ann)[0]
        shapes = shapes or meta["shapes"]
        if meta["shapes"] != shapes:
            raise InputError(
                coef,
                "shapes",
                "takes were solved with different rigs",
                "rebuild every take with one rig",
            )
        rates[f"{actor}/{take}"] = meta["rate"]
        takes.append(
            TakeFrames(
                actor, take, take_type, emotion or None, c, a, meta["rate"],
                quality_flag=flags.get((actor, take)),
            )
        )
    flagged = {f"{t.actor}/{t.take}": t.quality_flag for t in takes if t.quality_flag}
    meta = corpus_metadata(
        shapes,
        rig=str(args.rig),
        rates=rates,
        rig_units=args.rig_units,
        rig_neutral=args.rig_neutral,
        quality_flags=dict(sorted(flagged.items())),
        **({"annotation_skipped": args.annotation_skipped} if args.annotation_skipped else {}),
    )
    counts = write_corpus(args.frames, args.segments, takes, shapes, meta)
    n = sum(counts.values())
    note = f", {len(flagged)} flagged by the quality gates: {sorted(flagged)}" if flagged else ""
    if args.annotation_skipped:
        note += f"; not labelled: annotation skipped: {args.annotation_skipped}"
    progress(
        "corpus", f"{len(takes)} takes of {len(counts)} actors{note}", n, time.perf_counter() - t0
    )


def _gate_flags(paths: list[str]) -> dict[tuple[str, str], str | None]:
    """``(actor, take) -> quality_flag`` (None when the take passed) from gate tables."""
    from lsfcorpus.corpus.manifest import read_gates

    table = read_gates(paths)
    return {
        (a, t): (f or None)
        for a, t, f in table[["actor", "take", "quality_flag"]].itertuples(index=False)
    }


def cmd_manifest(args: argparse.Namespace) -> None:
    """Write MANIFEST.json for a corpus folder."""
    from lsfcorpus.corpus.manifest import (
        build_manifest,
        quality_summary,
        read_gates,
        write_manifest,
    )

    config = json.loads(args.config_json)
    quality = quality_summary(read_gates(args.gates)) if args.gates else None
    man = build_manifest(
        args.corpus, args.inputs, config, extra_outputs=args.outputs, quality=quality
    )
    path = write_manifest(args.corpus, man)
    if Path(args.out).resolve() != path.resolve():
        raise InputError(
            args.out, "--out", "the manifest lives in the corpus folder", f"use --out {path}"
        )
    progress(
        "manifest",
        f"corpus version {man['corpus_version']}: {len(man['inputs'])} inputs, "
        f"{len(man['outputs'])} outputs",
    )


def cmd_verify(args: argparse.Namespace) -> None:
    """Exit 1 and list the drift when any hash differs from the manifest."""
    from lsfcorpus.corpus.manifest import read_manifest, verify

    problems = verify(args.corpus, root=args.root)
    version = read_manifest(args.corpus)["corpus_version"]
    if problems:
        print(f"corpus {version}: {len(problems)} problem(s)", file=sys.stderr)
        for line in problems:
            print(f"  {line}", file=sys.stderr)
        raise SystemExit(1)
    print(f"corpus {version}: every hash matches the manifest")


def cmd_diff(args: argparse.Namespace) -> None:
    """Print what changed between two corpus folders."""
    from lsfcorpus.corpus.manifest import diff, format_diff

    d = diff(args.a, args.b)
    print(json.dumps(d, indent=1) if args.json else format_diff(d))


def cmd_report(args: argparse.Namespace) -> None:
    """Render reports/evaluation.html from what the stages wrote."""
    from lsfcorpus.report.html import write_report

    t0 = time.perf_counter()
    write_report(args.results, args.metrics, args.out)
    progress("report", str(args.out), seconds=time.perf_counter() - t0)


def cmd_elan(args: argparse.Namespace) -> None:
    """ELAN tiers: automatic labels, confidence, review spans, IE segmentation, manual labels."""
    from lsfcorpus.corpus.elan import write_take_eaf
    from lsfcorpus.io.tables import read_table

    df, meta = read_table(args.annotations)
    phase = None
    if args.segments:
        seg, _ = read_table(args.segments)
        phase = seg["phase"].to_numpy(object)
    manual = df["label_manual"].to_numpy(object)
    review_below, review_conf = args.review_below, None
    if "review_confidence_hmm" in df and (meta.get("review_below") or {}).get("hmm") is not None:
        # the annotate stage's review confidence and the threshold chosen on held-out takes
        review_below = float(meta["review_below"]["hmm"])
        review_conf = (df["review_confidence_hmm"]  # the flagged (capped) frames only
                       .where(df["review_hmm"].astype(bool)).to_numpy(float))
    tiers = write_take_eaf(
        args.out,
        meta["rate"],
        len(df),
        df["label_hmm"].to_numpy(object),
        df["confidence_hmm"].to_numpy(float),
        phase=phase,
        label_manual=manual if any(m is not None for m in manual) else None,
        manual_tier=args.tier,
        media=args.capture,
        review_below=review_below,
        labels=args.labels,
        participant=args.participant,
        review_confidence=review_conf,
    )
    progress("elan", f"{args.out}: " + ", ".join(f"{k} {len(v)}" for k, v in tiers.items()))


def cmd_export(args: argparse.Namespace) -> None:
    """glTF 2.0 binary with morph targets and a weights animation, and a Live Link Face CSV."""
    from lsfcorpus.corpus.gltf import write_arkit_csv, write_glb
    from lsfcorpus.io.rig import load_rig
    from lsfcorpus.io.tables import read_table

    t0 = time.perf_counter()
    df, meta = read_table(args.coefficients)
    rig = load_rig(
        args.rig, neutral=args.rig_neutral, units=args.rig_units, cache_dir=args.cache_dir
    )
    if list(rig.shape_names) != meta["shapes"]:
        raise InputError(
            args.coefficients,
            "shapes",
            "solved with another rig than --rig",
            "rerun 'solve' with this rig",
        )
    weights = df[[f"bs_{s}" for s in meta["shapes"]]].to_numpy(float)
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
    write_arkit_csv(args.csv, df["time_s"].to_numpy(), weights, rig.shape_names, meta["rate"])
    progress(
        "export",
        f"{args.glb}: {info['bytes'] / 1e6:.1f} MB, {info['held_frames']} invalid frames held",
        len(df),
        time.perf_counter() - t0,
    )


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
