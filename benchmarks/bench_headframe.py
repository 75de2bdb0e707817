"""Head frame without head markers (issue 10 target): the demo with its head markers removed,
written as TRC, against the same study with its head markers.

Run: ``python benchmarks/bench_headframe.py [--out DIR] [--n-actors 1] [--scale 0.15]``.
Standalone and seeded: writes a small demo (``lsfcorpus.demo``), then, per actor, runs the
synthesis at the library level (head frame -> stabilise -> fill gaps -> neutral (quietest IE
frames) -> RBF retarget -> solve with the library's default :class:`SolveParams`, whatever
its mode) in three arms:

* ``head``: the demo's C3D takes with their 4 head markers (one head frame per actor);
* ``no-head``: the same takes without head markers, written as TRC and read back, one head
  frame per actor from its least-moving markers (this change);
* ``no-head-per-take``: the same, but each take its own least-moving markers and reference
  (the behaviour before: ``choose_rigid_markers`` per take, its inter-quartile strain).

It prints the median marker residual (mm, over all solved frames of the actor) of each arm
and the ratio no-head / head; the target is a ratio <= 1.5. Exit 1 when it is missed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lsfcorpus.io.markermap import MarkerMap, read_marker_map
from lsfcorpus.io.markers import Markers, read_c3d, read_trc, write_trc
from lsfcorpus.io.rig import load_rig
from lsfcorpus.synthesis.headframe import head_frame
from lsfcorpus.synthesis.neutral import NeutralTake, neutral_reference
from lsfcorpus.synthesis.retarget import fit_retarget
from lsfcorpus.synthesis.solve import SolveParams, solve_frames
from lsfcorpus.synthesis.stabilise import choose_rigid_markers, fill_gaps, stabilise
from lsfcorpus.synthesis.thinshell import thinshell_gram


def synthesis_residual(
    takes: dict[str, Markers], mm: MarkerMap, rig, *, shared: bool = True
) -> dict:
    """Median marker residual (mm) of one actor's takes through the library's synthesis."""
    labels = list(mm.markers)
    pos = {name: t.select(labels).positions for name, t in takes.items()}
    filled, rigid = {}, set()
    hf = head_frame(list(pos.values()), labels, mm.roles) if shared else None
    for name, p in pos.items():
        if hf is not None:
            idx = [labels.index(lab) for lab in hf.rigid]
            st = stabilise(p, idx, reference=hf.reference_mm)
        else:  # before: each take its own least-moving markers and reference
            st = stabilise(p, choose_rigid_markers(p, n=6))
        rigid |= {labels[i] for i in st.rigid_idx}
        filled[name] = fill_gaps(st.positions, takes[name].rate, 0.1)
    ref = neutral_reference([NeutralTake(n, n.split("_")[0], p) for n, p in filled.items()])
    face = [i for i, r in enumerate(mm.roles) if r == "face"]
    vf = mm.vertices[face]
    rt = fit_retarget(ref.pose[face], rig.neutral[vf])
    G = thinshell_gram(rig.neutral, rig.faces, rig.deltas, vf, 1.0, 1.0)
    res = []
    for p in filled.values():
        out = solve_frames(rt(p[:, face]), rig.neutral[vf], rig.deltas[:, vf], G, SolveParams())
        res.append(out.residual_mm[out.valid])
    return {"median_mm": float(np.nanmedian(np.concatenate(res))), "rigid": sorted(rigid),
            "mode": SolveParams().mode}


def without_head_markers(capture_dir: Path, mm: MarkerMap, out_dir: Path) -> dict[str, Markers]:
    """The actor's C3D takes without their head markers, written as TRC and read back."""
    face = list(mm.face().markers)
    out_dir.mkdir(parents=True, exist_ok=True)
    takes = {}
    for c3d in sorted(capture_dir.glob("*.c3d")):
        trc = out_dir / f"{c3d.stem}.trc"
        write_trc(trc, read_c3d(c3d).select(face))
        takes[c3d.stem] = read_trc(trc)
    return takes


def measure(demo: Path, work: Path) -> list[dict]:
    """The three arms for every actor of the demo at ``demo``."""
    mm = read_marker_map(demo / "marker_map.csv")
    face_mm = mm.face()
    rig = load_rig(demo / "rig", neutral="neutral.obj", units="cm", cache_dir=work / "cache")
    rows = []
    for actor in sorted(p for p in (demo / "captures").iterdir() if p.is_dir()):
        with_head = {c.stem: read_c3d(c) for c in sorted(actor.glob("*.c3d"))}
        no_head = without_head_markers(actor, mm, work / "trc" / actor.name)
        t0 = time.perf_counter()
        a = synthesis_residual(with_head, mm, rig)
        b = synthesis_residual(no_head, face_mm, rig)
        c = synthesis_residual(no_head, face_mm, rig, shared=False)
        rows.append({"actor": actor.name, "head": a, "no_head": b, "no_head_per_take": c,
                     "ratio": b["median_mm"] / a["median_mm"],
                     "seconds": time.perf_counter() - t0})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--n-actors", type=int, default=1)
    ap.add_argument("--scale", type=float, default=0.15, help="demo duration_scale")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args(argv)
    from lsfcorpus.demo.captures import generate_demo

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.out or tmp)
        generate_demo(work / "demo", seed=args.seed, n_actors=args.n_actors,
                      emotions=("joy", "anger"), duration_scale=args.scale, progress=False)
        rows = measure(work / "demo", work)
    ok = True
    for r in rows:
        print(f"{r['actor']} (solve mode {r['head']['mode']}): median marker residual "
              f"head markers {r['head']['median_mm']:.3f} mm, no head markers (TRC, one head "
              f"frame per actor) {r['no_head']['median_mm']:.3f} mm, no head markers, one "
              f"head frame per take {r['no_head_per_take']['median_mm']:.3f} mm; ratio "
              f"{r['ratio']:.2f} (target <= 1.5) {'PASS' if r['ratio'] <= 1.5 else 'FAIL'}; "
              f"rigid set without head markers {r['no_head']['rigid']}; {r['seconds']:.1f} s")
        ok &= r["ratio"] <= 1.5
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
