"""Corpus versions: a manifest of every input and output with sizes and sha256, and its checks.

The corpus version is the sha256 of the sorted ``(relative path, sha256)`` list of the corpus
content files (the frame dataset and the segments table), so two clean rebuilds from the same
inputs give the same version, and any change of content gives another.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lsfcorpus import __version__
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
    """``{path, size, sha256}`` of one file, its path relative to ``root`` when inside it."""
    try:
        rel = path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        rel = path.as_posix()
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


def git_commit(where: Path | None = None) -> str | None:
    """The git commit of the lsfcorpus source (``+dirty`` if modified), when it is a checkout."""
    where = where or Path(__file__).resolve().parent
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
) -> dict:
    """A corpus folder's manifest: inputs, outputs, resolved config, package version, commit,
    and the quality gates' verdict per take (``quality``, from :func:`quality_summary`)."""
    corpus, root = Path(corpus), Path(root)
    outputs = [file_entry(p, corpus) for p in corpus_files(corpus)]
    others = [file_entry(Path(p), root) for p in sorted({str(p) for p in extra_outputs})]
    ins = [file_entry(Path(p), root) for p in sorted({str(p) for p in inputs})]
    out = {
        "corpus_version": content_version(outputs),
        "lsfcorpus_version": __version__,
        "git_commit": git_commit(),
        "config": config,
        "inputs": ins,
        "outputs": outputs,
        "other_outputs": others,
    }
    if quality is not None:
        out["quality"] = quality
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
    path = Path(corpus) / MANIFEST
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(
            path, None, "no manifest", "build the corpus with the workflow first"
        ) from None
    except json.JSONDecodeError as exc:
        raise InputError(path, None, f"not valid JSON ({exc})", "rebuild the corpus") from None


def verify(corpus: str | Path, root: str | Path = ".") -> list[str]:
    """Recompute every hash of a corpus manifest; return one line per drift (empty when clean)."""
    corpus, root = Path(corpus), Path(root)
    man = read_manifest(corpus)
    problems: list[str] = []
    for section, base in (("outputs", corpus), ("inputs", root), ("other_outputs", root)):
        for e in man.get(section, []):
            p = Path(e["path"])
            p = p if p.is_absolute() else base / p
            if not p.is_file():
                problems.append(f"{section}: missing {e['path']}")
            elif p.stat().st_size != e["size"] or sha256_file(p) != e["sha256"]:
                problems.append(f"{section}: modified {e['path']}")
    listed = {e["path"] for e in man.get("outputs", [])}
    for p in corpus_files(corpus):
        rel = p.relative_to(corpus).as_posix()
        if rel not in listed:
            problems.append(f"outputs: not in manifest {rel}")
    if content_version(man.get("outputs", [])) != man.get("corpus_version"):
        problems.append("corpus_version does not match the listed outputs")
    return problems


def diff(a: str | Path, b: str | Path) -> dict[str, Any]:
    """What changed from corpus ``a`` to ``b``: versions, takes added or removed, labels changed."""
    from lsfcorpus.corpus.dataset import read_frames

    a, b = Path(a), Path(b)
    cols = ["actor", "take", "frame", "label_auto", "label_manual"]
    fa, fb = read_frames(a / "frames", columns=cols), read_frames(b / "frames", columns=cols)
    ta = set(map(tuple, fa[["actor", "take"]].drop_duplicates().to_numpy()))
    tb = set(map(tuple, fb[["actor", "take"]].drop_duplicates().to_numpy()))
    both = fa.merge(fb, on=["actor", "take", "frame"], suffixes=("_a", "_b"))
    changed = {}
    for col in ("label_auto", "label_manual"):
        x, y = both[f"{col}_a"], both[f"{col}_b"]
        mask = ~((x == y) | (x.isna() & y.isna()))
        per_take = both[mask].groupby(["actor", "take"]).size()
        changed[col] = {f"{k[0]}/{k[1]}": int(v) for k, v in per_take.items()}
    va = _version_or_none(a)
    vb = _version_or_none(b)
    return {
        "version_a": va,
        "version_b": vb,
        "takes_added": sorted(f"{x}/{y}" for x, y in tb - ta),
        "takes_removed": sorted(f"{x}/{y}" for x, y in ta - tb),
        "frames_compared": len(both),
        "frames_changed": {k: int(sum(v.values())) for k, v in changed.items()},
        "frames_changed_per_take": changed,
    }


def _version_or_none(corpus: Path) -> str | None:
    try:
        return read_manifest(corpus).get("corpus_version")
    except InputError:
        return None


def format_diff(d: dict[str, Any]) -> str:
    """A short human-readable rendering of :func:`diff`."""
    lines = [f"corpus {d['version_a']} -> {d['version_b']}"]
    lines += [f"  + take {t}" for t in d["takes_added"]]
    lines += [f"  - take {t}" for t in d["takes_removed"]]
    for col, per_take in d["frames_changed_per_take"].items():
        for take, n in per_take.items():
            lines.append(f"  ~ {take}: {n} frames changed {col}")
    lines.append(
        f"{d['frames_compared']:,} frames compared; changed: "
        + ", ".join(f"{k} {v:,}" for k, v in d["frames_changed"].items())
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
