"""The demo's record of what it wrote: :class:`DemoTake`, :class:`DemoManifest`, stale takes."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lsfcorpus.demo.morphology import Morphology
from lsfcorpus.io.atomic import atomic_write_text

__all__ = ["MANIFEST_NAME", "DemoManifest", "DemoTake", "remove_stale_takes"]

#: The manifest's file name in the demo folder.
MANIFEST_NAME = "demo_manifest.json"


@dataclass(frozen=True)
class DemoTake:
    """One generated take and its files.

    Attributes
    ----------
    actor : str
        Actor folder name (``actor01`` …).
    take : str
        Take name, the file stem (``IE_joy``, ``SE_joy`` …).
    take_type : str
        ``"IE"`` or ``"SE"``.
    emotion : str
    c3d, eaf, truth : Path
        The marker file, its manual annotation and its ground truth.
    n_frames : int
    duration_s : float
        ``n_frames / rate``.
    labels : tuple of str
        The sequence of true labels, one per run (e.g. ``neutral joy neutral …``).
    """

    actor: str
    take: str
    take_type: str
    emotion: str
    c3d: Path
    eaf: Path
    truth: Path
    n_frames: int
    duration_s: float
    labels: tuple[str, ...]


@dataclass(frozen=True)
class DemoManifest:
    """What :func:`generate_demo` wrote.

    Attributes
    ----------
    out_dir : Path
        The demo folder.
    rig_dir : Path
        ``out_dir / "rig"``: ``neutral.obj`` + one OBJ per shape, in ``rig_units``.
    rig_units : str
        ``"cm"``.
    marker_map : Path
        ``out_dir / "marker_map.csv"``.
    captures_dir : Path
        ``out_dir / "captures"``, one sub-folder per actor.
    manifest : Path
        ``out_dir / "demo_manifest.json"`` (this record, paths relative to ``out_dir``).
    actors : tuple of str
    emotions : tuple of str
    shape_names : tuple of str
        The rig's shapes, the order of the ``bs_<shape>`` truth columns.
    rate : float
        Frame rate, Hz.
    seed : int
    takes : tuple of DemoTake
        Sorted by actor, then emotion (in ``emotions`` order), IE before SE.
    morphology : dict of str to Morphology
        Each actor's identity-field parameters.
    options : dict
        The other generation options (noise, gaps, motion …).
    """

    out_dir: Path
    rig_dir: Path
    rig_units: str
    marker_map: Path
    captures_dir: Path
    manifest: Path
    actors: tuple[str, ...]
    emotions: tuple[str, ...]
    shape_names: tuple[str, ...]
    rate: float
    seed: int
    takes: tuple[DemoTake, ...]
    morphology: dict[str, Morphology] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)

    def take(self, actor: str, take: str) -> DemoTake:
        """The take named ``take`` (e.g. ``"IE_joy"``) of ``actor``."""
        for t in self.takes:
            if t.actor == actor and t.take == take:
                return t
        raise KeyError(f"no take {take!r} for actor {actor!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record with paths relative to ``out_dir``."""
        rel = lambda p: Path(p).relative_to(self.out_dir).as_posix()  # noqa: E731
        return {
            "rig_dir": rel(self.rig_dir), "rig_units": self.rig_units,
            "marker_map": rel(self.marker_map), "captures_dir": rel(self.captures_dir),
            "actors": list(self.actors), "emotions": list(self.emotions),
            "shape_names": list(self.shape_names), "rate": self.rate, "seed": self.seed,
            "options": self.options,
            "morphology": {a: {**vars(m), "stretch": list(m.stretch)}
                           for a, m in self.morphology.items()},
            "takes": [{"actor": t.actor, "take": t.take, "take_type": t.take_type,
                       "emotion": t.emotion, "c3d": rel(t.c3d), "eaf": rel(t.eaf),
                       "truth": rel(t.truth), "n_frames": t.n_frames,
                       "duration_s": t.duration_s, "labels": list(t.labels)}
                      for t in self.takes],
        }

    def write(self) -> None:
        """Write :meth:`to_dict` as sorted, indented JSON to :attr:`manifest`."""
        atomic_write_text(self.manifest,
                          json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")


def remove_stale_takes(out: Path, takes: Sequence[DemoTake]) -> None:
    """Delete the take files an earlier demo in ``out`` listed and this one did not write.

    Only files named in the previous ``demo_manifest.json`` are touched, so a smaller demo
    written over a bigger one leaves no extra takes behind for the workflow to find.
    """
    path = out / MANIFEST_NAME
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        listed = [t[key] for t in old["takes"] for key in ("c3d", "eaf", "truth")]
    except (OSError, ValueError, KeyError, TypeError):
        return
    keep = {Path(p).resolve() for t in takes for p in (t.c3d, t.eaf, t.truth)}
    root = out.resolve()
    for rel in listed:
        target = (out / str(rel)).resolve()
        if target not in keep and target.is_relative_to(root) and target.is_file():
            target.unlink()
