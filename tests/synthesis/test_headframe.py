"""One head frame per actor (issue 10 §4): rigidity check of head markers, one rigid subset
and one reference shape for all takes of an actor, and the head-frame / stabilise CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lsfcorpus.cli import main
from lsfcorpus.io.markers import Markers, write_trc
from lsfcorpus.io.tables import frame_to_markers, read_table
from lsfcorpus.synthesis.headframe import (
    HeadFrame,
    distance_spreads,
    head_frame,
    rigidity_check,
)
from lsfcorpus.synthesis.stabilise import stabilise

from .conftest import random_rotation

N_NEUTRAL = 60  # neutral frames at the start of every synthetic take


def _rigid_motion(rng, n, pos):
    """Smooth head motion (±25° about a random axis, ±80 mm) applied to (n, m, 3) positions."""
    t = np.linspace(0, 1, n)
    axis = random_rotation(rng)[0]
    ang = np.radians(25) * np.sin(2 * np.pi * (t * rng.uniform(0.5, 1.5) + rng.uniform()))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = (np.eye(3) + np.sin(ang)[:, None, None] * K
         + (1 - np.cos(ang))[:, None, None] * (K @ K))
    R = R @ random_rotation(rng)  # a different lab placement per take
    shift = rng.uniform(-80, 80, 3) + 20 * np.sin(2 * np.pi * t)[:, None]
    return np.einsum("fij,fmj->fmi", R, pos) + shift[:, None]


def _activation(rng, n):
    """0 for the first N_NEUTRAL frames, then smooth bursts in [0, 1] (~half the frames)."""
    t = np.arange(n - N_NEUTRAL)
    a = np.clip(np.sin(2 * np.pi * t / rng.uniform(60, 90)) * 1.5, 0, 1)
    return np.concatenate([np.zeros(N_NEUTRAL), a])


def _head_take(rng, n=400, noise=0.1, moving_mm=5.0):
    """5 rigid head markers + 1 head marker ('temple') that follows the mouth by
    ``moving_mm``, and 8 face markers; raw lab positions (n, 14, 3)."""
    head = np.array([[0, 120, 40], [70, 90, -10], [-70, 90, -10], [0, 100, -80],
                     [45, 130, -40], [-60, 40, 10]], dtype=float)
    face = rng.normal(size=(8, 3)) * [30, 30, 10] + [0, 0, 80]
    base = np.vstack([head, face])
    a = _activation(rng, n)
    pos = np.repeat(base[None], n, axis=0)
    pos[:, 5, 1] -= moving_mm * a  # the temple marker slides down when the mouth opens
    pos[:, 6:, 1] -= 10 * a[:, None] * rng.uniform(0.3, 1.0, 8)
    return _rigid_motion(rng, n, pos) + noise * rng.normal(size=pos.shape)


HEAD_LABELS = ["crown", "head_L", "head_R", "head_back", "head_top", "temple"]
LABELS = HEAD_LABELS + [f"face{i}" for i in range(8)]
ROLES = ["head"] * 6 + ["face"] * 8


def test_rigidity_check_finds_the_marker_that_moves(rng):
    pos = _head_take(rng)
    pair = distance_spreads(pos, range(6))
    assert pair.shape == (6, 6) and np.isnan(np.diag(pair)).all()
    keep, spread = rigidity_check(pos, np.arange(6), rigid_spread_mm=2.5)
    assert keep.tolist() == [True] * 5 + [False]
    assert spread[:5].max() < 1.0 and spread[5] > 3.0  # noise-level vs ~5 mm of slide
    # A generous threshold keeps it; a marker set already at the minimum is never cut.
    assert rigidity_check(pos, np.arange(6), rigid_spread_mm=20.0)[0].all()
    assert rigidity_check(pos, [0, 1, 5], rigid_spread_mm=0.01)[0].all()


def test_marker_noise_alone_is_not_called_non_rigid(rng):
    """The demo's 0.5 mm noise per coordinate gives raw distance ranges (p95 - p5) of 2.3 mm;
    the 5-frame moving mean takes them to ~1 mm, well under the 2.5 mm default."""
    pos = _head_take(rng, n=2000, noise=0.5, moving_mm=0.0)
    keep, spread = rigidity_check(pos, np.arange(6))
    assert keep.all() and spread.max() < 1.5
    raw = np.nanmedian(distance_spreads(pos, np.arange(6), smooth=1), axis=1)
    assert raw.min() > 2.0


def test_head_frame_drops_the_non_rigid_head_marker_with_a_warning(rng):
    takes = [_head_take(rng) for _ in range(3)]
    hf = head_frame(takes, LABELS, ROLES, rigid_spread_mm=2.5)
    assert hf.rigid == tuple(HEAD_LABELS[:5]) and hf.dropped == ("temple",)
    assert hf.rigid_from == "head markers" and hf.n_takes == 3 and hf.n_frames == 1200
    assert hf.reference_mm.shape == (5, 3)
    np.testing.assert_allclose(hf.reference_mm.mean(axis=0), 0.0, atol=1e-9)
    (warning,) = hf.warnings
    assert "temple is not rigid" in warning and f"{hf.spread_mm['temple']:.2f} mm" in warning
    assert hf.spread_mm["temple"] > 3.0 and max(hf.spread_mm[k] for k in hf.rigid) < 1.0
    # Stabilised with the rigid ones, the residual is at the noise level; with the temple
    # marker in the set, it follows the mouth.
    idx = list(range(5))
    good = stabilise(takes[0], idx, reference=hf.reference_mm)
    bad = stabilise(takes[0], list(range(6)))
    assert np.median(good.residual_mm) < 0.15 < np.percentile(bad.residual_mm, 95)
    # JSON round trip.
    back = HeadFrame.from_dict(json.loads(json.dumps(hf.to_dict())))
    assert back.rigid == hf.rigid and back.dropped == hf.dropped
    np.testing.assert_allclose(back.reference_mm, hf.reference_mm, atol=1e-6)


def test_three_head_markers_are_kept_even_when_one_is_not_rigid(rng):
    pos = _head_take(rng)[:, [0, 1, 5]]
    hf = head_frame([pos], ["a", "b", "temple"], ["head"] * 3)
    assert hf.rigid == ("a", "b", "temple") and not hf.dropped
    assert "kept although not rigid" in hf.warnings[-1]


def _actor(rng):
    """Two takes of one actor without head markers: take A moves markers 6..11 (mouth),
    take B markers 12..17 (brows); 0..5 move 0.3 mm in both. Both start neutral."""
    base = rng.normal(size=(18, 3)) * [40, 40, 20] + [0, 0, 80]
    direction = rng.normal(size=(18, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    takes = []
    for moving in (range(6, 12), range(12, 18)):
        n = 400
        a = _activation(rng, n)
        amp = np.full(18, 0.3)
        amp[list(moving)] = rng.uniform(8, 15, 6)
        pos = base[None] + a[:, None, None] * amp[None, :, None] * direction[None]
        takes.append(_rigid_motion(rng, n, pos) + 0.1 * rng.normal(size=pos.shape))
    return takes


def _neutral_pose(st_positions):
    return np.median(st_positions[:N_NEUTRAL], axis=0)


def test_two_takes_without_head_markers_share_one_head_frame(rng):
    takes = _actor(rng)
    labels = [f"m{i}" for i in range(18)]
    hf = head_frame(takes, labels, ["face"] * 18, n_rigid=6)
    assert hf.rigid_from == "least-moving markers"
    assert hf.rigid == tuple(labels[:6])  # the only markers still in *every* take
    assert "least-moving markers" in hf.warnings[0]
    a, b = (stabilise(t, np.arange(6), reference=hf.reference_mm) for t in takes)
    # The same neutral pose gives the same stabilised positions in both takes.
    diff = np.linalg.norm(_neutral_pose(a.positions) - _neutral_pose(b.positions), axis=1)
    assert diff.max() < 0.3, diff.max()
    # Each take on its own (the behaviour before): different rigid sets, different frames.
    own = [head_frame([t], labels, ["face"] * 18, max_frames=len(t)) for t in takes]
    assert own[0].rigid != own[1].rigid
    st = [stabilise(t, [labels.index(x) for x in h.rigid], reference=h.reference_mm)
          for t, h in zip(takes, own, strict=True)]
    apart = np.linalg.norm(_neutral_pose(st[0].positions) - _neutral_pose(st[1].positions),
                           axis=1)
    assert apart.max() > 10.0


def _write_study(tmp_path, takes, labels, roles):
    paths = []
    for name, pos in zip(("IE_joy", "SE_joy"), takes, strict=True):
        p = tmp_path / f"{name}.trc"
        write_trc(p, Markers(pos, tuple(labels), 100.0))
        paths.append(p)
    mmap = tmp_path / "marker_map.csv"
    mmap.write_text("marker,vertex,role\n" + "".join(
        f"{lab},{i},{r}\n" for i, (lab, r) in enumerate(zip(labels, roles, strict=True))))
    return paths, mmap


def test_cli_head_frame_then_stabilise_puts_both_takes_in_one_frame(rng, tmp_path, capsys):
    takes = _actor(rng)
    labels = [f"m{i}" for i in range(18)]
    paths, mmap = _write_study(tmp_path, takes, labels, ["face"] * 18)
    hfj = tmp_path / "headframe" / "actor.json"
    assert main(["head-frame", *map(str, paths), "--marker-map", str(mmap),
                 "--out", str(hfj)]) == 0
    err = capsys.readouterr().err
    assert "warning: 0 head markers" in err and "least-moving markers" in err
    doc = json.loads(hfj.read_text())
    assert doc["stage"] == "head-frame" and doc["rigid_from"] == "least-moving markers"
    assert doc["rigid_markers"] == labels[:6] and len(doc["reference_mm"]) == 6
    assert doc["captures"] == [str(p) for p in paths] and doc["labels"] == labels
    neutral = []
    for p in paths:
        out = tmp_path / f"{p.stem}.parquet"
        assert main(["stabilise", str(p), "--marker-map", str(mmap), "--head-frame", str(hfj),
                     "--out", str(out)]) == 0
        df, meta = read_table(out)
        assert meta["rigid_markers"] == labels[:6] and meta["head_frame"] == str(hfj)
        assert meta["rigid_from"] == "least-moving markers" and meta["rigid_dropped"] == []
        neutral.append(_neutral_pose(frame_to_markers(df, labels)))
    assert np.linalg.norm(neutral[0] - neutral[1], axis=1).max() < 0.3
    # One take alone, without the JSON, still works and says so.
    out = tmp_path / "alone.parquet"
    assert main(["stabilise", str(paths[0]), "--marker-map", str(mmap), "--out", str(out)]) == 0
    assert read_table(out)[1]["head_frame"] == "this take"


def test_cli_stabilise_drops_non_rigid_head_markers_and_records_them(rng, tmp_path, capsys):
    paths, mmap = _write_study(tmp_path, [_head_take(rng), _head_take(rng)], LABELS, ROLES)
    out = tmp_path / "st.parquet"
    assert main(["stabilise", str(paths[0]), "--marker-map", str(mmap), "--out", str(out)]) == 0
    assert "head marker temple is not rigid" in capsys.readouterr().err
    _, meta = read_table(out)
    assert meta["rigid_markers"] == HEAD_LABELS[:5] and meta["rigid_dropped"] == ["temple"]
    assert meta["rigid_spread_mm"]["temple"] > 3.0 and meta["rigid_residual_mm_median"] < 0.15


@pytest.mark.parametrize(("text", "problem"), [
    ("{not json", "not JSON"),
    ('{"rigid_markers": ["a"]}', "not a head-frame JSON"),
])
def test_cli_stabilise_refuses_a_bad_head_frame(rng, tmp_path, capsys, text, problem):
    paths, mmap = _write_study(tmp_path, [_head_take(rng), _head_take(rng)], LABELS, ROLES)
    bad = tmp_path / "hf.json"
    bad.write_text(text)
    assert main(["stabilise", str(paths[0]), "--marker-map", str(mmap), "--head-frame",
                 str(bad), "--out", str(tmp_path / "x.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and problem in err[0]


def test_nanpercentiles_equals_numpy(rng):
    from lsfcorpus.synthesis.stabilise import nanpercentiles

    x = rng.normal(size=(301, 7, 5))
    x[rng.random(x.shape) < 0.3] = np.nan
    x[:, 0, 0] = np.nan  # an all-NaN column
    x[:-1, 1, 1] = np.nan  # a single value
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        ref = np.nanpercentile(x, [5, 25, 50, 95], axis=0)
    np.testing.assert_allclose(nanpercentiles(x, [5, 25, 50, 95]), ref, rtol=1e-12,
                               equal_nan=True)
