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

With ``--workflow DIR`` it instead builds two small studies in DIR (2 actors, joy and
anger, ``duration_scale`` 0.15): ``head`` (the demo as written) and ``nohead`` (its takes
as TRC without head markers, a marker map without them), runs the whole workflow on each
(``snakemake --cores 2``, a few minutes each) and prints the median marker residual of the
solve outputs and the frame accuracies of ``reports/metrics.json``; targets: residual within
1.5x, leave-one-actor-out (SE takes) HMM accuracy within 0.03.
"""

from __future__ import annotations

import argparse
import subprocess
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
    for name, p in filled.items():
        out = solve_frames(rt(p[:, face]), rig.neutral[vf], rig.deltas[:, vf], G, SolveParams(),
                           rate=takes[name].rate)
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


#: The small study of ``--workflow`` (the test suite's TINY config).
STUDY = {
    "captures": "demo/captures", "rig": "demo/rig", "marker_map": "demo/marker_map.csv",
    "emotions": ["joy", "anger"], "seed": 11,
    "demo": {"out": "demo", "n_actors": 2, "duration_scale": 0.15},
    "segment": {"n_mix": 3, "n_iter": 15}, "train": {"n_mix": 3, "n_seeds": 1, "n_iter": 15},
}


def workflow_study(work: Path) -> dict:
    """Run the workflow on ``work`` (holding my.yaml and demo/); residual and accuracies."""
    import json

    from lsfcorpus.io.tables import read_table

    bin_dir = Path(sys.executable).parent
    repo = Path(__file__).resolve().parents[1]
    t0 = time.perf_counter()
    proc = subprocess.run([str(bin_dir / "snakemake"), "--snakefile", str(repo / "Snakefile"),
                           "--directory", str(work), "--configfile", str(work / "my.yaml"),
                           "--cores", "2"], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"workflow failed in {work}:\n{proc.stderr[-3000:]}")
    res, mode = [], None
    for f in sorted((work / "results/solve").rglob("*.parquet")):
        df, meta = read_table(f)
        res.append(df["marker_rmse_mm"].to_numpy()[df["valid"].to_numpy(bool)])
        mode = meta["params"].get("mode")
    metrics = json.loads((work / "reports/metrics.json").read_text())["results"]
    acc = {k: {a: v[a]["frame"]["accuracy"] for a in ("hmm", "discriminative") if a in v}
           for k, v in metrics.items()}
    rigid = sorted({tuple(json.loads(h.read_text())["rigid_markers"])
                    for h in (work / "results/headframe").glob("*.json")})
    return {"median_mm": float(np.nanmedian(np.concatenate(res))), "accuracy": acc,
            "mode": mode, "rigid": rigid, "seconds": time.perf_counter() - t0}


def run_workflows(root: Path) -> int:
    """The ``--workflow`` comparison (module docstring)."""
    import shutil

    import yaml

    from lsfcorpus.demo.captures import generate_demo
    from lsfcorpus.io.markermap import write_marker_map

    head, nohead = root / "head", root / "nohead"
    for p in (head, nohead):
        shutil.rmtree(p, ignore_errors=True)
    head.mkdir(parents=True)
    (head / "my.yaml").write_text(yaml.safe_dump(STUDY))
    d = STUDY["demo"]
    generate_demo(head / "demo", seed=STUDY["seed"], n_actors=d["n_actors"],
                  emotions=tuple(STUDY["emotions"]), duration_scale=d["duration_scale"],
                  progress=False)
    shutil.copytree(head, nohead)
    mm = read_marker_map(nohead / "demo/marker_map.csv")
    write_marker_map(nohead / "demo/marker_map.csv", mm.face())
    for c3d in sorted((nohead / "demo/captures").rglob("*.c3d")):
        write_trc(c3d.with_suffix(".trc"), read_c3d(c3d).select(list(mm.face().markers)))
        c3d.unlink()
    a, b = workflow_study(head), workflow_study(nohead)
    for name, r in (("head markers (C3D)", a), ("no head markers (TRC)", b)):
        print(f"{name}: solve mode {r['mode']}, median marker residual {r['median_mm']:.3f} mm, "
              f"frame accuracy {r['accuracy']}, rigid sets {r['rigid']}, {r['seconds']:.0f} s")
    ratio = b["median_mm"] / a["median_mm"]
    loao = "leave_one_actor_out"
    gap = abs(b["accuracy"][loao]["hmm"] - a["accuracy"][loao]["hmm"])
    ok = ratio <= 1.5 and gap <= 0.03
    print(f"residual ratio {ratio:.2f} (target <= 1.5), SE (leave-one-actor-out) HMM accuracy "
          f"gap {gap:.3f} (target <= 0.03): {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--workflow", default=None, metavar="DIR",
                    help="compare full workflow runs in DIR instead (minutes)")
    ap.add_argument("--n-actors", type=int, default=1)
    ap.add_argument("--scale", type=float, default=0.15, help="demo duration_scale")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args(argv)
    if args.workflow:
        return run_workflows(Path(args.workflow))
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
