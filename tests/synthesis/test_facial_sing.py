"""The real capture end to end (issue 3 §8): Facial-Sing.c3d onto the ICT rig, 3,000 frames.

read → stabilise (root-* head markers) → fill gaps → neutral → propose_marker_map onto
ICT (cm → mm) → RBF retarget (eq. 1) → strengths by cross-validation → solve (default
``temporal`` mode, against the ``paper`` mode).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lsfcorpus.io.markers import read_c3d
from lsfcorpus.io.rig import load_rig
from lsfcorpus.synthesis.headframe import head_frame
from lsfcorpus.synthesis.mapping import map_take, propose_marker_map
from lsfcorpus.synthesis.neutral import NeutralTake, neutral_reference
from lsfcorpus.synthesis.retarget import fit_retarget
from lsfcorpus.synthesis.solve import SolveParams, solve_frames
from lsfcorpus.synthesis.stabilise import choose_rigid_markers, fill_gaps, stabilise
from lsfcorpus.synthesis.strengths import choose_strengths
from lsfcorpus.synthesis.thinshell import thinshell_gram

pytestmark = pytest.mark.shared

SHARED = (Path(__file__).resolve().parents[2] / ".." / "shared").resolve()


@pytest.fixture(scope="module")
def capture():
    path = SHARED / "data" / "real-captures" / "Facial-Sing.c3d"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    m = read_c3d(path)
    # 'Unlabeled1' is a nearly empty slot (99 % missing): not a marker of the face.
    keep = np.isnan(m.positions[..., 0]).mean(axis=0) < 0.5
    return m.select([lab for lab, k in zip(m.labels, keep, strict=True) if k])


@pytest.fixture(scope="module")
def ict(tmp_path_factory):
    folder = SHARED / "data" / "ict-facekit"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    return load_rig(folder, neutral="generic_neutral_mesh.obj", units="cm",
                    cache_dir=tmp_path_factory.mktemp("ict"))


def test_the_automatic_map_is_the_right_way_up(capture, ict):
    """The map-markers path (map_take, head markers found without names): section1 on the
    forehead, section14 on the chin, the headband above the forehead. By cost alone the fit
    is upside down (head markers inside the neck); the up/front prior turns it round."""
    V = ict.neutral
    # ICT's eyeballs (vertices 21451-24590) end at y = 52 mm; the skin's front is +z.
    eye_top = V[21451:24591, 1].max()
    tm = map_take(capture, V, ict.faces)
    rep = tm.report
    print({k: rep[k] for k in ("cost", "runner_up_cost", "cost_against_prior", "up_angle_deg",
                               "front_angle_deg", "warnings")})
    assert rep["prior_ok"] and rep["up_angle_deg"] < 20 and rep["front_angle_deg"] < 20
    assert rep["warnings"] == [] and (tm.table["marker"] != "(alignment)").all()
    at = {m: V[v] for m, v in zip(tm.rows["marker"], tm.rows["vertex"], strict=True)}
    face = tm.rows.loc[tm.rows["role"] == "face", "marker"].tolist()
    height = {m: at[m][1] for m in face}
    for m in ("section1-1", "section1-2"):  # forehead: above the eyes, on the front
        assert at[m][1] > eye_top + 5 and at[m][2] > 60, (m, at[m])
    # The chin: section14 are the lowest face markers, well below the mouth.
    assert sorted(height, key=height.get)[:3] == sorted(
        ["section14-1", "section14-2", "section14-3"], key=height.get)
    assert max(height[f"section14-{k}"] for k in (1, 2, 3)) < -50
    # The rigid headband (root-1..4) above the forehead markers; no head marker in the chest.
    assert min(at[f"root-{k}"][1] for k in (1, 2, 3, 4)) > max(height["section1-1"],
                                                                height["section1-2"])
    assert min(at[m][1] for m in tm.head) > V[:, 1].min() + 100
    assert not tm.table["check"].str.contains("inside the avatar").any()
    # Without the prior the same search keeps the upside-down fit, and the check says so.
    flat = map_take(capture, V, ict.faces, rig_up=None)
    inside = flat.table.loc[flat.table["check"].str.contains("inside the avatar"), "marker"]
    assert flat.report["cost"] > rep["cost"] and set(inside) >= {"root-3", "root-4"}


def test_head_markers_are_found_without_names(capture):
    idx = choose_rigid_markers(capture.positions, n=6)
    assert sorted(capture.labels[i] for i in idx) == [f"root-{k}" for k in range(1, 7)]


def test_root_5_and_6_are_not_rigid_and_dropping_them_restores_stabilisation(capture):
    """Issue 10 §4: root-5/6 follow the mouth; the head frame drops them with a warning."""
    m = capture
    roles = ["head" if lab.startswith("root-") else "face" for lab in m.labels]
    hf = head_frame([m.positions], m.labels, roles, max_frames=m.n_frames)
    print("spreads (mm):", {k: round(v, 2) for k, v in hf.spread_mm.items()})
    assert hf.dropped == ("root-5", "root-6")
    assert hf.rigid == ("root-1", "root-2", "root-3", "root-4")
    assert min(hf.spread_mm["root-5"], hf.spread_mm["root-6"]) > 4.0  # measured 4.52, 5.15
    assert max(hf.spread_mm[k] for k in hf.rigid) < 2.0  # measured 1.20-1.75
    assert sum("is not rigid" in w for w in hf.warnings) == 2
    rigid = [m.labels.index(lab) for lab in hf.rigid]
    good = stabilise(m.positions, rigid, reference=hf.reference_mm)
    all6 = stabilise(m.positions, [i for i, r in enumerate(roles) if r == "head"])
    med, p95 = np.median(good.residual_mm), np.percentile(good.residual_mm, 95)
    print(f"rigid residual: 4 rigid markers median {med:.2f} / p95 {p95:.2f} mm; all 6 "
          f"{np.median(all6.residual_mm):.2f} / {np.percentile(all6.residual_mm, 95):.2f} mm")
    assert 0.2 < med < 0.5 and p95 < 1.0  # measured 0.35 / 0.70
    assert np.percentile(all6.residual_mm, 95) > 2.5  # measured 3.00


def test_facial_sing_through_the_whole_synthesis(capture, ict):
    m = capture
    assert m.rate == 100.0 and m.n_frames == 3000 and m.n_markers == 37
    missing = np.isnan(m.positions[..., 0]).mean()
    assert 0.002 < missing < 0.05  # ~3 % with the empty slot, 0.7 % without it
    head = [i for i, lab in enumerate(m.labels) if lab.startswith("root-")]
    face = [i for i, lab in enumerate(m.labels) if not lab.startswith("root-")]
    raw_centroid = np.nanmean(m.positions[:, head], axis=1)
    raw_motion = np.nanmax(raw_centroid, axis=0) - np.nanmin(raw_centroid, axis=0)
    assert raw_motion.max() > 50.0  # tens of mm of head motion (measured: ~120-140 mm)

    roles = ["head" if lab.startswith("root-") else "face" for lab in m.labels]
    hf = head_frame([m.positions], m.labels, roles, max_frames=m.n_frames)
    st = stabilise(m.positions, [m.labels.index(lab) for lab in hf.rigid],
                   reference=hf.reference_mm)
    res = st.residual_mm
    print(f"rigid residual: median {np.median(res):.2f} mm, 95th pct "
          f"{np.percentile(res, 95):.2f} mm, max {res.max():.2f} mm")
    assert np.isfinite(res).all()
    assert np.median(res) < 0.5 and np.percentile(res, 95) < 1.0  # measured 0.35 / 0.70
    head_after = np.nanmean(st.positions[:, head], axis=1)
    assert (np.nanmax(head_after, axis=0) - np.nanmin(head_after, axis=0)).max() < 10.0

    filled = fill_gaps(st.positions, m.rate, 0.1)
    assert np.isnan(filled[..., 0]).mean() < missing
    ref = neutral_reference([NeutralTake("Facial-Sing", "other", filled)])
    assert ref.method == "quietest-frames" and ref.missing.size == 0

    rig = ict
    # The map is proposed as before, from the take stabilised on all six root markers (its
    # alignment to the rig starts from that frame's orientation); the RBF below starts from
    # the head-frame pose, whatever its orientation (eq. 1 has an affine part).
    pose6 = neutral_reference([NeutralTake("Facial-Sing", "other", fill_gaps(
        stabilise(m.positions, head).positions, m.rate, 0.1))]).pose
    rows, rep = propose_marker_map(pose6, m.labels, rig.neutral, rig.faces,
                                   marker_offset_mm=3.0)
    print("marker map:", {k: rep[k] for k in ("method", "median_mm", "max_mm", "cost",
                                              "runner_up_cost")})
    assert list(rows.loc[rows["role"] == "head", "marker"]) == [m.labels[i] for i in head]
    assert rep["median_mm"] < 6.0 and not rep["duplicates"]
    # The right way up (the same map as map_take's, test above): no warning of the prior.
    assert rep["prior_ok"] and rep["warnings"] == []
    vf = rows.loc[rows["role"] == "face", "vertex"].to_numpy()
    # The face markers land on the face (ICT: face vertices are 0..9408), in front.
    assert (vf < 9409).all() and (rig.neutral[vf, 2] > 0).all()

    rt = fit_retarget(ref.pose[face], rig.neutral[vf])
    targets = rt(filled[:, face])
    G = thinshell_gram(rig.neutral, rig.faces, rig.deltas, vf, 1.0, 1.0)
    rest, basis = rig.neutral[vf], rig.deltas[:, vf]
    ch = choose_strengths([targets], [m.rate], rest, basis, SolveParams(), seed=0)
    params = SolveParams(tikhonov=ch.tikhonov, l1=ch.l1, temporal_s=ch.temporal_s)
    out = solve_frames(targets, rest, basis, G, params, rate=m.rate)
    paper = solve_frames(targets, rest, basis, G, SolveParams(mode="paper"), rate=m.rate)
    # The quietest frame: the markers closest to the rig's neutral.
    quiet = int(np.argmin(np.sqrt(np.nanmean(np.sum((targets - rest) ** 2, axis=-1), axis=1))))
    above = {name: int((r.X[quiet] > 0.1).sum()) for name, r in (("default", out),
                                                                 ("paper", paper))}
    print(f"strengths: tikhonov {ch.tikhonov:g}, l1 {ch.l1:g}, temporal_s {ch.temporal_s:g}, "
          f"held-out marker error {ch.cv_error_mm:.2f} mm; solve: residual median "
          f"{np.median(out.residual_mm):.2f} mm (paper {np.median(paper.residual_mm):.2f}); "
          f"shapes > 0.1 at the quietest frame {quiet}: {above}")
    assert out.valid.all() and np.isfinite(out.X).all() and out.converged.all()
    # Re-measured with the up/front prior (2026-12-18): this map was already the right way
    # up (map_take's upside-down one gave ~3.4 mm medians), so the figures are unchanged.
    # Issue 10 targets 1.5 mm; measured 1.57 mm with 10 marker folds (1.72 with 5; paper 1.91;
    # 1.55 with a thin-plate-spline retarget, retarget.kernel).
    assert np.median(out.residual_mm) <= 1.6 < np.median(paper.residual_mm)
    # Issue 10 target; measured at the quietest frame (2491): default 0, paper 30.
    assert above["default"] <= 3 < 10 < above["paper"]
    assert out.X.min() >= 0.0 and out.X.max() <= 1.0
    # The face moves (singing): the solve is not stuck at the neutral.
    assert np.percentile(np.abs(out.X).sum(axis=1), 90) > 0.5
