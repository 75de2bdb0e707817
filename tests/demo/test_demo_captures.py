"""The demo corpus generator: layout, read-back through io, known answers, protocol, determinism."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from lsfcorpus.demo import captures as cap
from lsfcorpus.demo.captures import (
    SMALL_DEMO,
    Morphology,
    Schedule,
    apply_morphology,
    frame_labels,
    generate_demo,
    ie_schedule,
    occlusion_mask,
    se_schedule,
    se_sequence,
)
from lsfcorpus.demo.expressions import EMOTIONS, actor_prototypes, prototype_matrix
from lsfcorpus.demo.rig import SHAPE_NAMES, build_demo_rig
from lsfcorpus.errors import InputError
from lsfcorpus.io.annotations import read_annotations, segments_to_frames
from lsfcorpus.io.captures import discover_takes
from lsfcorpus.io.markermap import check_marker_map, read_marker_map
from lsfcorpus.io.markers import read_c3d
from lsfcorpus.io.tables import read_table

QUIET = {"progress": False}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The small demo (2 actors × joy, anger)."""
    return generate_demo(tmp_path_factory.mktemp("small"), **SMALL_DEMO, **QUIET)


@pytest.fixture(scope="module")
def exact(tmp_path_factory):
    """Noiseless, gap-free, motionless, avatar-shaped: markers follow the linear model."""
    return generate_demo(tmp_path_factory.mktemp("exact"), n_actors=1, emotions=("surprise",),
                         noise_mm=0.0, occlusion=False, head_motion=False, morphology=False,
                         **QUIET)


def _truth(take) -> tuple[pd.DataFrame, dict]:
    return read_table(take.truth)


def _pose(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    quat = df[["head_qx", "head_qy", "head_qz", "head_qw"]].to_numpy()
    rot = Rotation.from_quat(quat).as_matrix()
    return rot, df[["head_tx", "head_ty", "head_tz"]].to_numpy()


def _linear_markers(df: pd.DataFrame, vertices: np.ndarray) -> np.ndarray:
    """Avatar-space marker positions in mm, ``10 · (B0[V] + X · B[V])``, from the truth."""
    neutral, _, deltas = build_demo_rig()
    x = df[[f"bs_{n}" for n in SHAPE_NAMES]].to_numpy(np.float64)
    basis = np.stack([deltas[n][vertices] for n in SHAPE_NAMES])
    return 10.0 * (neutral[vertices][None] + np.einsum("fs,smc->fmc", x, basis))


def _runs(values: np.ndarray) -> list:
    change = np.ones(len(values), dtype=bool)
    change[1:] = values[1:] != values[:-1]
    return list(values[change])


# --------------------------------------------------------------------------------------
# Layout and read-back
# --------------------------------------------------------------------------------------

def test_layout_and_manifest(small):
    out = small.out_dir
    assert small.actors == ("actor01", "actor02") and small.emotions == ("joy", "anger")
    assert (out / "rig" / "neutral.obj").is_file()
    assert sorted(p.stem for p in (out / "rig").glob("*.obj")) == sorted(
        ["neutral", *SHAPE_NAMES])
    assert small.marker_map == out / "marker_map.csv" and small.marker_map.is_file()
    names = sorted(p.name for p in (out / "captures" / "actor01").iterdir())
    assert names == sorted(f"{t}_{e}.{ext}" for t in ("IE", "SE") for e in ("joy", "anger")
                           for ext in ("c3d", "eaf", "truth.parquet"))
    assert [(t.actor, t.take) for t in small.takes] == [
        (a, f"{k}_{e}") for a in small.actors for e in small.emotions for k in ("IE", "SE")]
    record = json.loads(small.manifest.read_text())
    assert record == small.to_dict()
    assert record["takes"][0]["c3d"] == "captures/actor01/IE_joy.c3d"
    assert small.take("actor02", "SE_anger").emotion == "anger"


def test_io_discovers_takes_with_annotations(small):
    takes = discover_takes(small.captures_dir, EMOTIONS)
    assert len(takes) == len(small.takes)
    for t in takes:
        assert t.take_type in ("IE", "SE") and t.emotion in small.emotions
        assert t.annotation == t.path.with_suffix(".eaf")


def test_marker_map(small):
    mm = read_marker_map(small.marker_map)
    assert len(mm.face()) >= 40 and len(mm.head()) in (3, 4)
    rig_n = build_demo_rig()[0].shape[0]
    labels = read_c3d(small.takes[0].c3d).labels
    check_marker_map(mm, labels, rig_n, small.marker_map)
    # Markers spread over every region of the face.
    stems = {m.rsplit("_", 1)[0] for m in mm.face().markers}
    for region in ("brow_inner", "lid_upper", "cheek_upper", "nose_tip", "mouth_corner",
                   "lip_upper", "lip_lower", "chin", "jaw"):
        assert region in stems


def test_c3d_reads_back(small):
    mm = read_marker_map(small.marker_map)
    fractions = []
    for take in small.takes:
        m = read_c3d(take.c3d)
        assert m.labels == mm.markers and m.rate == 200.0 and m.n_frames == take.n_frames
        missing = np.isnan(m.positions).any(axis=2)
        fractions.append(missing.mean())
        # Lab frame in mm, Z up: the head is at standing height and about 20 cm across.
        z = np.nanmedian(m.positions[..., 2])
        assert 1300.0 < z < 1900.0
        spread = np.nanmax(m.positions, axis=(0, 1)) - np.nanmin(m.positions, axis=(0, 1))
        assert 100.0 < spread.max() < 500.0
    assert 0.01 <= np.mean(fractions) <= 0.03 and max(fractions) < 0.04


def test_eaf_reads_back_and_matches_truth(small):
    for take in small.takes:
        seg = read_annotations(take.eaf, tier="emotion")
        df, _ = _truth(take)
        assert set(seg["label"]) <= {"neutral", *small.emotions}
        assert seg["start_s"].iloc[0] == 0.0
        assert seg["end_s"].iloc[-1] == pytest.approx(take.n_frames / 200.0, abs=1e-3)
        manual = segments_to_frames(seg, take.n_frames, 200.0)
        agree = np.mean(manual == df["label"].to_numpy(dtype=object))
        assert agree > 0.95
        # The manual boundaries are the true ones, give or take 40 ms (+ ms rounding).
        true_edges = np.flatnonzero(df["label"].to_numpy()[1:] != df["label"].to_numpy()[:-1])
        true_t = (true_edges + 1) / 200.0
        manual_t = seg["start_s"].to_numpy()[1:]
        assert len(true_t) == len(manual_t)
        assert np.abs(true_t - manual_t).max() <= 0.0405
        assert np.abs(true_t - manual_t).max() > 0.0  # it is jittered, not copied


def test_truth_table(small):
    df, meta = _truth(small.takes[0])
    bs = [f"bs_{n}" for n in SHAPE_NAMES]
    assert list(df.columns[:2]) == ["frame", "time_s"] and list(df.columns[2:2 + len(bs)]) == bs
    assert all(df[c].dtype == np.float32 for c in bs)
    x = df[bs].to_numpy()
    assert x.min() >= 0.0 and x.max() <= 1.0
    assert np.array_equal(df["frame"].to_numpy(), np.arange(len(df)))
    np.testing.assert_allclose(df["time_s"].to_numpy(), np.arange(len(df)) / 200.0)
    assert set(df["label"]) == {"neutral", "joy"}
    assert set(df["phase"]) == {"neutral", "transition", "peak"}
    assert meta["rate"] == 200.0 and meta["shape_names"] == list(SHAPE_NAMES)
    # Peaks carry the emotion, rests are neutral, and joy drives smiles, not brows down.
    peak = df["phase"] == "peak"
    assert (df.loc[peak, "label"] == "joy").all()
    assert (df.loc[df["phase"] == "neutral", "label"] == "neutral").all()
    assert df.loc[peak, "bs_mouthSmile_L"].mean() > 0.4 > df.loc[peak, "bs_browDown_L"].mean()


# --------------------------------------------------------------------------------------
# Known answers
# --------------------------------------------------------------------------------------

def test_known_answer_linear_model(exact):
    """Markers = R · 10 (B0[V] + X B[V]) + T, up to the float32 storage of the C3D."""
    mm = read_marker_map(exact.marker_map)
    for take in exact.takes:
        df, _ = _truth(take)
        m = read_c3d(take.c3d)
        assert not np.isnan(m.positions).any()
        rot, trans = _pose(df)
        # Motionless: one pose for the whole take.
        assert np.ptp(rot, axis=0).max() < 1e-12 and np.ptp(trans, axis=0).max() < 1e-9
        expected = np.einsum("fij,fmj->fmi", rot, _linear_markers(df, mm.vertices))
        expected += trans[:, None, :]
        ulp = np.spacing(np.abs(expected).astype(np.float32)).astype(np.float64)
        np.testing.assert_array_less(np.abs(m.positions - expected), ulp + 1e-9)


def test_known_answer_with_morphology_and_motion(tmp_path):
    """Undoing the truth pose gives exactly F_a(avatar markers); F_a is not affine."""
    man = generate_demo(tmp_path, n_actors=2, emotions=("joy",), noise_mm=0.0, occlusion=False,
                        reps=(2, 2), **QUIET)
    mm = read_marker_map(man.marker_map)
    take = man.take("actor02", "IE_joy")
    df, _ = _truth(take)
    m = read_c3d(take.c3d)
    rot, trans = _pose(df)
    local = np.einsum("fji,fmj->fmi", rot, m.positions - trans[:, None, :])  # R^T (m - T)
    avatar_mm = _linear_markers(df, mm.vertices)
    want = apply_morphology(avatar_mm / 10.0, man.morphology["actor02"])
    np.testing.assert_allclose(local, want, atol=5e-4)
    # The head moves: several degrees and tens of mm over the take.
    angles = Rotation.from_matrix(np.einsum("fij,jk->fik", rot, rot[0].T)).magnitude()
    assert 2.0 < np.degrees(angles.max()) < 25.0
    assert 10.0 < np.ptp(trans, axis=0).max() < 200.0
    # The actor's face is not an affine image of the avatar's: a retargeting map is needed.
    src = np.c_[avatar_mm.reshape(-1, 3), np.ones(avatar_mm.shape[0] * avatar_mm.shape[1])]
    dst = local.reshape(-1, 3)
    fit, *_ = np.linalg.lstsq(src, dst, rcond=None)
    resid = np.sqrt(np.mean(np.sum((src @ fit - dst) ** 2, axis=1)))
    assert resid > 0.5


def test_morphology_identity_and_actors_differ(small):
    p = np.random.default_rng(0).normal(size=(50, 3)) * 5
    np.testing.assert_array_equal(apply_morphology(p, None), 10.0 * p)
    np.testing.assert_allclose(apply_morphology(p, Morphology()), 10.0 * p, atol=1e-12)
    a, b = small.morphology["actor01"], small.morphology["actor02"]
    assert 0.9 <= a.scale <= 1.15 and 0.9 <= b.scale <= 1.15 and abs(a.scale - b.scale) > 0.05
    assert a != b


# --------------------------------------------------------------------------------------
# Protocol
# --------------------------------------------------------------------------------------

def test_ie_schedule_follows_protocol():
    counts = set()
    for seed in range(40):
        s = ie_schedule(np.random.default_rng(seed), "joy")
        n = len(s.emotion)
        counts.add(n)
        onset, hold, offset = s.hold - s.start, s.release - s.hold, s.end - s.release
        rests = np.diff(np.r_[0.0, np.c_[s.start, s.end].ravel(), s.duration_s])[::2]
        assert np.all((0.2 <= onset) & (onset <= 0.5)) and np.all((0.2 <= offset) & (offset <= 0.5))
        assert np.all((0.6 <= hold) & (hold <= 1.5))
        assert np.all((0.8 <= rests) & (rests <= 1.6)) and len(rests) == n + 1
        assert np.all((0.6 <= s.intensity) & (s.intensity <= 1.0))
        assert np.ptp(hold) > 0 and np.ptp(s.intensity) > 0  # vary between repetitions
    assert counts == {5, 6}


def test_generated_ie_take_has_5_or_6_peaks(exact):
    df, _ = _truth(exact.take("actor01", "IE_surprise"))
    peaks = [p for p in _runs(df["phase"].to_numpy()) if p == "peak"]
    assert len(peaks) in (5, 6)
    labels = _runs(df["label"].to_numpy())
    assert labels == ["neutral", "surprise"] * len(peaks) + ["neutral"]


def test_se_order_is_the_papers():
    # "neutre joie surprise joie colère joie peur joie tristesse joie dégoût joie"
    assert se_sequence("joy") == ("joy", "surprise", "joy", "anger", "joy", "fear", "joy",
                                  "sadness", "joy", "disgust", "joy")
    s = se_schedule(np.random.default_rng(1), "joy")
    t = np.arange(int(s.duration_s * 200)) / 200.0
    label, _ = frame_labels(s, cap.envelopes(s, t))
    assert _runs(label) == ["neutral", *se_sequence("joy"), "neutral"]
    # Cross-fades: no neutral frame between the first and the last expression.
    inside = label[np.flatnonzero(label != "neutral")[0]:np.flatnonzero(label != "neutral")[-1]]
    assert "neutral" not in set(inside)


def test_generated_se_take_order(small):
    df, _ = _truth(small.take("actor01", "SE_anger"))
    assert _runs(df["label"].to_numpy()) == ["neutral", "anger", "joy", "anger", "neutral"]


def test_label_rule_known_answer():
    s = Schedule(np.array([1.0, 3.0]), np.array([2.0, 4.0]), np.array([3.0, 5.0]),
                 np.array([4.0, 6.0]), ("joy", "fear"), np.array([1.0, 1.0]), 7.0)
    t = np.array([0.5, 1.4, 1.6, 2.5, 3.4, 3.6, 4.5, 5.6, 6.5])
    label, phase = frame_labels(s, cap.envelopes(s, t))
    assert label.tolist() == ["neutral", "neutral", "joy", "joy", "joy", "fear", "fear",
                              "neutral", "neutral"]
    assert phase.tolist() == ["neutral", "transition", "transition", "peak", "transition",
                              "transition", "peak", "transition", "neutral"]


def test_occlusion_gaps():
    rng = np.random.default_rng(3)
    prop = np.r_[np.full(40, 1.0), np.full(4, 3.0), np.full(4, 0.3)]
    mask = occlusion_mask(rng, 4000, prop, 200.0, 0.02)
    assert mask.shape == (4000, 48) and 0.012 < mask.mean() < 0.025
    lengths = []
    for k in range(48):
        col = np.r_[False, mask[:, k], False].astype(np.int8)
        d = np.diff(col)
        lengths += list(np.flatnonzero(d == -1) - np.flatnonzero(d == 1))
    lengths = np.array(lengths)
    assert np.mean(lengths <= 20) > 0.8 and lengths.max() <= 0.5 * 200 * 2
    assert mask[:, 40:44].mean() > mask[:, 44:].mean()  # prone markers occlude more


def test_actor_style_close_to_prototypes():
    base = prototype_matrix(SHAPE_NAMES)
    a = actor_prototypes(np.random.default_rng(0), SHAPE_NAMES)
    b = actor_prototypes(np.random.default_rng(1), SHAPE_NAMES)
    assert not np.allclose(a, b)
    for k in range(len(EMOTIONS)):
        assert np.corrcoef(a[k], base[k])[0, 1] > 0.85
    # Each actor leans to one side a little, but not much.
    left = [i for i, n in enumerate(SHAPE_NAMES) if n.endswith("_L")]
    right = [SHAPE_NAMES.index(SHAPE_NAMES[i][:-2] + "_R") for i in left]
    ratio = a[:, left].sum() / a[:, right].sum()
    assert 0.75 < ratio < 1.33 and ratio != 1.0
    np.testing.assert_allclose(
        actor_prototypes(np.random.default_rng(0), SHAPE_NAMES, style=0, asymmetry=0, leak=0,
                         drop=0),
        base)


# --------------------------------------------------------------------------------------
# Determinism, options, progress
# --------------------------------------------------------------------------------------

def _digests(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic_bytes_and_stable_subsets(small, tmp_path):
    """Same seed: byte-identical files, also when the demo is a subset; other seed: new takes."""
    opts = {**SMALL_DEMO, "emotions": ("joy",), "n_actors": 1, **QUIET}
    again = generate_demo(tmp_path / "again", **opts)
    other = generate_demo(tmp_path / "other", seed=8, **opts)
    a, b, c = _digests(small.out_dir), _digests(again.out_dir), _digests(other.out_dir)
    shared = [k for k in b if not k.startswith("captures/") or "IE_joy" in k]
    shared.remove("demo_manifest.json")
    assert len(shared) == 1 + len(SHAPE_NAMES) + 1 + 3  # rig, marker map, one IE take
    assert all(a[k] == b[k] for k in shared)
    assert {k for k in b if b[k] != c[k]} == {k for k in b if k.startswith("captures/")} | {
        "demo_manifest.json"}
    assert b["rig/neutral.obj"] == c["rig/neutral.obj"]  # the rig does not depend on the seed
    assert b'DATE="2016-11-16' in again.take("actor01", "IE_joy").eaf.read_bytes()


@pytest.mark.parametrize("bad", [{"emotions": ("joy", "boredom")}, {"n_actors": 0},
                                 {"reps": (6, 5)}, {"noise_mm": -1.0}, {"rate": 0.0},
                                 {"emotions": ()}, {"duration_scale": 0.0}])
def test_bad_options_raise(tmp_path, bad):
    with pytest.raises(InputError):
        generate_demo(tmp_path, **bad, **QUIET)
    assert not (tmp_path / "captures").exists()


def test_parts_are_independent_streams(exact, tmp_path):
    """Switching the gaps and the noise on leaves the coefficients and the pose unchanged."""
    opts = {"n_actors": 1, "emotions": ("surprise",), "head_motion": False,
            "morphology": False, **QUIET}
    noisy = generate_demo(tmp_path, **opts).take("actor01", "IE_surprise")
    clean = exact.take("actor01", "IE_surprise")
    a, b = read_c3d(noisy.c3d).positions, read_c3d(clean.c3d).positions
    assert 0.01 < np.isnan(a).any(axis=2).mean() < 0.03 and not np.isnan(b).any()
    diff = a - b
    assert 0.45 < np.nanstd(diff) < 0.55 and abs(np.nanmean(diff)) < 0.01  # the noise only
    assert noisy.truth.read_bytes() == clean.truth.read_bytes()


def test_rewrite_removes_stale_takes_only(tmp_path, capsys):
    opts = {"n_actors": 1, "reps": (1, 1), "duration_scale": 0.3}
    generate_demo(tmp_path, emotions=("joy", "anger"), **opts, **QUIET)
    note = tmp_path / "captures" / "actor01" / "notes.txt"
    note.write_text("mine")
    man = generate_demo(tmp_path, emotions=("joy",), **opts)
    left = sorted(p.name for p in (tmp_path / "captures" / "actor01").iterdir())
    assert left == sorted(["notes.txt"] + [f"{k}_joy.{e}" for k in ("IE", "SE")
                                            for e in ("c3d", "eaf", "truth.parquet")])
    assert len(discover_takes(man.captures_dir, EMOTIONS)) == 2
    # One progress line per take on stderr.
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == len(man.takes) == 2
    assert lines[0].startswith("demo: actor01 IE_joy:") and "frames" in lines[0]
