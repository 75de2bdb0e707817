"""Property-based round trips of the marker formats, and fuzzing of the C3D and EAF readers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lsfcorpus.errors import InputError
from lsfcorpus.io import markers as markers_mod
from lsfcorpus.io.annotations import read_annotations, validate_segments, write_eaf
from lsfcorpus.io.c3dfallback import DEC
from lsfcorpus.io.markers import (
    Markers,
    read_c3d,
    read_marker_csv,
    read_trc,
    write_c3d,
    write_marker_csv,
    write_trc,
)

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])

LABEL = st.from_regex(r"[A-Za-z][A-Za-z0-9_\-]{0,10}", fullmatch=True)


@st.composite
def takes(draw, min_frames: int = 1) -> Markers:
    n_frames = draw(st.integers(min_frames, 25))
    n_markers = draw(st.integers(1, 5))
    labels = draw(st.lists(LABEL, min_size=n_markers, max_size=n_markers, unique=True))
    pos = draw(arrays(np.float64, (n_frames, n_markers, 3),
                      elements=st.floats(-3000.0, 3000.0, allow_nan=False, width=64)))
    missing = draw(arrays(np.bool_, (n_frames, n_markers)))
    missing[0, 0] = False  # at least one sample
    pos[missing] = np.nan
    rate = draw(st.sampled_from([24.0, 29.97, 50.0, 60.0, 100.0, 119.88, 200.0, 1000.0]))
    return Markers(pos, tuple(labels), rate)


def _check_round_trip(back: Markers, m: Markers, atol: float, rtol: float) -> None:
    assert back.labels == m.labels
    assert back.rate == pytest.approx(m.rate, rel=rtol)
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(m.positions))
    np.testing.assert_allclose(back.positions, m.positions, atol=atol, equal_nan=True)


@SETTINGS
@given(m=takes())
def test_c3d_round_trip_property(tmp_path_factory, m):
    path = tmp_path_factory.mktemp("c3d") / "t.c3d"
    write_c3d(path, m)
    # float32 storage: |x| <= 3000 mm -> spacing <= 2.4e-4 mm
    _check_round_trip(read_c3d(path), m, atol=2.5e-4, rtol=1e-7)


@SETTINGS
@given(m=takes())
def test_trc_round_trip_property(tmp_path_factory, m):
    path = tmp_path_factory.mktemp("trc") / "t.trc"
    write_trc(path, m)
    _check_round_trip(read_trc(path), m, atol=5.1e-7, rtol=1e-9)  # 6 decimals


@SETTINGS
@given(m=takes(min_frames=2))
def test_csv_round_trip_property(tmp_path_factory, m):
    path = tmp_path_factory.mktemp("csv") / "t.csv"
    write_marker_csv(path, m)
    _check_round_trip(read_marker_csv(path), m, atol=0.0, rtol=1e-9)


@SETTINGS
@given(m=takes(), scale=st.sampled_from([0.01, 0.1, 1.0]), dec=st.booleans())
def test_int_c3d_round_trip_property(tmp_path_factory, c3d_builder, m, scale, dec):
    """Scaled-integer files: error at most half a quantum; both readers agree when ezc3d reads."""
    pos = np.clip(m.positions, -30000 * scale, 30000 * scale)
    path = tmp_path_factory.mktemp("int") / "t.c3d"
    path.write_bytes(c3d_builder(pos, m.labels, m.rate, scale=scale,
                               processor=DEC if dec else 84))
    back = read_c3d(path)
    assert back.labels == m.labels
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(pos))
    np.testing.assert_allclose(back.positions, pos, atol=scale / 2 * (1 + 1e-6), equal_nan=True)


def test_read_c3d_decodes_every_file_itself_and_agrees_with_ezc3d(tmp_path, monkeypatch, rng,
                                                                   c3d_builder):
    """ezc3d never sees a file (it crashes or hangs on some legal and corrupt ones, and is 12x
    slower); the numpy reader gives regular files exactly what ezc3d gives."""
    calls = []
    real = markers_mod._read_c3d_ezc3d
    monkeypatch.setattr(markers_mod, "_read_c3d_ezc3d", lambda path: calls.append(path))
    m = Markers(rng.normal(size=(5, 2, 3)), ("a", "b"), 100.0)
    write_c3d(tmp_path / "ez.c3d", m)
    (tmp_path / "dec.c3d").write_bytes(c3d_builder(m.positions, m.labels, 100.0, processor=DEC))
    (tmp_path / "vendor.c3d").write_bytes(c3d_builder(m.positions, m.labels, 100.0,
                                                    desc_bytes=False))
    for name in ("ez.c3d", "dec.c3d", "vendor.c3d"):
        ours = read_c3d(tmp_path / name)
        np.testing.assert_allclose(ours.positions, m.positions, rtol=1e-6)
        if name != "vendor.c3d":  # ezc3d refuses the vendor layout
            theirs = real(tmp_path / name)
            np.testing.assert_array_equal(ours.positions, theirs.positions)
            assert (ours.labels, ours.rate) == (theirs.labels, theirs.rate)
    assert calls == []


# ---- fuzzing ----------------------------------------------------------------------------

def _corrupt(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    kind = rng.integers(3)
    if kind == 0:  # flip 1-8 bits
        for _ in range(int(rng.integers(1, 9))):
            j = int(rng.integers(len(b)))
            b[j] ^= 1 << int(rng.integers(8))
    elif kind == 1:  # truncate
        b = b[: int(rng.integers(len(b)))]
    else:  # insert random bytes
        j = int(rng.integers(len(b) + 1))
        b[j:j] = rng.bytes(int(rng.integers(1, 65)))
    return bytes(b)


@pytest.mark.timeout(120)
def test_fuzz_c3d(tmp_path, rng, c3d_builder):
    """Corrupt files give InputError or a well-formed read, never another error or a hang."""
    pos = rng.normal(0, 100, (20, 3, 3))
    pos[2, 1] = np.nan
    labels = ("a", "b", "c")
    write_c3d(tmp_path / "ez.c3d", Markers(pos, labels, 100.0))
    bases = [
        (tmp_path / "ez.c3d").read_bytes(),
        c3d_builder(pos, labels, 100.0, processor=DEC, scale=0.1,
                  analog=rng.normal(0, 10, (40, 2)), analog_per_frame=2),
        c3d_builder(pos, labels, 100.0, analog_group=False, desc_bytes=False),
        c3d_builder(pos, labels, 100.0, processor=86),
    ]
    path = tmp_path / "fuzz.c3d"
    outcomes = {"ok": 0, "InputError": 0}
    for i in range(400):
        path.write_bytes(_corrupt(bases[i % len(bases)], rng))
        try:
            m = read_c3d(path)
        except InputError:
            outcomes["InputError"] += 1
            continue
        outcomes["ok"] += 1
        assert m.positions.ndim == 3 and m.positions.shape[2] == 3
        assert m.positions.shape[1] == len(m.labels) > 0 and m.n_frames > 0
        assert not np.isinf(m.positions).any()
        assert np.isfinite(m.positions).any()
        assert m.rate > 0
    assert outcomes["ok"] > 50 and outcomes["InputError"] > 50, outcomes


@pytest.mark.timeout(120)
def test_fuzz_eaf(tmp_path, rng):
    segs = pd.DataFrame({"start_s": [0.0, 1.0, 2.5], "end_s": [1.0, 2.0, 3.0],
                         "label": ["neutral", "joy", "anger"]})
    good = tmp_path / "good.eaf"
    write_eaf(good, {"emotion": segs}, vocabularies={"emotion": ["neutral", "joy", "anger"]})
    base = good.read_bytes()
    path = tmp_path / "fuzz.eaf"
    outcomes = {"ok": 0, "InputError": 0}
    for _ in range(300):
        path.write_bytes(_corrupt(base, rng))
        try:
            df = read_annotations(path)
        except InputError:
            outcomes["InputError"] += 1
            continue
        outcomes["ok"] += 1
        pd.testing.assert_frame_equal(validate_segments(df, path), df)  # sorted, valid
    assert outcomes["ok"] > 5 and outcomes["InputError"] > 100, outcomes
