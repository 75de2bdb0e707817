"""``reports/evaluation.html``: one self-contained page (images embedded) built from what the
stages wrote: the corpus summary, synthesis quality and the regularisation-mode comparison,
an IE segmentation (paper fig. 4), annotation timelines (paper fig. 3), and the evaluation
of both annotators under both protocols."""

from __future__ import annotations

import base64
import html
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from lsfcorpus.io.atomic import atomic_write_text

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;
max-width:1100px;color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.6em;margin-bottom:.2em} h2{border-bottom:2px solid #ddd;padding-bottom:.2em;
margin-top:2em} h3{margin-top:1.4em}
table{border-collapse:collapse;margin:.6em 0;font-size:.86em;max-width:100%}
th,td{border:1px solid #ccc;padding:.25em .45em;text-align:right}
th{background:#f3f3f3;font-weight:600;vertical-align:bottom}
td:first-child,th:first-child{text-align:left}
dl.prov{display:grid;grid-template-columns:max-content 1fr;gap:.15em 1em;margin:.6em 0}
dl.prov dt{font-weight:600} dl.prov dd{margin:0;font-family:ui-monospace,monospace}
pre.config{font-size:.8em;background:#f7f7f7;padding:.6em;overflow-x:auto;max-height:32em}
.strips{display:grid;grid-template-columns:repeat(auto-fill,minmax(520px,1fr));gap:.4em 1em}
.strips figure{margin:0} .legend span{display:inline-block;margin-right:1em}
.legend i{display:inline-block;width:1.1em;height:.9em;margin-right:.3em;vertical-align:-.1em}
img{max-width:100%;border:1px solid #eee;margin:.4em 0} figure{margin:1em 0}
.note{color:#555;font-size:.9em} .grid{display:flex;flex-wrap:wrap;gap:1em}
.grid figure{margin:0;flex:1 1 480px} figcaption{font-size:.85em;color:#555}
nav a{margin-right:1em}
tr.fail td{background:#fde0e0;color:#a00000;font-weight:600}
p.fail{color:#a00000;font-weight:600}
"""
SECTIONS = [
    ("provenance", "Provenance"),
    ("summary", "Corpus"),
    ("synthesis", "Synthesis quality"),
    ("segmentation", "IE segmentation"),
    ("timelines", "Annotation timelines"),
    ("evaluation", "Evaluation"),
]


def _png_text(data: bytes) -> dict[str, str]:
    """The tEXt chunks of a PNG (matplotlib's ``savefig(metadata=...)``)."""
    import struct

    out, pos = {}, 8
    while pos + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if kind == b"tEXt":
            key, _, value = data[pos + 8:pos + 8 + n].partition(b"\0")
            out[key.decode("latin-1")] = value.decode("latin-1")
        elif kind == b"IDAT":
            break  # text chunks come first in matplotlib's files
        pos += 12 + n
    return out


def _img(path: Path, alt: str) -> str:
    """The PNG embedded; one that records its smallest font (``FONT_PX_KEY``) is shown at
    its own pixel width and carries that size (``data-font-px``) for the legibility check."""
    from lsfcorpus.report.meshrender import FONT_PX_KEY

    raw = path.read_bytes()
    data = base64.b64encode(raw).decode()
    font = _png_text(raw).get(FONT_PX_KEY)
    extra = ""
    if font:
        import struct

        width = struct.unpack(">I", raw[16:20])[0]  # IHDR
        extra = f' data-font-px="{html.escape(font)}" style="width:{width}px"'
    return f'<img alt="{html.escape(alt)}"{extra} src="data:image/png;base64,{data}">'


def _table(
    df: pd.DataFrame, floatfmt: str = "{:.3g}", row_classes: list[str] | None = None
) -> str:
    """An HTML table; ``row_classes`` gives each row a CSS class (e.g. ``fail``: red)."""

    def cell(v: Any) -> str:
        if isinstance(v, float | np.floating):
            return "–" if not np.isfinite(v) else floatfmt.format(v)
        return html.escape(str(v))

    # A long snake_case header may break after an underscore: every table fits 1,400 px.
    head = "".join(f"<th>{html.escape(str(c)).replace('_', '_<wbr>')}</th>"
                   for c in df.columns)
    classes = row_classes or [""] * len(df)
    rows = "".join(
        (f'<tr class="{c}">' if c else "<tr>")
        + "".join(f"<td>{cell(v)}</td>" for v in row)
        + "</tr>"
        for row, c in zip(df.itertuples(index=False), classes, strict=True)
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"


#: Libraries whose versions the provenance block records (distribution names).
LIBRARIES = ("numpy", "scipy", "numba", "hmmlearn", "scikit-learn", "pandas", "pyarrow",
             "snakemake")


def _build_time() -> str:
    """The report's build time, UTC ISO 8601; ``SOURCE_DATE_EPOCH`` (reproducible builds)
    overrides the clock."""
    import datetime as dt
    import os

    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    when = (dt.datetime.fromtimestamp(int(epoch), dt.UTC) if epoch.isdigit()
            else dt.datetime.now(dt.UTC))
    return when.replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _seeds(node: Any, prefix: str = "") -> dict[str, Any]:
    """Every config key naming a seed (``seed``, ``n_seeds`` …), by dotted path."""
    out: dict[str, Any] = {}
    if isinstance(node, dict):
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                out |= _seeds(v, key + ".")
            elif "seed" in str(k).lower():
                out[key] = v
    return out


def provenance(results: Path) -> dict[str, Any]:
    """What a citation of the corpus needs: its version, the lsfcorpus version and git commit
    that built it (``unknown`` outside git), the config with the schema's defaults filled,
    its seeds, the report's build time, Python, the numeric platform of the corpus job
    (from the manifest) and the key libraries' versions. Never fails:
    a missing piece reads ``unknown``."""
    import copy
    import platform
    from importlib.metadata import PackageNotFoundError, version

    from lsfcorpus import __version__
    from lsfcorpus.config import validate_config
    from lsfcorpus.corpus.manifest import git_commit
    from lsfcorpus.errors import InputError

    man_path = results / "corpus" / "MANIFEST.json"
    try:
        man = json.loads(man_path.read_text()) if man_path.is_file() else {}
    except (OSError, ValueError):
        man = {}
    raw = man.get("config") if isinstance(man.get("config"), dict) else {}
    try:
        config = validate_config(copy.deepcopy(raw)) if raw else {}
    except InputError:
        config = raw  # as recorded: a config of another lsfcorpus version
    libraries = {}
    for name in LIBRARIES:
        try:
            libraries[name] = version(name)
        except PackageNotFoundError:
            libraries[name] = "not installed"
    return {
        "corpus_version": str(man.get("corpus_version") or "unknown"),
        "lsfcorpus_version": str(man.get("lsfcorpus_version") or __version__),
        "git_commit": str(man.get("git_commit") or git_commit() or "unknown"),
        "built": _build_time(),
        "python": platform.python_version(),
        "platform": _platform_line(man.get("platform")),
        "build": man.get("build") if isinstance(man.get("build"), dict) else None,
        "libraries": libraries,
        "seeds": _seeds(config),
        "config": config,
    }


def _platform_line(plat: Any) -> str:
    """The manifest's numeric platform in one line (``unknown`` for a manifest without one)."""
    if not isinstance(plat, dict):
        return "unknown"
    keys = ("machine", "cpu", "numpy_simd", "numba_cpu", "blas")
    return "; ".join(f"{k} {plat.get(k, 'unknown')}" for k in keys)


def _provenance(prov: dict[str, Any]) -> str:
    """The provenance block: the facts as a list, the whole config folded away."""
    import yaml

    facts = [
        ("corpus version", prov["corpus_version"]),
        ("lsfcorpus version", prov["lsfcorpus_version"]),
        ("git commit", prov["git_commit"]),
        ("seeds", ", ".join(f"{k} = {v}" for k, v in prov["seeds"].items()) or "unknown"),
        ("report built (UTC)", prov["built"]),
        ("Python", prov["python"]),
        ("numeric platform", prov["platform"]),
        *((name, v) for name, v in prov["libraries"].items()),
    ]
    build = prov.get("build")
    if build and build.get("n_jobs"):
        facts.insert(3, ("build", _build_line(build)))
    items = "".join(f'<dt>{html.escape(k)}</dt><dd data-field="{html.escape(k)}">'
                    f"{html.escape(str(v))}</dd>" for k, v in facts)
    config = (yaml.safe_dump(prov["config"], sort_keys=True, allow_unicode=True)
              if prov["config"] else "unknown (no MANIFEST.json)\n")
    return (
        "<p>To cite this corpus, give its version; to rebuild it, the source at the commit and "
        "the config below (every key, the schema's defaults filled in). The report's build "
        "time is not part of the corpus version (the version hashes the corpus files only). "
        "A rebuild gives the same version on the same kind of machine (the numeric platform "
        "below); another CPU kind rounds differently, and its version differs: "
        "<code>lsfcorpus diff</code> says by how much.</p>"
        f'<dl class="prov">{items}</dl>'
        "<details><summary>Config (defaults filled)</summary>"
        f'<pre class="config">{html.escape(config)}</pre></details>'
    )


def _build_line(b: dict) -> str:
    """What the jobs that built the corpus cost, from the manifest's ``build`` record."""
    fps = b.get("frames_per_cpu_s")
    top = ", ".join(f"{k} {v['cpu_s']:.0f}" for k, v in sorted(
        (b.get("per_stage") or {}).items(), key=lambda kv: -kv[1]["cpu_s"])[:5])
    return (f"{b['n_jobs']} jobs, {b['cpu_s']:,.0f} CPU-s"
            + (f" for {b['n_frames']:,} frames ({fps:,.0f} frames per CPU-second)"
               if fps else "")
            + f", {b['busy_wall_s']:,.0f} s wall while they ran"
            + (f" ({b['n_unrecorded']} jobs without a usage record)" if b.get("n_unrecorded")
               else "")
            + (f"; CPU-s by stage: {top}" if top else ""))


def _split_table(df: pd.DataFrame, keys: list[str], per: int = 8) -> str:
    """A wide table as several, each with the ``keys`` columns and at most ``per`` others
    (a table of many columns would not fit 1,400 px)."""
    keys = [k for k in keys if k in df.columns]
    rest = [c for c in df.columns if c not in keys]
    if len(rest) <= per:
        return _table(df)
    n = -(-len(rest) // per)
    size = -(-len(rest) // n)  # even chunks
    return "".join(_table(df[keys + rest[i:i + size]]) for i in range(0, len(rest), size))


def _summary(results: Path) -> tuple[str, dict]:
    from lsfcorpus.corpus.dataset import read_corpus_meta, read_frames

    frames = read_frames(
        results / "corpus" / "frames",
        columns=["actor", "take", "take_type", "time_s", "valid", "label_auto"],
    )
    meta = read_corpus_meta(results / "corpus" / "frames")
    man_path = results / "corpus" / "MANIFEST.json"
    version = json.loads(man_path.read_text())["corpus_version"] if man_path.is_file() else "?"
    rates = meta.get("frame_rate_hz", {})
    per_take = (
        frames.groupby(["actor", "take", "take_type"], observed=True)
        .agg(frames=("time_s", "size"), valid=("valid", "mean"))
        .reset_index()
    )
    per_take["duration_s"] = [
        n / rates.get(f"{a}/{t}", np.nan)
        for a, t, n in zip(per_take["actor"], per_take["take"], per_take["frames"], strict=True)
    ]
    per_actor = (
        per_take.groupby("actor")
        .agg(takes=("take", "size"), frames=("frames", "sum"), duration_s=("duration_s", "sum"))
        .reset_index()
    )
    facts = {
        "version": version,
        "actors": int(per_take["actor"].nunique()),
        "takes": len(per_take),
        "frames": int(per_take.frames.sum()),
        "duration_s": float(per_take.duration_s.sum()),
        "shapes": len(meta.get("shapes", [])),
        "valid": float(frames.valid.mean()),
        "annotation_skipped": meta.get("annotation_skipped"),
    }
    body = (
        f"<p>Corpus version <b>{html.escape(version)}</b> (schema "
        f"{html.escape(str(meta.get('schema_version')))}); rig "
        f"<code>{html.escape(str(meta.get('rig')))}</code> with {facts['shapes']} blendshapes. "
        f"{facts['actors']} actors, {facts['takes']} takes, {facts['frames']:,} frames, "
        f"{facts['duration_s'] / 60:.1f} min; "
        f"{100 * facts['valid']:.2f}% of frames solved (the rest are flagged invalid).</p>"
        + _table(per_actor, "{:.1f}")
    )
    if facts["annotation_skipped"]:
        body += f"<p><b>Synthesis only</b>: {_skipped(facts['annotation_skipped'])}</p>"
    flagged = meta.get("quality_flags") or {}
    if flagged:
        body += (
            f'<p class="fail">{len(flagged)} takes are flagged by the quality gates '
            f"(quality_flag): {html.escape(', '.join(sorted(flagged)))}; see "
            '<a href="#synthesis">Synthesis quality</a>.</p>'
        )
    return body, facts


def _skipped(reason: str) -> str:
    """The one line saying why a synthesis-only corpus has no labels."""
    return (f"annotation was skipped: {html.escape(reason)}. The corpus holds the "
            "coefficients, animation and quality of every take; its label columns are empty. "
            "Annotate IE takes for every emotion (and an SE take to score on) to label it.")


def _models_from(results: Path, scored: bool) -> str:
    """Which models labelled the takes when they came from another study (config
    models_from): their folder, what trained them and that study's corpus version; and
    whether the labels are scored. Empty for a study that trained its own models."""
    path = results / "annotate" / "models_from.json"
    if not path.is_file():
        return ""
    doc = json.loads(path.read_text())
    info, trained = doc.get("model_set") or {}, doc.get("trained_in") or {}
    version = trained.get("corpus_version")
    where = (f"corpus version <b>{html.escape(str(version))}</b> "
             f"(<code>{html.escape(str(trained.get('manifest')))}</code>"
             + ("" if trained.get("verified") else
                f"; not verified: {html.escape(str(trained.get('note')))}") + ")"
             if version else f"corpus version unknown: {html.escape(str(trained.get('note')))}")
    takes = info.get("training_takes") or []
    what = (f"trained on {len(takes)} IE takes of {', '.join(map(html.escape, info['actors']))}"
            f" at {info['rate_hz']:g} Hz with lsfcorpus {html.escape(info['lsfcorpus_version'])}"
            if takes else "no model_set.json beside them: their training takes are not known")
    return (
        f"<p><b>Labelled with models trained elsewhere</b> (models_from "
        f"<code>{html.escape(doc['models_from'])}</code>): model set "
        f"<code>{html.escape(doc['folder'])}</code>, {what}; the study that trained them "
        f"built {where}. Nothing was trained here.</p>"
        + ("" if scored else
           "<p><b>Labels unscored</b>: no SE take of this study has a manual annotation, so "
           "the labels were not evaluated (annotate an SE take to score them).</p>")
    )


#: Per-mode columns of the synthesis table, in order (those present are shown).
MODE_METRICS = (
    "coef_rmse",
    "coef_max_abs_err",
    "marker_residual_mm",
    "marker_residual_p95_mm",
    "cv_error_mm",
    "rest_coef_sum",
    "rest_coef_sum_true",
    "cardinality",
    "roughness",
    "fraction_outside",
    "thinshell_energy",
    "iterations_mean",
)


def _synthesis(results: Path, tmp: Path) -> str:
    q = results / "quality" / "synthesis_quality.csv"
    out = [_gates(results)]
    if not q.is_file():
        return "\n".join([*out, "<p>No synthesis quality table.</p>", _strengths(results),
                          _markers(results, tmp)])
    df = pd.read_csv(q)
    metrics = [c for c in MODE_METRICS if c in df.columns]
    mean = df.groupby("mode", sort=False)[metrics].mean().reset_index()
    frames = df.groupby("mode", sort=False)["n_valid"].sum().to_numpy()
    mean.insert(1, "frames", [f"{int(n):,}" for n in frames])
    default = ""
    if "default" in df.columns:
        modes = df.loc[df["default"].astype(str) == "True", "mode"].unique()
        if len(modes):
            default = str(modes[0])
            mean["mode"] = [f"{m} (default)" if m == default else m for m in mean["mode"]]
    variant = ""
    if df["mode"].astype(str).str.endswith(" retarget").any():
        variant = ("; the row named '&lt;mode&gt;, &lt;kernel&gt; retarget' is the default mode "
                   "on the take retargeted with the other RBF kernel (cubic: eq. 1 as the paper "
                   "writes it, the schema's default; thin_plate_spline: r² log r), solved "
                   "with the strengths chosen for the default kernel (so it leans toward the "
                   "default) and measured against its own targets")
    sample = ""
    if "take_frames" in df.columns:
        first = df.drop_duplicates(["actor", "take"])
        n, total = int(first["n_frames"].sum()), int(first["take_frames"].sum())
        sample = (" on a sample of each take, "
                  + (f"{n:,} of its {total:,} frames ({100 * n / max(total, 1):.0f} %): windows "
                     "of consecutive frames around its most expressive and its quietest frame "
                     "(quality.window_s), the temporal mode solved there with a margin on "
                     "either side; the corpus mode's rows are the corpus solve on those frames"
                     if n < total else "every frame (quality.window_s: null)"))
    out += [
        "<p>Every take solved in each regularisation mode" + sample + ", with the same "
        "parameters as the corpus' solve"
        + (f" (the corpus is solved in <b>{html.escape(default)}</b>, marked default)"
           if default else "")
        + variant
        + ". Means over takes: coefficient RMSE against the ground truth where "
        "it is known (demo takes); marker residual in mm in avatar space (mean and 95th "
        "percentile of the per-frame RMS); cross-validated held-out-marker error of the "
        "strengths chosen for the default mode (– when they were fixed in the config); "
        "<b>rest sum</b>: coefficient sum on neutral frames (0 for a face at rest), and "
        "beside it the same sum of the ground truth where it is known (a captured neutral "
        "face is rarely exactly at rest: the demo's has idle motion and blinks); "
        "<b>cardinality</b>: shapes above 0.05 per frame; <b>roughness</b>: mean |second "
        "difference| of the coefficients over consecutive frames; fraction of coefficients "
        "outside [l_inf, l_sup]; thin-shell energy XᵀGX.</p>",
        _table(mean),
        _strengths(results),
    ]
    fig = results / "quality" / "modes.png"
    if fig.is_file():
        out.append(
            "<figure>" + _img(fig, "mesh in each mode") + "<figcaption>The avatar at "
            "the same peak frame solved in each mode (cf. the paper's fig. 2); beneath, each "
            "vertex coloured by its distance to the mesh the frame's ground truth poses (demo "
            "takes; else to the corpus' mode), one colour scale for every mode; the frame's "
            "numbers under each.</figcaption></figure>"
        )
    out.append("<details><summary>Per take</summary>"
               + _split_table(df, ["actor", "take", "mode"]) + "</details>")
    out.append(_markers(results, tmp))
    return "\n".join(out)


def _markers(results: Path, tmp: Path, n_worst: int = 5, fold_over: int = 4) -> str:
    """Where the residual comes from: each actor's markers on the face coloured by their
    median and 95th-percentile residual in the corpus' mode (the worst of the actor's
    takes), and the ``n_worst`` largest of each in a table with their ranks; the figure
    folded beyond ``fold_over`` actors."""
    from lsfcorpus.report.figures import marker_residual_figure

    path = results / "quality" / "marker_residuals.csv"
    if not path.is_file():
        return ""
    df = pd.read_csv(path, dtype={"actor": str, "take": str, "marker": str})
    if df.empty:
        return ""
    # Per actor and marker, the worst take: a marker bad in one take of many stays visible.
    worst_take = df.loc[df["p95_mm"].fillna(-np.inf).groupby(
        [df["actor"], df["marker"]], sort=False).idxmax(), ["actor", "marker", "take"]]
    per = (df.groupby(["actor", "marker"], sort=False)
           .agg(x_mm=("x_mm", "first"), y_mm=("y_mm", "first"), median_mm=("median_mm", "max"),
                p95_mm=("p95_mm", "max"), visible_fraction=("visible_fraction", "mean"),
                takes_seen=("median_mm", "count"), takes=("take", "nunique"))
           .reset_index()
           .merge(worst_take.rename(columns={"take": "worst_take"}), on=["actor", "marker"]))
    # The n_worst largest of each statistic per actor (ties in file order): the table's
    # ranks and the figure's numbers are these.
    for key in ("median", "p95"):
        rank = per.groupby("actor", sort=False)[f"{key}_mm"].rank(ascending=False,
                                                                   method="first")
        per[f"{key}_rank"] = rank.where(rank <= n_worst).astype("Int64")
    png = tmp / "markers.png"
    marker_residual_figure(per, png)
    worst = per[per["median_rank"].notna() | per["p95_rank"].notna()].sort_values(
        ["actor", "p95_rank", "median_rank"], kind="stable")
    worst = worst.assign(**{c: worst[c].astype(object).where(worst[c].notna(), "")
                            for c in ("median_rank", "p95_rank")})
    worst = worst.assign(takes_seen=[f"{s} of {t}" for s, t in
                                     zip(worst["takes_seen"], worst["takes"], strict=True)])
    n_actors = per["actor"].nunique()
    figure = (
        "<figure>" + _img(png, "marker residuals on the face") + "<figcaption>Each actor's "
        "markers on the avatar's front view, coloured by their median residual (left) and "
        "95th percentile (right) in the worst of the actor's takes, one colour scale per "
        f"panel; the {n_worst} largest numbered by rank (the table names them), hollow "
        "markers never seen.</figcaption></figure>"
    )
    if n_actors > fold_over:
        figure = f"<details><summary>The maps of the {n_actors} actors</summary>{figure}</details>"
    return (
        "<h3>Marker residuals</h3><p>Where the marker residual comes from: per marker, the "
        "distance between the retargeted capture and the avatar solved in the corpus' mode "
        "(results/quality/marker_residuals.csv, per take: median and 95th percentile over "
        "the frames the marker is seen in). A marker whose <b>median</b> stands out is off "
        "in every frame: look at the marker map (a marker on the wrong vertex). One whose "
        "<b>95th percentile</b> stands out is followed at rest but not in part of a take: "
        "motion the rig's shapes cannot make there (or a mislabelled marker). A whole face "
        "high points at the head frame or the units.</p>"
        + figure
        + f"<p class=note>The {n_worst} largest of each per actor, with their ranks (the "
        "figure's numbers): each the largest over the actor's takes (worst_take: the one of "
        "the 95th percentile); visible: mean fraction of the solved frames; takes_seen: the "
        "takes it is seen in.</p>"
        + _table(worst[["actor", "marker", "median_mm", "median_rank", "p95_mm", "p95_rank",
                        "worst_take", "visible_fraction", "takes_seen"]], floatfmt="{:.3g}")
    )


#: Columns of the strengths table (results/strengths/<actor>.json), in order.
STRENGTH_FIELDS = ("mode", "tikhonov", "l1", "temporal_s", "chosen_by", "rule", "cv_error_mm",
                   "cv_error_min_mm", "cv_error_temporal_mm", "n_folds", "n_frames")


def _strengths(results: Path) -> str:
    """Each actor's solve strengths and their cross-validated errors."""
    files = sorted(p for p in (results / "strengths").glob("*.json") if not p.name.startswith("."))
    if not files:
        return ""
    rows = []
    for f in files:
        doc = json.loads(f.read_text())
        # Files written before the rule was named were chosen by the lowest error.
        rows.append({"actor": f.stem, **{k: doc.get(k) for k in STRENGTH_FIELDS},
                     "rule": doc.get("rule", "min")})
    df = pd.DataFrame(rows).astype({k: float for k in ("tikhonov", "l1", "temporal_s",
                                                        "cv_error_mm", "cv_error_min_mm",
                                                        "cv_error_temporal_mm")})
    return (
        "<p>Solve strengths per actor, chosen from the markers alone "
        "(results/strengths/): leave-markers-out cross-validation of tikhonov and l1 and "
        "held-out-frame cross-validation of temporal_s (s). <b>min</b>: the lowest held-out "
        "marker error; <b>one_se</b>: the sparsest candidate whose held-out marker error "
        "(cv_error_mm) exceeds the lowest (cv_error_min_mm) by at most the standard error of "
        "its per-fold differences to it (each candidate's excess and standard error: "
        "candidates in the file).</p>" + _table(df, floatfmt="{:.4g}")
    )


def _gates(results: Path) -> str:
    """The quality gates per take (``results/gates/*.csv``), failing takes in red."""
    files = sorted(p for p in (results / "gates").glob("*.csv") if not p.name.startswith("."))
    if not files:
        return "<p>No quality gate table.</p>"
    df = pd.concat([pd.read_csv(f, dtype={"quality_flag": str}) for f in files],
                   ignore_index=True)
    df["quality_flag"] = df["quality_flag"].fillna("")
    failed = df["quality_flag"] != ""
    cols = [c for c in ("actor", "take", "mode", "median_residual_mm", "p95_residual_mm",
                        "invalid_fraction", "neutral_coef_sum", "actor_median_residual_mm",
                        "quality_flag") if c in df.columns]
    shown = df[cols].copy()
    shown["quality_flag"] = shown["quality_flag"].where(failed, "pass")
    out = ["<h3>Quality gates</h3>"]
    if failed.any():
        names = ", ".join(f"{a}/{t}" for a, t in df.loc[failed, ["actor", "take"]].to_numpy())
        out.append(
            f'<p class="fail">{int(failed.sum())} of {len(df)} takes failed the quality gates '
            f"and are flagged in the corpus (column quality_flag): {html.escape(names)}. "
            "Their coefficients are not to be trusted; the likely causes are in "
            "results/gates/.</p>"
        )
    else:
        out.append(f"<p>All {len(df)} takes pass the quality gates.</p>")
    out.append(
        "<p class=note>Per take: median and 95th-percentile marker residual (mm), fraction "
        "of frames unsolved, mean coefficient sum on the actor's neutral frames, and the "
        "median residual of the actor's other takes.</p>"
    )
    out.append(_table(shown, row_classes=["fail" if f else "" for f in failed]))
    return "\n".join(out)


def _segmentation(results: Path, tmp: Path) -> str:
    from lsfcorpus.io.tables import read_table
    from lsfcorpus.report.figures import segmentation_figure

    files = sorted(p for p in (results / "segment").glob("*/*.parquet")
                   if not p.name.startswith("."))
    if not files:
        return "<p>No IE take was segmented.</p>"
    rows, out = [], []
    for f in files:
        score = read_table(f)[1].get("score") or {}
        rows.append(
            {
                "actor": f.parent.name,
                "take": f.stem,
                **{k: v for k, v in score.items() if isinstance(v, int | float)},
            }
        )
    out.append(
        "<p>Each IE take segmented by its own 3-state GMM-HMM, scored against the "
        "manual annotation (neutral vs peak frame accuracy; boundary error).</p>"
    )
    out.append(_split_table(pd.DataFrame(rows), ["actor", "take"]))
    df, _ = read_table(files[0])
    png = tmp / "segmentation.png"
    segmentation_figure(
        df["time_s"].to_numpy(),
        df["phase"].to_numpy(object),
        df["label_manual"].to_numpy(object),
        png,
        title=f"{files[0].parent.name} {files[0].stem}",
    )
    out.append(
        "<figure>" + _img(png, "IE segmentation") + "<figcaption>Grey neutral, the take's "
        "emotion colour pale for the transition and full for the peak (the label colours of "
        "every figure); manual labels as text and the thin bar (cf. the paper's fig. 4)."
        "</figcaption></figure>"
    )
    return "\n".join(out)


def _legend(labels: list[str]) -> str:
    """The label palette as an HTML legend."""
    from lsfcorpus.report.palette import label_colours

    return '<p class="legend">' + "".join(
        f'<span data-label="{html.escape(lab)}"><i style="background:{c}"></i>'
        f"{html.escape(lab)}</span>" for lab, c in label_colours(labels).items()) + "</p>"


def _timelines(results: Path, tmp: Path, labels: list[str]) -> str:
    """Small multiples: every SE take's automatic labels over its manual ones, one strip
    each, on one time scale."""
    from lsfcorpus.corpus.dataset import read_frames
    from lsfcorpus.report.figures import timeline_strip

    frames = read_frames(
        results / "corpus" / "frames",
        columns=["actor", "take", "take_type", "time_s", "label_auto", "label_manual"],
    )
    se = frames[frames["take_type"] == "SE"]
    if se.empty:
        return "<p>No SE take in the corpus.</p>"
    groups = list(se.groupby(["actor", "take"], sort=True, observed=True))
    t_max = max(float(t.time_s.max() - t.time_s.min()) for _, t in groups) or 1.0
    out = [
        "<p>Every SE take: composite-HMM labels of the pooled models (<b>auto</b>, the "
        "corpus' label_auto) over the manual annotation, on one time scale (cf. the paper's "
        "fig. 3).</p>",
        _legend(labels),
        '<div class="strips">',
    ]
    for k, ((actor, take), t) in enumerate(groups):
        png = tmp / f"timeline-{k}.png"
        timeline_strip(t.time_s.to_numpy(), t.label_auto.to_numpy(object),
                       t.label_manual.to_numpy(object), labels, png,
                       title=f"{actor} {take}", t_max=t_max)
        out.append(f'<figure class="timeline" data-take="{html.escape(f"{actor}/{take}")}">'
                   f"{_img(png, f'timeline {actor} {take}')}</figure>")
    return "\n".join([*out, "</div>"])


PROTOCOL_NAMES = {"pooled": "pooled", "leave_one_actor_out": "leave-one-actor-out"}


def _evaluation(results: Path, metrics: dict) -> str:
    res = metrics.get("results", {})
    if not res:
        return "<p>No evaluation.</p>"
    rows, f1 = [], {}
    for protocol, by_annotator in res.items():
        for annotator, r in by_annotator.items():
            key = f"{PROTOCOL_NAMES.get(protocol, protocol)} / {annotator}"
            rows.append(
                {
                    "protocol / annotator": key,
                    "frame accuracy": r["frame"]["accuracy"],
                    "macro-F1": r["frame"]["macro_f1"],
                    "segmental F1 (IoU 0.5)": r["segmental"]["f1"],
                    "predicted / true segments": f"{r['segmental']['n_pred']} / "
                    f"{r['segmental']['n_true']}",
                    "largest emotion→neutral": max(
                        (v for v in r.get("to_neutral", {}).values() if v is not None),
                        default=None),
                    "ECE": r.get("calibration", {}).get("ece"),
                    "review tier: frames flagged": r.get("calibration", {}).get(
                        "review_fraction"),
                    "review tier: share of wrong frames": r.get("calibration", {}).get(
                        "review_error_share"),
                    "median boundary error (ms)": r["boundary"]["median_ms"],
                    "SE takes": r["n_takes"],
                    "frames": r["frame"]["n_frames"],
                }
            )
            f1[key] = {lab: v["f1"] for lab, v in r["frame"]["per_class"].items()}
    out = [
        "<p>Scored on the SE takes against their manual annotation. <b>pooled</b>: models "
        "trained on every actor's IE takes; <b>leave-one-actor-out</b>: each actor's SE takes "
        "labelled by models trained on other actors' IE takes only (tests the paper's claim "
        "that the coefficients do not depend on the actor's morphology; "
        + _held_out_sets(results) + "). <b>hmm</b> is the paper's "
        "composite GMM-HMM (eqs. 7–9); <b>discriminative</b> the second annotator "
        "(LDA on the coefficients smoothed by the same transition structure); both decode with "
        "the label durations learned from the IE takes unless composite.decoding is paper. "
        "<b>ECE</b>: expected calibration error of the frames' confidence (10 bins); the "
        "<b>review tier</b>: the frames whose review confidence (the calibrated posterior and "
        "the distance to the nearest predicted boundary, fitted on held-out IE takes) falls "
        "below the threshold chosen there to flag at most annotate.review_fraction of the "
        "frames (without a calibration: the frames below annotate.review_confidence).</p>",
        _table(pd.DataFrame(rows)),
        _per_actor(res),
        "<h3>Per-class F1</h3>",
        _table(pd.DataFrame(f1).reset_index(names="label")),
        *_model_choice(results),
    ]
    for protocol, by_annotator in res.items():
        out.append(
            f'<h3>{html.escape(PROTOCOL_NAMES.get(protocol, protocol))}</h3><div class="grid">'
        )
        for annotator in by_annotator:
            folder = results / "evaluation" / protocol / annotator
            for name, what in (
                ("confusion.png", "confusion matrix (row-normalised, counts)"),
                ("per_class_f1.png", "per-class F1"),
                ("reliability.png", "reliability diagram of label_confidence"),
            ):
                if (folder / name).is_file():
                    out.append(
                        f"<figure>{_img(folder / name, f'{protocol} {annotator} {what}')}"
                        f"<figcaption>{html.escape(annotator)}: {what}</figcaption>"
                        "</figure>"
                    )
        out.append("</div>")
    return "\n".join(out)


def _held_out_sets(results: Path) -> str:
    """How the actors were held out: one model set per actor, or k folds over actors
    (config evaluation.actor_folds), with the actors each set labels (its annotate folder)."""
    sets = {p.name: sorted(a.name for a in p.iterdir() if a.is_dir())
            for p in sorted((results / "annotate").glob("*")) if p.is_dir() and p.name != "pooled"}
    if not sets:
        return "no held-out model set"
    if all(k.startswith("loao-") for k in sets):
        return f"one model set per actor, {len(sets)} in all"
    parts = ", ".join(f"{html.escape(k)}: {html.escape(', '.join(v))}" for k, v in sets.items())
    n = sum(map(len, sets.values()))
    return (f"{len(sets)}-fold over {n} actors (evaluation.actor_folds), each actor held out "
            f"exactly once, so {len(sets) + 1} model sets are trained, not {n + 1}: {parts}")


def _per_actor(res: dict) -> str:
    """Leave-one-actor-out per held-out actor, both annotators (pooled beside, for scale)."""
    loao = res.get("leave_one_actor_out") or {}
    if not loao:
        return ""
    actors = sorted({a for r in loao.values() for a in r.get("per_actor", {})})
    rows = []
    for actor in actors:
        row: dict[str, Any] = {"held-out actor": actor}
        for protocol, short in (("leave_one_actor_out", "LOAO"), ("pooled", "pooled")):
            for annotator, r in (res.get(protocol) or {}).items():
                a = r.get("per_actor", {}).get(actor, {})
                if protocol == "leave_one_actor_out":
                    row[f"{short} {annotator}: accuracy"] = a.get("accuracy", np.nan)
                row[f"{short} {annotator}: macro-F1"] = a.get("macro_f1", np.nan)
                row.setdefault("frames", a.get("n_frames", ""))
        rows.append(row)
    df = pd.DataFrame(rows)
    df = df[["held-out actor", "frames", *[c for c in df.columns if c.startswith("LOAO")],
             *[c for c in df.columns if c.startswith("pooled")]]]
    return (
        "<h3>Leave-one-actor-out, per actor</h3><p class=note>Each actor's SE takes labelled "
        "by models trained on the other actors' IE takes (hmm and discriminative), frame "
        "accuracy and macro-F1; the pooled models' macro-F1 beside them (they saw the actor).</p>"
        + f'<div id="loao-per-actor">{_table(df)}</div>'
    )


def _model_choice(results: Path) -> list[str]:
    """The class models' size chosen by cross-validation, per model set (when chosen so)."""
    tables = []
    for path in sorted((results / "models").glob("*/model_choice.csv")):
        df = pd.read_csv(path)
        df.insert(0, "model set", path.parent.name)
        cols = ["model set", "n_states", "n_mix", "covariance", "accuracy",
                "loglik_per_frame", "chosen"]
        tables.append(df[cols + [c for c in ("n_iter",) if c in df.columns]])
    if not tables:
        return []
    return ["<h3>Model choice</h3><p>Class model size (states, mixture components, covariance) "
            "chosen by cross-validation over each model set's IE takes "
            "(train.model_choice): frame accuracy of the composite on the held-out IE frames "
            "and the class models' held-out log-likelihood per frame. n_iter: the EM iterations "
            "run (fewer where the fits converged, or where a candidate was stopped early, "
            "clearly behind the best accuracy at that point; its scores are then those of "
            "the stopped fits, and results/models/&lt;set&gt;/model_choice.csv's 'pruned' "
            "column says so).</p>",
            _table(pd.concat(tables, ignore_index=True))]


def write_report(results: str | Path, metrics_path: str | Path, out: str | Path) -> None:
    """Render the report from a results folder and the metrics JSON, atomically."""
    results = Path(results)
    metrics = json.loads(Path(metrics_path).read_text()) if Path(metrics_path).is_file() else {}
    labels = metrics.get("labels") or [
        "joy",
        "surprise",
        "anger",
        "fear",
        "sadness",
        "disgust",
        "neutral",
    ]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        summary, facts = _summary(results)
        summary += _models_from(results, bool(metrics))
        parts = {"provenance": _provenance(provenance(results)), "summary": summary,
                 "synthesis": _synthesis(results, tmp)}
        if facts["annotation_skipped"]:
            skipped = f"<p>Not annotated: {_skipped(facts['annotation_skipped'])}</p>"
            parts |= dict.fromkeys(("segmentation", "timelines", "evaluation"), skipped)
        else:
            parts |= {
                "segmentation": _segmentation(results, tmp),
                "timelines": _timelines(results, tmp, labels),
                "evaluation": _evaluation(results, metrics),
            }
    nav = "".join(f'<a href="#{k}">{t}</a>' for k, t in SECTIONS)
    body = "".join(f'<section id="{k}"><h2>{t}</h2>\n{parts[k]}\n</section>' for k, t in SECTIONS)
    page = (
        "<!doctype html><html lang=en><head><meta charset=utf-8>"
        f"<title>lsfcorpus evaluation — corpus {html.escape(facts['version'])}</title>"
        f"<style>{CSS}</style></head><body>"
        f"<h1>lsfcorpus evaluation report</h1><p class=note>Facial-animation corpus built "
        f"with the method of Reverdy, Gibet, Larboulette &amp; Marteau (AFIG 2016). "
        f"Corpus version {html.escape(facts['version'])}.</p><nav>{nav}</nav>{body}"
        "</body></html>\n"
    )
    atomic_write_text(out, page)
