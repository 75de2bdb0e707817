"""Live Link Face CSV export: the app's layout at 60 fps, shape mapping, head and eye
rotations, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from corpus_helpers import LLF_HEADER, read_live_link

from lsfcorpus.corpus.livelink import (
    ARKIT_SHAPES,
    arkit_columns,
    head_angles,
    live_link_frames,
    live_link_name,
    shape_values,
    write_arkit_csv,
)
from lsfcorpus.corpus.weights import hold_last_valid
from lsfcorpus.demo.rig import build_demo_rig


def test_live_link_names():
    assert live_link_name("browDown_L") == "BrowDownLeft"
    assert live_link_name("jawOpen") == "JawOpen"
    assert live_link_name("mouthSmile_L") == "MouthSmileLeft"
    assert live_link_name("eyeLookIn_R") == "EyeLookInRight"
    assert live_link_name("EyeBlinkLeft") == live_link_name("eyeBlinkLeft") == "EyeBlinkLeft"
    assert live_link_name("browInnerUp_L") is None  # ARKit's browInnerUp is one shape
    assert live_link_name("smirk") is None
    assert len(ARKIT_SHAPES) == len(set(ARKIT_SHAPES)) == 52


def test_csv_is_the_apps_layout_at_60_fps(tmp_path):
    _, _, deltas = build_demo_rig()
    names = list(deltas)
    rate, n = 200.0, 3341  # the take lasts 16.7 s: 200 Hz frame numbers made it 18.3 s
    rng = np.random.default_rng(4)
    w = rng.random((n, len(names))) * 1.4 - 0.2  # the solve can leave [0, 1] a little
    w[100:120] = np.nan
    time_s = np.arange(n) / rate
    info = write_arkit_csv(tmp_path / "take.csv", time_s, w, names, rate)
    header, sec, count, val = read_live_link(tmp_path / "take.csv")
    assert header == info["header"] == LLF_HEADER and len(header) == 63
    assert (count == 61).all() and val.shape[1] == 61
    np.testing.assert_allclose(np.diff(sec), 1 / 60, atol=1e-9)  # monotonic, exactly 60 fps
    assert sec[0] == 0.0 and abs(sec[-1] - time_s[-1]) < 1 / 60
    shapes = val[:, :52]
    assert shapes.min() >= 0.0 and shapes.max() <= 1.0
    assert info["missing"] == [c for c in LLF_HEADER[2:54] if c.startswith("EyeLook")] + [
        "TongueOut"]
    missing = [LLF_HEADER.index(c) - 2 for c in info["missing"]]
    assert (shapes[:, missing] == 0).all() and info["unmapped"] == []
    assert (val[:, 52:] == 0).all()  # no head given, no eyeLook shapes: rotations 0
    # resampled linearly from 200 Hz: row k is at k / 60 s
    jaw = np.clip(hold_last_valid(w)[0][:, names.index("jawOpen")], 0, 1)
    k = 7  # 7 / 60 s = frame 23.33 at 200 Hz
    want = jaw[23] + (jaw[24] - jaw[23]) * (k / 60 * rate - 23)
    assert abs(val[k, LLF_HEADER.index("JawOpen") - 2] - np.clip(want, 0, 1)) < 2e-6


def test_csv_split_shapes_take_the_max_and_extra_shapes_are_left_out(tmp_path):
    names = ["mouthSmile_L", "browInnerUp_L", "browInnerUp_R", "cheekPuff_R", "smirk"]
    w = np.array([[0.1, 0.8, 0.2, 0.3, 0.9], [0.2, 0.0, 0.6, 0.4, 0.9]])
    info = write_arkit_csv(tmp_path / "t.csv", [0.0, 1 / 60], w, names, 60.0)
    assert info["unmapped"] == ["smirk"] and "MouthSmileRight" in info["missing"]
    _, _, _, val = read_live_link(tmp_path / "t.csv")
    col = {c: val[:, i] for i, c in enumerate(LLF_HEADER[2:])}
    np.testing.assert_allclose(col["BrowInnerUp"], [0.8, 0.6])  # max of the two sides
    np.testing.assert_allclose(col["CheekPuff"], [0.3, 0.4])  # one side only: that side
    np.testing.assert_allclose(col["MouthSmileLeft"], [0.1, 0.2])
    assert dict(arkit_columns(names))["BrowInnerUp"] == [1, 2]


def test_csv_eye_rotations_from_the_eyelook_shapes(tmp_path):
    names = ["eyeLookOut_L", "eyeLookIn_L", "eyeLookDown_L", "eyeLookIn_R", "eyeLookUp_R"]
    w = np.array([[1.0, 0.0, 0.5, 1.0, 0.25]])
    write_arkit_csv(tmp_path / "e.csv", [0.0], w, names, 60.0)
    _, _, _, val = read_live_link(tmp_path / "e.csv")
    col = {c: val[0, i] for i, c in enumerate(LLF_HEADER[2:])}
    a = np.radians(30)
    # both eyes look towards the face's left (+yaw); the left eye also looks down (+pitch)
    assert col["LeftEyeYaw"] == pytest.approx(a, abs=1e-6)
    assert col["RightEyeYaw"] == pytest.approx(a, abs=1e-6)
    assert col["LeftEyePitch"] == pytest.approx(0.5 * a, abs=1e-6)
    assert col["RightEyePitch"] == pytest.approx(-0.25 * a, abs=1e-6)
    assert col["LeftEyeRoll"] == col["RightEyeRoll"] == 0.0


def test_head_angles_in_the_rig_axes():
    from scipy.spatial.transform import Rotation

    # known yaw/pitch/roll in rig axes, as pairs of opposite poses so the mean is the zero
    base = np.array([[0.3, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.1], [0.1, -0.1, 0.05]])
    ang = np.vstack([base, -base])
    G = Rotation.from_euler("YXZ", ang)  # Ry(yaw) Rx(pitch) Rz(roll)
    C = Rotation.from_euler("xyz", [20, -70, 130], degrees=True)  # head frame -> rig axes
    H = Rotation.from_euler("zyx", [10, 50, -30], degrees=True) * C.inv() * G * C  # in the lab
    R = H.inv()  # the stabilising rotation: lab -> head frame
    q = R.as_quat()
    q[2] = np.nan  # a failed fit
    out = head_angles(q, C.as_matrix())
    assert np.isnan(out[2]).all()
    ok = np.arange(len(ang)) != 2
    # the mean moves slightly without frame 2; the angles of the other frames stay close
    np.testing.assert_allclose(out[ok], ang[ok], atol=0.03)
    full = head_angles(R.as_quat(), C.as_matrix())
    np.testing.assert_allclose(full, ang, atol=2e-3)
    # yaw > 0 turns the face's front (+Z) towards its left (+X)
    front = G[0].apply([0.0, 0.0, 1.0])
    assert front[0] > 0 and full[0, 0] > 0


def test_csv_head_columns_resampled(tmp_path):
    head = np.column_stack([np.linspace(0, 0.5, 11), np.zeros(11), np.full(11, -0.1)])
    head[4] = np.nan  # held from frame 3
    write_arkit_csv(tmp_path / "h.csv", np.arange(11) / 30.0, np.zeros((11, 1)), ["jawOpen"],
                    30.0, head=head)
    _, sec, _, val = read_live_link(tmp_path / "h.csv")
    assert len(sec) == 21
    yaw = val[:, LLF_HEADER.index("HeadYaw") - 2]
    assert yaw[2] == pytest.approx(0.05) and yaw[3] == pytest.approx(0.075)
    assert yaw[8] == pytest.approx(0.15) and yaw[-1] == pytest.approx(0.5)  # frame 4 held
    assert (val[:, LLF_HEADER.index("HeadRoll") - 2] == -0.1).all()


def test_csv_demo_rig_names_all_map():
    _, _, deltas = build_demo_rig()
    cols = arkit_columns(list(deltas))
    assert [c for c, _ in cols] == LLF_HEADER[2:54]
    assert sorted(i for _, idx in cols for i in idx) == list(range(45))


def test_csv_rejects_collisions_and_bad_times(tmp_path):
    with pytest.raises(ValueError, match="both map to the ARKit column 'JawOpen'"):
        write_arkit_csv(tmp_path / "x.csv", [0.0], np.zeros((1, 2)), ["jawOpen", "JawOpen"],
                        30.0)
    with pytest.raises(ValueError, match="non-negative"):
        write_arkit_csv(tmp_path / "x.csv", [-1.0], np.zeros((1, 1)), ["jawOpen"], 30.0)
    with pytest.raises(ValueError, match=r"time_s must be \(1,\)"):
        write_arkit_csv(tmp_path / "x.csv", [0.0, 1.0], np.zeros((1, 1)), ["jawOpen"], 30.0)
    with pytest.raises(ValueError, match="increase"):
        write_arkit_csv(tmp_path / "x.csv", [1.0, 1.0], np.zeros((2, 1)), ["jawOpen"], 30.0)
    assert not list(tmp_path.iterdir())


def test_frames_cover_the_take_and_columns_take_the_max():
    # a take from 0.51 s to 1.0 s: the first 60 fps frame at or after it, the last at 1 s
    assert live_link_frames(np.array([0.51, 1.0])).tolist() == list(range(31, 61))
    assert live_link_frames(np.array([2.0])).tolist() == [120]
    w = np.array([[0.2, 0.7, 0.1], [0.9, 0.3, 0.4]])
    got = shape_values(w, [("A", [0, 1]), ("B", []), ("C", [2])])
    np.testing.assert_array_equal(got, [[0.7, 0.0, 0.1], [0.9, 0.0, 0.4]])
