"""Corpus versions: a manifest of every input and output with sizes and sha256, and its checks.

The corpus version is the sha256 of the sorted ``(relative path, sha256)`` list of the corpus
content files (the frame dataset and the segments table), so two clean rebuilds from the same
inputs give the same version, and any change of content gives another. The corpus stage
computes it over its files as written without their provenance keys and stores it in each
file (:mod:`lsfcorpus.corpus.dataset`); the manifest takes that version, and ``verify``
checks that every file carries it (the files' own hashes are checked as before).

Paths are recorded so that the manifest can be checked from any folder: the corpus's own
files relative to the corpus folder, the inputs and other outputs relative to the study
(``study_root``, itself relative to the corpus folder; a file outside the study by its
absolute path). A corpus copied without its study still verifies its own files.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lsfcorpus import __version__
from lsfcorpus.corpus.numerics import numeric_platform
from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_write_text

if TYPE_CHECKING:
    import pandas as pd

MANIFEST = "MANIFEST.json"
_CHUNK = 1 << 20


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def file_entry(path: Path, root: Path) -> dict[str, Any]:
    """``{path, size, sha256}`` of one file, its path relative to ``root`` when inside it
    (as given or with links resolved), else absolute: valid from any working folder."""
    rel = None
    for p, r in ((Path(os.path.abspath(path)), Path(os.path.abspath(root))),
                 (path.resolve(), root.resolve())):
        try:
            rel = p.relative_to(r).as_posix()
            break
        except ValueError:
            continue
    rel = rel if rel is not None else Path(os.path.abspath(path)).as_posix()
    return {"path": rel, "size": path.stat().st_size, "sha256": sha256_file(path)}


def corpus_files(corpus: Path) -> list[Path]:
    """The content files of a corpus folder (everything but the manifest and hidden files)."""
    return sorted(
        p
        for p in corpus.rglob("*")
        if p.is_file()
        and p.name != MANIFEST
        and not any(part.startswith(".") for part in p.relative_to(corpus).parts)
    )


def content_version(entries: Iterable[dict[str, Any]]) -> str:
    """The corpus version: sha256 over sorted (path, sha256) pairs, first 16 hex digits."""
    h = hashlib.sha256()
    for e in sorted(entries, key=lambda e: e["path"]):
        h.update(f"{e['path']}\0{e['sha256']}\n".encode())
    return h.hexdigest()[:16]


def _files_version(corpus: Path, entries: list[dict[str, Any]]) -> str:
    """The version the corpus files carry (:mod:`lsfcorpus.corpus.dataset`), else (files
    written before they carried one) :func:`content_version` of the entries."""
    from lsfcorpus.corpus.dataset import embedded_version

    paths = [corpus / e["path"] for e in entries if (corpus / e["path"]).is_file()]
    try:
        version = embedded_version(paths)
    except ValueError as exc:
        raise InputError(corpus, "corpus_version", str(exc), "rebuild the corpus") from None
    return version or content_version(entries)


def git_commit(where: Path | None = None) -> str | None:
    """The git commit of the lsfcorpus source (``+dirty`` if modified), when it is a checkout."""
    where = where or Path(__file__).resolve().parents[1]  # the lsfcorpus package
    try:
        commit = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--", "."],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty.strip() else "")


def build_manifest(
    corpus: str | Path,
    inputs: Iterable[str | Path],
    config: dict,
    extra_outputs: Iterable[str | Path] = (),
    root: str | Path = ".",
    quality: dict | None = None,
    build: dict | None = None,
) -> dict:
    """A corpus folder's manifest: inputs, outputs, resolved config, package version, commit,
    numeric platform (:func:`lsfcorpus.corpus.numerics.numeric_platform`), the gates' verdict
    per take (``quality``, :func:`quality_summary`), what the build cost (``build``,
    :func:`lsfcorpus.io.usage.build_cost`; not in the corpus version).

    ``root`` is the study folder: inputs and other outputs are recorded relative to it, and
    it relative to the corpus folder (``study_root``)."""
    corpus, root = Path(corpus), Path(root)
    outputs = [file_entry(p, corpus) for p in corpus_files(corpus)]
    others = [file_entry(Path(p), root) for p in sorted({str(p) for p in extra_outputs})]
    ins = [file_entry(Path(p), root) for p in sorted({str(p) for p in inputs})]
    out = {
        "corpus_version": _files_version(corpus, outputs),
        "study_root": Path(os.path.relpath(os.path.abspath(root), os.path.abspath(corpus)))
        .as_posix(),
        "lsfcorpus_version": __version__,
        "git_commit": git_commit(),
        "platform": numeric_platform(),
        "config": config,
        "inputs": ins,
        "outputs": outputs,
        "other_outputs": others,
    }
    out.update({k: v for k, v in (("quality", quality), ("build", build)) if v is not None})
    return out


def read_gates(paths: Iterable[str | Path]) -> pd.DataFrame:
    """The gate tables written by ``lsfcorpus gate``, concatenated; ``quality_flag`` is ''
    for a take that passed."""
    import pandas as pd

    frames = []
    for p in paths:
        try:
            df = pd.read_csv(p, dtype={"quality_flag": str, "cause": str})
        except (FileNotFoundError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise InputError(p, None, f"not a readable gate table ({exc})",
                             "rerun 'gate' for this actor") from None
        missing = {"actor", "take", "quality_flag"} - set(df.columns)
        if missing:
            raise InputError(p, "columns", f"missing {sorted(missing)}",
                             "rerun 'gate' for this actor")
        frames.append(df)
    if not frames:
        return pd.DataFrame(columns=["actor", "take", "quality_flag"])
    table = pd.concat(frames, ignore_index=True)
    table["actor"] = table["actor"].astype(str)
    table["take"] = table["take"].astype(str)
    table["quality_flag"] = table["quality_flag"].fillna("")
    table["cause"] = table.get("cause", pd.Series("", index=table.index)).fillna("")
    return table


def quality_summary(gates: pd.DataFrame) -> dict:
    """The manifest's ``quality`` entry: per take its gate numbers and flag, and the
    flagged takes."""
    import pandas as pd

    numbers = ("median_residual_mm", "p95_residual_mm", "invalid_fraction", "neutral_coef_sum")
    takes = {}
    for row in gates.sort_values(["actor", "take"]).to_dict("records"):
        entry = {k: (None if pd.isna(row[k]) else float(row[k])) for k in numbers if k in row}
        entry["quality_flag"] = row["quality_flag"] or None
        takes[f"{row['actor']}/{row['take']}"] = entry
    return {
        "flagged": sorted(k for k, v in takes.items() if v["quality_flag"]),
        "takes": takes,
    }


def write_manifest(corpus: str | Path, manifest: dict) -> Path:
    """Write ``MANIFEST.json`` into the corpus folder atomically."""
    path = Path(corpus) / MANIFEST
    atomic_write_text(path, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return path


def read_manifest(corpus: str | Path) -> dict:
    """Read a corpus folder's manifest."""
    if not Path(corpus).is_dir():
        raise InputError(corpus, None,
                         "not a folder" if Path(corpus).exists() else "no such folder",
                         "give the corpus folder (results/corpus of a study)")
    path = Path(corpus) / MANIFEST
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(
            path, None, "no manifest", "build the corpus with the workflow first"
        ) from None
    except json.JSONDecodeError as exc:
        raise InputError(path, None, f"not valid JSON ({exc})", "rebuild the corpus") from None


@dataclass
class Verification:
    """What :func:`verify_report` checked and found.

    ``study`` is the folder the inputs were looked for in; ``study_present`` is False when
    none of them is there (a corpus received without its study): they are then not checked,
    which is not a drift. ``checked`` counts the files compared per manifest section."""

    version: str | None
    study: Path | None
    study_present: bool
    checked: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)


def _located(entry: dict[str, Any], base: Path) -> Path:
    p = Path(entry["path"])
    return p if p.is_absolute() else base / p


def _check(entries: list[dict[str, Any]], base: Path, section: str) -> list[str]:
    problems = []
    for e in entries:
        p = _located(e, base)
        if not p.is_file():
            problems.append(f"{section}: missing {e['path']}")
        elif p.stat().st_size != e["size"] or sha256_file(p) != e["sha256"]:
            problems.append(f"{section}: modified {e['path']}")
    return problems


def study_folder(corpus: str | Path, manifest: dict) -> Path:
    """Where the manifest says its study is: ``study_root`` from the corpus folder (a
    manifest written before it was recorded: ``../..``, the workflow's results/corpus)."""
    rel = manifest.get("study_root") or "../.."
    return Path(os.path.normpath(Path(corpus).absolute() / rel))


def verify_report(
    corpus: str | Path, root: str | Path | None = None, outputs_only: bool = False
) -> Verification:
    """Recompute the hashes of a corpus manifest: the corpus's own files always, the study's
    inputs and other outputs (in ``root``, default the recorded study) when they are there."""
    corpus = Path(corpus)
    man = read_manifest(corpus)
    outputs = man.get("outputs", [])
    study_sections = {k: man.get(k, []) for k in ("inputs", "other_outputs")}
    problems = _check(outputs, corpus, "outputs")
    listed = {e["path"] for e in outputs}
    for p in corpus_files(corpus):
        rel = p.relative_to(corpus).as_posix()
        if rel not in listed:
            problems.append(f"outputs: not in manifest {rel}")
    try:
        version = _files_version(corpus, outputs)
    except InputError as exc:
        problems.append(f"outputs: {exc.problem}")
    else:
        if version != man.get("corpus_version"):
            problems.append("corpus_version does not match the listed outputs")
    study = None if outputs_only else (Path(root) if root is not None
                                       else study_folder(corpus, man))
    entries = [e for v in study_sections.values() for e in v]
    anchor = [e for e in entries if not Path(e["path"]).is_absolute()] or entries
    present = study is not None and (
        not anchor or any(_located(e, study).is_file() for e in anchor))
    result = Verification(man.get("corpus_version"), study, present,
                          checked={"outputs": len(outputs)})
    for section, v in study_sections.items():
        if present:
            problems += _check(v, study, section)
            result.checked[section] = len(v)
        else:
            result.skipped[section] = len(v)
    result.problems = problems
    return result


def verify(
    corpus: str | Path, root: str | Path | None = None, outputs_only: bool = False
) -> list[str]:
    """One line per drift of :func:`verify_report` (empty when clean)."""
    return verify_report(corpus, root, outputs_only).problems


def _content(corpus: Path) -> dict[str, str]:
    """``relative path -> sha256`` of a corpus folder's content files, as they are now."""
    return {p.relative_to(corpus).as_posix(): sha256_file(p) for p in corpus_files(corpus)}


def corpus_folder(path: str | Path) -> Path:
    """``path`` if it is a corpus folder (a ``frames`` Parquet dataset inside), else an
    :class:`InputError` that says what it is."""
    path = Path(path)
    fix = "give a corpus folder (results/corpus of a study)"
    if not path.is_dir():
        raise InputError(path, None, "not a folder" if path.exists() else "no such folder", fix)
    if not any((path / "frames").rglob("*.parquet")):
        raise InputError(path, "frames", "not a corpus folder (no frames/ Parquet dataset)", fix)
    return path


def _read_frames(corpus: Path) -> pd.DataFrame:
    from lsfcorpus.corpus.dataset import read_frames

    try:
        return read_frames(corpus / "frames")
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise InputError(corpus / "frames", None, f"not a readable frame dataset ({exc})",
                         "rebuild the corpus") from None


def diff(a: str | Path, b: str | Path) -> dict[str, Any]:
    """What changed from corpus ``a`` to ``b``: versions, content files, takes added or
    removed, frames whose labels or coefficients changed and the largest coefficient change
    (overall and per take: ~1e-4 between builds on two CPU kinds, README "Reproducibility");
    ``equal`` when the content is the same (files that differ only in their provenance keys
    are listed in ``provenance_only``)."""
    import numpy as np
    import pandas as pd

    a, b = corpus_folder(a), corpus_folder(b)
    ca, cb = _content(a), _content(b)
    fa, fb = _read_frames(a), _read_frames(b)
    ta = set(map(tuple, fa[["actor", "take"]].drop_duplicates().to_numpy()))
    tb = set(map(tuple, fb[["actor", "take"]].drop_duplicates().to_numpy()))
    coefs = sorted(c for c in set(fa.columns) & set(fb.columns) if c.startswith("bs_"))
    cols = ["actor", "take", "frame", "label_auto", "label_manual", *coefs]
    both = fa[cols].merge(fb[cols], on=["actor", "take", "frame"], suffixes=("_a", "_b"))
    changed = {}
    for name, group in (("label_auto", ["label_auto"]), ("label_manual", ["label_manual"]),
                        ("coefficients", coefs)):
        mask = np.zeros(len(both), bool)
        for col in group:
            x, y = both[f"{col}_a"], both[f"{col}_b"]
            mask |= ~((x == y) | (x.isna() & y.isna())).to_numpy(bool)
        per_take = both[mask].groupby(["actor", "take"]).size()
        changed[name] = {f"{k[0]}/{k[1]}": int(v) for k, v in per_take.items()}
    # How far the coefficients moved (a rebuild on another CPU kind: ~1e-4, the solver's
    # tolerance; a change of method: tenths), per take; a value against NaN is not a size.
    if coefs and len(both):
        delta = np.abs(both[[f"{c}_a" for c in coefs]].to_numpy(float)
                       - both[[f"{c}_b" for c in coefs]].to_numpy(float))
        size = pd.Series(np.where(np.isnan(delta), 0.0, delta).max(axis=1), index=both.index)
        top = size.groupby([both["actor"], both["take"]]).max()
        coef_max = {f"{k[0]}/{k[1]}": float(v) for k, v in top.items() if v > 0}
    else:
        coef_max = {}
    differ = sorted(k for k in ca.keys() & cb.keys() if ca[k] != cb[k])
    # two builds of the same content from different commits differ in their provenance keys
    # (git commit) only: such files are not changes
    files_changed = [k for k in differ if not _same_table(a / k, b / k)]
    files_added, files_removed = sorted(cb.keys() - ca.keys()), sorted(ca.keys() - cb.keys())
    va = _files_version(a, [{"path": k, "sha256": v} for k, v in ca.items()])
    vb = _files_version(b, [{"path": k, "sha256": v} for k, v in cb.items()])
    return {
        "equal": not (files_changed or files_added or files_removed or any(changed.values())),
        "provenance_only": sorted(set(differ) - set(files_changed)),
        "version_a": va,
        "version_b": vb,
        "manifest_version_a": _version_or_none(a),
        "manifest_version_b": _version_or_none(b),
        "files_changed": files_changed,
        "files_added": files_added,
        "files_removed": files_removed,
        "shapes_added": sorted(c[3:] for c in set(fb.columns) - set(fa.columns)
                               if c.startswith("bs_")),
        "shapes_removed": sorted(c[3:] for c in set(fa.columns) - set(fb.columns)
                                 if c.startswith("bs_")),
        "takes_added": sorted(f"{x}/{y}" for x, y in tb - ta),
        "takes_removed": sorted(f"{x}/{y}" for x, y in ta - tb),
        "frames_compared": len(both),
        "frames_changed": {k: int(sum(v.values())) for k, v in changed.items()},
        "frames_changed_per_take": changed,
        "coefficients_max_change": max(coef_max.values(), default=0.0),
        "coefficients_max_change_per_take": coef_max,
    }


def _same_table(a: Path, b: Path) -> bool:
    """Whether two Parquet files hold the same table (schema and data; key-value metadata
    such as the git commit ignored); False for any other file whose bytes differ."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if a.suffix != ".parquet":
        return False
    try:
        return pq.read_table(a).equals(pq.read_table(b))
    except (pa.ArrowInvalid, OSError):
        return False


def _version_or_none(corpus: Path) -> str | None:
    try:
        return read_manifest(corpus).get("corpus_version")
    except InputError:
        return None


def format_diff(d: dict[str, Any]) -> str:
    """A short human-readable rendering of :func:`diff`, one line per difference."""
    if d["equal"]:
        same = f"corpus {d['version_a']}: identical ({d['frames_compared']:,} frames)"
        if d.get("provenance_only"):
            same += (f"; {len(d['provenance_only'])} files differ only in their provenance "
                     "keys (git commit)")
        return same
    lines = [f"corpus {d['version_a']} -> {d['version_b']}"]
    lines += [f"  ~ file {f}" for f in d["files_changed"]]
    lines += [f"  + file {f}" for f in d["files_added"]]
    lines += [f"  - file {f}" for f in d["files_removed"]]
    lines += [f"  + shape {s}" for s in d["shapes_added"]]
    lines += [f"  - shape {s}" for s in d["shapes_removed"]]
    lines += [f"  + take {t}" for t in d["takes_added"]]
    lines += [f"  - take {t}" for t in d["takes_removed"]]
    for col, per_take in d["frames_changed_per_take"].items():
        for take, n in per_take.items():
            size = d.get("coefficients_max_change_per_take", {}).get(take)
            by = f" (max |change| {size:.2g})" if col == "coefficients" and size else ""
            lines.append(f"  ~ take {take}: {n} frames changed {col}{by}")
    top = d.get("coefficients_max_change", 0.0)
    lines.append(
        f"{d['frames_compared']:,} frames compared; changed: "
        + ", ".join(f"{k} {v:,}" for k, v in d["frames_changed"].items())
        + (f"; largest coefficient change {top:.2g}" if top else "")
    )
    return "\n".join(lines)


def models_provenance(value: str | Path, root: str | Path = ".") -> dict[str, Any]:
    """Where the models of a ``models_from`` value came from, as the labelled study records
    it (``results/annotate/models_from.json``, read by the report and its manifest).

    The model set's files with their sha256, its ``model_set.json`` (what trained it), and the
    corpus of the study that trained it: ``<set>/../../corpus/MANIFEST.json``. Its corpus
    version counts as ``verified`` when that manifest lists every model file with the same
    sha256 (those models labelled that corpus); otherwise the version is given with the
    reason it could not be verified, or None when there is no manifest.

    Raises
    ------
    InputError
        When the value names no usable model set (:func:`lsfcorpus.io.modelset.read_model_source`).
    """
    from lsfcorpus.io.modelset import INFO, MODEL_FILES, read_model_source

    source = read_model_source(value, root)
    folder = source.folder.resolve()
    files = [{"file": name, "size": (folder / name).stat().st_size,
              "sha256": sha256_file(folder / name)}
             for name in (*MODEL_FILES, INFO) if (folder / name).is_file()]
    man_path = folder.parent.parent / "corpus" / MANIFEST
    trained_in: dict[str, Any] = {"manifest": str(man_path), "corpus_version": None,
                                  "verified": False}
    if not man_path.is_file():
        trained_in["note"] = "no corpus manifest beside the models (its corpus is not built)"
    else:
        man = read_manifest(man_path.parent)
        listed = {e["sha256"] for e in man.get("other_outputs", [])}
        unlisted = [f["file"] for f in files if f["sha256"] not in listed]
        trained_in.update(corpus_version=man.get("corpus_version"),
                          lsfcorpus_version=man.get("lsfcorpus_version"),
                          git_commit=man.get("git_commit"), verified=not unlisted)
        if unlisted:
            trained_in["note"] = (f"its manifest does not list {unlisted} with these hashes: "
                                  "the models were changed or retrained after that corpus")
    return {
        "models_from": str(value),
        "folder": str(folder),
        "emotions": list(source.emotions),
        "feature_definition": source.definition,
        "files": files,
        "model_set": source.info,
        "trained_in": trained_in,
    }
