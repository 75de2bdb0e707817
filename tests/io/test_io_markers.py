"""Markers, and the C3D (ezc3d), TRC and CSV readers and writers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.io.markers import (
    Markers,
    read_c3d,
    read_marker_csv,
    read_markers,
    read_trc,
    unit_factor,
    write_c3d,
    write_marker_csv,
    write_trc,
)


@pytest.fixture
def take(rng) -> Markers:
    pos = rng.normal(0.0, 100.0, size=(40, 5, 3))
    pos[3, 1] = np.nan
    pos[10:14, 4] = np.nan
    return Markers(pos, ("m1", "m2", "m3", "m4", "m5"), rate=200.0)


# ---- Markers ----------------------------------------------------------------------------

def test_markers_properties(take):
    assert take.n_frames == 40
    assert take.n_markers == 5
    np.testing.assert_allclose(take.time_s[:3], [0.0, 0.005, 0.01])
    assert take.time_s.shape == (40,)
    assert take.positions.dtype == np.float64


def test_markers_is_read_only_and_leaves_input_untouched(rng):
    pos = rng.normal(size=(3, 2, 3))
    m = Markers(pos, ("a", "b"), 100)
    with pytest.raises(ValueError):
        m.positions[0, 0, 0] = 1.0
    pos[0, 0, 0] = 5.0  # the caller's array stays writable
    assert pos.flags.writeable
    with pytest.raises(AttributeError):
        m.rate = 50.0  # type: ignore[misc]


def test_select_orders_and_reports_all_missing(take):
    sub = take.select(["m3", "m1"])
    assert sub.labels == ("m3", "m1")
    np.testing.assert_array_equal(sub.positions, take.positions[:, [2, 0]])
    with pytest.raises(InputError) as exc:
        take.select(["m1", "zz", "yy"])
    assert "'zz'" in str(exc.value) and "'yy'" in str(exc.value)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"positions": np.zeros((4, 2)), "labels": ("a", "b"), "rate": 1.0}, "positions"),
        ({"positions": np.zeros((4, 2, 3)), "labels": ("a",), "rate": 1.0}, "labels"),
        ({"positions": np.zeros((4, 2, 3)), "labels": ("a", "a"), "rate": 1.0}, "labels"),
        ({"positions": np.zeros((4, 2, 3)), "labels": ("a", "b"), "rate": 0.0}, "rate"),
        ({"positions": np.zeros((4, 2, 3)), "labels": ("a", "b"), "rate": np.nan}, "rate"),
    ],
)
def test_markers_validation(kwargs, field):
    with pytest.raises(InputError) as exc:
        Markers(**kwargs)
    assert exc.value.field == field


def test_unit_factor():
    assert unit_factor("mm", None, "u") == 1.0
    assert unit_factor("CM", None, "u") == 10.0
    assert unit_factor("meters", None, "u") == 1000.0
    with pytest.raises(InputError, match="'mm', 'cm' or 'm'"):
        unit_factor("inch", None, "u")


# ---- C3D (ezc3d) ------------------------------------------------------------------------

def test_c3d_round_trip(tmp_path, take):
    path = tmp_path / "take.c3d"
    write_c3d(path, take)
    back = read_c3d(path)
    assert back.labels == take.labels
    assert back.rate == pytest.approx(200.0)
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(take.positions))
    # float32 storage: relative precision 6e-8 of |x| <~ 500 mm
    np.testing.assert_allclose(back.positions, take.positions, atol=1e-4, equal_nan=True)
    assert back.path == str(path)


def test_c3d_units_converted_to_mm(tmp_path, c3d_builder, rng):
    pos = rng.normal(0.0, 1.0, size=(5, 2, 3))
    for units, factor in (("m", 1000.0), ("cm", 10.0), ("mm", 1.0)):
        path = tmp_path / f"u_{units}.c3d"
        path.write_bytes(c3d_builder(pos, ["a", "b"], 50.0, units=units))
        m = read_c3d(path)
        np.testing.assert_allclose(m.positions, pos * factor, rtol=1e-6)


def test_c3d_residual_invalid_zero_samples_are_nan(tmp_path, c3d_builder):
    pos = np.ones((4, 2, 3))
    pos[1, 0] = np.nan  # written as (0, 0, 0) with residual -1
    path = tmp_path / "z.c3d"
    path.write_bytes(c3d_builder(pos, ["a", "b"], 100.0))
    m = read_c3d(path)
    assert np.isnan(m.positions[1, 0]).all()
    assert np.isfinite(m.positions[[0, 2, 3], 0]).all()


def test_write_c3d_is_atomic_and_overwrites(tmp_path, take):
    path = tmp_path / "t.c3d"
    path.write_bytes(b"old")
    write_c3d(path, take)
    assert read_c3d(path).n_frames == 40
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.c3d"]


@pytest.mark.parametrize("cut", [0, 100, 700, 1600, -7])
def test_truncated_c3d_raises_input_error(tmp_path, take, cut):
    good = tmp_path / "good.c3d"
    write_c3d(good, take)
    data = good.read_bytes()
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(data[:cut] if cut >= 0 else data[:len(data) + cut - 2048])
    with pytest.raises(InputError):
        read_c3d(bad)


def test_c3d_not_a_c3d(tmp_path):
    path = tmp_path / "x.c3d"
    path.write_bytes(b"hello world" * 200)
    with pytest.raises(InputError, match="not a C3D"):
        read_c3d(path)


def test_c3d_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_c3d(tmp_path / "nope.c3d")


def test_c3d_without_points_or_frames(tmp_path, c3d_builder):
    path = tmp_path / "empty.c3d"
    path.write_bytes(c3d_builder(np.zeros((5, 0, 3)), [], 100.0))
    with pytest.raises(InputError, match="no 3D points"):
        read_c3d(path)
    path.write_bytes(c3d_builder(np.zeros((0, 2, 3)), ["a", "b"], 100.0))
    with pytest.raises(InputError, match="zero frames"):
        read_c3d(path)


@pytest.mark.parametrize("fill", [np.nan, np.inf])
def test_c3d_all_missing(tmp_path, c3d_builder, fill):
    pos = np.full((5, 2, 3), fill)
    path = tmp_path / "nan.c3d"
    data = c3d_builder(pos, ["a", "b"], 100.0)
    if np.isinf(fill):  # residual valid but coordinates infinite
        data = c3d_builder(np.ones((5, 2, 3)), ["a", "b"], 100.0)
        arr = bytearray(data)
        ones = np.float32(1.0).tobytes()
        arr[1024:] = bytes(arr[1024:]).replace(ones, np.float32(np.inf).tobytes())
        data = bytes(arr)
    path.write_bytes(data)
    with pytest.raises(InputError, match="every marker sample is missing"):
        read_c3d(path)


# ---- TRC --------------------------------------------------------------------------------

def test_trc_round_trip(tmp_path, take):
    path = tmp_path / "take.trc"
    write_trc(path, take)
    back = read_trc(path)
    assert back.labels == take.labels
    assert back.rate == 200.0
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(take.positions))
    np.testing.assert_allclose(back.positions, take.positions, atol=5e-7, equal_nan=True)


TRC_CM = (
    "PathFileType\t4\t(X/Y/Z)\tx.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
    "\tOrigNumFrames\n"
    "60.00\t60.00\t3\t2\tcm\t60.00\t1\t3\n"
    "Frame#\tTime\tnose\t\t\tchin\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
    "\n"
    "1\t0.000\t1.0\t2.0\t3.0\t4.0\t5.0\t6.0\n"
    "2\t0.017\t\t\t\t4.5\t5.5\t6.5\n"
    "3\t0.033\t1.2\t2.2\t3.2\t\t\t\n"
)


def test_trc_known_file_units_and_missing(tmp_path):
    path = tmp_path / "x.trc"
    path.write_text(TRC_CM)
    m = read_trc(path)
    assert m.labels == ("nose", "chin")
    assert m.rate == 60.0
    np.testing.assert_allclose(m.positions[0], [[10, 20, 30], [40, 50, 60]])
    assert np.isnan(m.positions[1, 0]).all()
    np.testing.assert_allclose(m.positions[1, 1], [45, 55, 65])
    assert np.isnan(m.positions[2, 1]).all()


def test_trc_ragged_row(tmp_path):
    path = tmp_path / "x.trc"
    path.write_text(TRC_CM.replace("2\t0.017\t\t\t\t4.5\t5.5\t6.5", "2\t0.017\t4.5\t5.5"))
    with pytest.raises(InputError, match="ragged row") as exc:
        read_trc(path)
    assert exc.value.field == "line 8"


def test_trc_too_many_fields(tmp_path):
    path = tmp_path / "x.trc"
    row = "3\t0.033\t1.2\t2.2\t3.2\t\t\t"
    path.write_text(TRC_CM.replace(row, "3\t0.033\t1\t2\t3\t4\t5\t6\t7"))
    with pytest.raises(InputError, match="ragged row"):
        read_trc(path)


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("60.00\t60.00\t3\t2\tcm", "60.00\t60.00\t4\t2\tcm", "NumFrames"),
        ("60.00\t60.00\t3\t2\tcm", "60.00\t60.00\t3\t3\tcm", "NumMarkers"),
        ("60.00\t60.00\t3\t2\tcm", "60.00\t60.00\t3\t2\tinch", "unknown length unit"),
        ("60.00\t60.00\t3\t2\tcm", "x\t60.00\t3\t2\tcm", "non-numeric"),
        ("1\t0.000\t1.0", "1\t0.000\tabc", "non-numeric"),
        ("DataRate\tCameraRate", "Rate\tCameraRate", "DataRate"),
    ],
)
def test_trc_bad_header_or_values(tmp_path, old, new, match):
    path = tmp_path / "x.trc"
    path.write_text(TRC_CM.replace(old, new))
    with pytest.raises(InputError, match=match):
        read_trc(path)


def test_trc_empty_and_short(tmp_path):
    path = tmp_path / "x.trc"
    path.write_text("")
    with pytest.raises(InputError):
        read_trc(path)
    path.write_text(TRC_CM.split("\n\n")[0] + "\n")
    with pytest.raises(InputError, match="no data rows"):
        read_trc(path)


# ---- CSV --------------------------------------------------------------------------------

def test_csv_round_trip_exact(tmp_path, take):
    path = tmp_path / "take.csv"
    write_marker_csv(path, take)
    back = read_marker_csv(path)
    assert back.labels == take.labels
    assert back.rate == 200.0
    np.testing.assert_array_equal(back.positions, take.positions)  # full precision


def test_csv_units_and_layout(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("time_s,a_x,a_y,a_z\n0.0,1,2,3\n0.1,,,\n0.2,1.5,2.5,3.5\n")
    m = read_marker_csv(path, units="m")
    assert m.rate == 10.0
    np.testing.assert_allclose(m.positions[0, 0], [1000, 2000, 3000])
    assert np.isnan(m.positions[1]).all()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("a_x,a_y,a_z\n1,2,3\n1,2,3\n", "time_s"),
        ("time_s,a_x,a_y\n0,1,2\n0.1,1,2\n", r"missing coordinate columns \['a_z'\]"),
        ("time_s,a_x,a_y,a_z,b\n0,1,2,3,4\n0.1,1,2,3,4\n", "neither time_s"),
        ("time_s,a_x,a_y,a_z\n0,1,2,3\n0.1,1,2,3\n0.3,1,2,3\n", "non-uniform time step"),
        ("time_s,a_x,a_y,a_z\n0,1,2,3\n", "cannot infer a frame rate"),
        ("time_s,a_x,a_y,a_z\n0,1,x,3\n0.1,1,2,3\n", "non-numeric"),
        ("time_s,a_x,a_y,a_z\n0.1,1,2,3\n0.0,1,2,3\n", "do not increase"),
        ("time_s\n0\n0.1\n", "no marker columns"),
        ("", "not a readable CSV"),
    ],
)
def test_csv_errors(tmp_path, text, match):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        read_marker_csv(path)


# ---- dispatch ---------------------------------------------------------------------------

def test_read_markers_dispatch(tmp_path, take):
    for suffix, writer in ((".c3d", write_c3d), (".TRC", write_trc), (".csv", write_marker_csv)):
        path = tmp_path / f"t{suffix}"
        writer(path, take)
        m = read_markers(path)
        assert m.labels == take.labels
        assert m.n_frames == take.n_frames
    df = pd.read_csv(tmp_path / "t.csv")
    df.iloc[:, 1:] /= 10.0  # the same take in cm
    df.to_csv(tmp_path / "cm.csv", index=False)
    m = read_markers(tmp_path / "cm.csv", csv_units="cm")
    np.testing.assert_allclose(m.positions, take.positions, equal_nan=True)
    with pytest.raises(InputError, match=r"\.c3d, \.trc or \.csv"):
        read_markers(tmp_path / "t.txt")
