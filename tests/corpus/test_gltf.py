"""glTF (.glb) and ARKit CSV export: structure, morph targets, animation, values, speed."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pygltflib
import pytest

from lsfcorpus.corpus.gltf import (
    ARKIT_SHAPES,
    arkit_columns,
    hold_last_valid,
    live_link_name,
    write_arkit_csv,
    write_glb,
)
from lsfcorpus.demo.rig import build_demo_rig

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared"
ICT = SHARED / "data" / "ict-facekit"

_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
           5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# --------------------------------------------------------------------------------------
# A small independent GLB reader and checker
# --------------------------------------------------------------------------------------

def _glb(path: Path) -> tuple[dict, bytes]:
    """The JSON and BIN chunks of a .glb, checking the container layout."""
    data = path.read_bytes()
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert (magic, version, length) == (b"glTF", 2, len(data))
    jlen, jtype = struct.unpack("<II", data[12:20])
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    js = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack("<II", data[20 + jlen:28 + jlen])
    assert btype == 0x004E4942 and blen % 4 == 0
    assert 28 + jlen + blen == len(data)
    return js, data[28 + jlen:]


def _view(js: dict, blob: bytes, view: int, offset: int, dtype, count: int) -> np.ndarray:
    bv = js["bufferViews"][view]
    start = bv.get("byteOffset", 0) + offset
    assert start % np.dtype(dtype).itemsize == 0
    assert offset + count * np.dtype(dtype).itemsize <= bv["byteLength"]
    return np.frombuffer(blob, dtype=np.dtype(dtype).newbyteorder("<"), count=count,
                         offset=start)


def _accessor(js: dict, blob: bytes, i: int) -> np.ndarray:
    a = js["accessors"][i]
    dtype, k = _DTYPES[a["componentType"]], _NCOMP[a["type"]]
    if "bufferView" in a:
        out = _view(js, blob, a["bufferView"], a.get("byteOffset", 0), dtype, a["count"] * k)
        out = out.reshape(a["count"], k).copy()
    else:
        assert "byteOffset" not in a  # spec: no byteOffset without a bufferView
        out = np.zeros((a["count"], k), dtype=dtype)
    if "sparse" in a:
        sp = a["sparse"]
        idx = _view(js, blob, sp["indices"]["bufferView"], sp["indices"].get("byteOffset", 0),
                    _DTYPES[sp["indices"]["componentType"]], sp["count"])
        assert (np.diff(idx.astype(np.int64)) > 0).all() and idx.max() < a["count"]
        val = _view(js, blob, sp["values"]["bufferView"], sp["values"].get("byteOffset", 0),
                    dtype, sp["count"] * k)
        out[idx] = val.reshape(sp["count"], k)
    return out


def _check_structure(js: dict, blob: bytes) -> None:
    """Buffer views inside the buffer and 4-byte aligned; min/max where the spec wants them."""
    (buf,) = js["buffers"]
    assert "uri" not in buf and buf["byteLength"] <= len(blob) < buf["byteLength"] + 4
    for bv in js["bufferViews"]:
        assert bv["buffer"] == 0 and bv.get("byteOffset", 0) % 4 == 0
        assert bv.get("byteOffset", 0) + bv["byteLength"] <= buf["byteLength"]
    for i in range(len(js["accessors"])):
        values = _accessor(js, blob, i)
        if values.dtype.kind == "f":
            assert np.isfinite(values).all()
    (mesh,) = js["meshes"]
    (prim,) = mesh["primitives"]
    n = js["accessors"][prim["attributes"]["POSITION"]]["count"]
    for attrs in [prim["attributes"], *prim["targets"]]:
        a = js["accessors"][attrs["POSITION"]]
        assert a["count"] == n and a["type"] == "VEC3" and a["componentType"] == 5126
        v = _accessor(js, blob, attrs["POSITION"])
        assert a["min"] == v.min(axis=0).tolist() and a["max"] == v.max(axis=0).tolist()
    idx = _accessor(js, blob, prim["indices"])
    assert idx.size % 3 == 0 and idx.max() < n
    nrm = _accessor(js, blob, prim["attributes"]["NORMAL"])
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    (anim,) = js["animations"]
    (ch,) = anim["channels"]
    (sam,) = anim["samplers"]
    assert ch["target"] == {"node": 0, "path": "weights"} and sam["interpolation"] == "LINEAR"
    t_acc = js["accessors"][sam["input"]]
    t = _accessor(js, blob, sam["input"]).ravel()
    assert t_acc["min"] == [float(t.min())] and t_acc["max"] == [float(t.max())]
    assert (np.diff(t) > 0).all()
    b = len(prim["targets"])
    assert js["accessors"][sam["output"]]["count"] == t.size * b
    assert len(mesh["weights"]) == b == len(mesh["extras"]["targetNames"])
    assert js["nodes"][0]["mesh"] == 0 and js["scenes"][js["scene"]]["nodes"] == [0]


def _weights(js: dict, blob: bytes) -> np.ndarray:
    sam = js["animations"][0]["samplers"][0]
    b = len(js["meshes"][0]["primitives"][0]["targets"])
    return _accessor(js, blob, sam["output"]).reshape(-1, b)


def _tiny():
    """A square pyramid (mm) with an unused vertex, three shapes: one vertex, all, none."""
    v = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [5, 5, 8], [50, 50, 50]],
                 dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    d = np.zeros((3, 6, 3))
    d[0, 4] = [0, 0, 2.5]  # the apex rises 2.5 mm
    d[1] = np.arange(18).reshape(6, 3) * 0.1
    w = np.array([[np.nan, 0.1, 0.2], [0.5, 0.25, 0.0], [0.5, np.nan, 1.0], [1.0, 0.75, 0.5]])
    return v, f, d, ["apexUp", "everything", "nothing"], w


# --------------------------------------------------------------------------------------
# glTF
# --------------------------------------------------------------------------------------

def test_tiny_mesh_values_round_trip(tmp_path):
    v, f, d, names, w = _tiny()
    path = tmp_path / "tiny.glb"
    info = write_glb(path, v, f, d, names, w, 50.0, name="pyramid")
    assert info["held_frames"] == 2 and info["sparse_targets"] == 2  # apexUp + all-zero
    g = pygltflib.GLTF2.load_binary(str(path))
    prim = g.meshes[0].primitives[0]
    assert len(prim.targets) == 3 and g.meshes[0].extras["targetNames"] == names
    sampler = g.animations[0].samplers[0]
    t_acc = g.accessors[sampler.input]
    assert t_acc.count == 4 and t_acc.max == [float(np.float32(3 / 50))]
    assert g.accessors[sampler.output].count == 12
    assert g.accessors[prim.attributes.POSITION].min is not None

    js, blob = _glb(path)
    _check_structure(js, blob)
    np.testing.assert_array_equal(_accessor(js, blob, js["meshes"][0]["primitives"][0]
                                            ["attributes"]["POSITION"]),
                                  (v / 1000).astype(np.float32))
    for j, tgt in enumerate(js["meshes"][0]["primitives"][0]["targets"]):
        np.testing.assert_array_equal(_accessor(js, blob, tgt["POSITION"]),
                                      (d[j] / 1000).astype(np.float32))
    held = np.array([[0, 0, 0], [0.5, 0.25, 0.0], [0.5, 0.25, 0.0], [1.0, 0.75, 0.5]])
    np.testing.assert_array_equal(_weights(js, blob), held.astype(np.float32))
    np.testing.assert_array_equal(_accessor(js, blob, js["meshes"][0]["primitives"][0]
                                            ["indices"]).reshape(-1, 3), f)
    nrm = _accessor(js, blob, js["meshes"][0]["primitives"][0]["attributes"]["NORMAL"])
    # base corner 0: two base triangles (0, 0, -100) and two sides (0, -80, 50), (-80, 0, 50)
    np.testing.assert_allclose(nrm[0], np.array([-80, -80, -100]) / np.sqrt(22_800), atol=1e-6)
    np.testing.assert_allclose(nrm[4], [0, 0, 1], atol=1e-6)  # apex: straight up
    np.testing.assert_allclose(nrm[5], [0, 0, 1])  # unused vertex: the fallback
    assert js["nodes"][0]["name"] == "pyramid" and js["animations"][0]["name"] == "pyramid"


def test_hold_last_valid():
    w = np.array([[np.nan, 1.0], [0.2, 0.3], [np.inf, 0.0], [np.nan, np.nan], [0.4, 0.5]])
    filled, n_bad = hold_last_valid(w)
    np.testing.assert_array_equal(filled, [[0, 0], [0.2, 0.3], [0.2, 0.3], [0.2, 0.3],
                                           [0.4, 0.5]])
    assert n_bad == 3 and np.isnan(w[0, 0])  # input untouched


def test_demo_rig_ten_thousand_frames(tmp_path):
    neutral, faces, deltas = build_demo_rig()  # cm
    names = list(deltas)
    d = np.stack([deltas[k] for k in names]) * 10.0
    rng = np.random.default_rng(7)
    w = rng.random((10_000, len(names)))
    w[100:110] = np.nan
    path = tmp_path / "demo.glb"
    write_glb(path, neutral * 10.0, faces, d, names, w, 200.0)  # no wall-clock assert
    g = pygltflib.GLTF2.load_binary(str(path))
    sampler = g.animations[0].samplers[0]
    assert len(g.meshes[0].primitives[0].targets) == len(names) == 45
    assert g.meshes[0].extras["targetNames"] == names
    assert g.accessors[sampler.input].count == 10_000
    assert g.accessors[sampler.input].max == [float(np.float32(9_999 / 200.0))]
    assert g.accessors[sampler.output].count == 10_000 * 45
    js, blob = _glb(path)
    _check_structure(js, blob)
    want = w.copy()
    want[100:110] = w[99]
    np.testing.assert_array_equal(_weights(js, blob), want.astype(np.float32))
    for j, tgt in enumerate(js["meshes"][0]["primitives"][0]["targets"]):
        np.testing.assert_array_equal(_accessor(js, blob, tgt["POSITION"]),
                                      (d[j] / 1000).astype(np.float32))
    # compact: with sparse targets the file minus the weights is under a quarter of the
    # dense (b, n, 3) float32 morph data
    assert path.stat().st_size - w.size * 4 < 0.25 * (45 * neutral.shape[0] * 12)


def test_same_bytes_twice(tmp_path):
    v, f, d, names, w = _tiny()
    write_glb(tmp_path / "a.glb", v, f, d, names, w, 50.0)
    write_glb(tmp_path / "b.glb", v, f, d, names, w, 50.0)
    assert (tmp_path / "a.glb").read_bytes() == (tmp_path / "b.glb").read_bytes()


def test_trimesh_reads_the_mesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    v, f, d, names, w = _tiny()
    write_glb(tmp_path / "t.glb", v, f, d, names, w, 50.0)
    (geom,) = trimesh.load(tmp_path / "t.glb", process=False).geometry.values()
    np.testing.assert_allclose(geom.vertices, v / 1000, rtol=1e-6)
    np.testing.assert_array_equal(geom.faces, f)


@pytest.mark.parametrize(("change", "match"), [
    ({"names": ["a", "b"]}, "2 shape names for 3 blendshapes"),
    ({"w": np.zeros((4, 2))}, r"weights must be \(n_frames, 3\)"),
    ({"w": np.zeros((0, 3))}, "at least one frame"),
    ({"f": np.array([[0, 1, 6]])}, "outside 0..5"),
    ({"d": np.zeros((3, 5, 3))}, r"deltas_mm must be \(n_shapes >= 1, 6, 3\)"),
    ({"rate": 0.0}, "positive frame rate"),
])
def test_rejects_inconsistent_input(tmp_path, change, match):
    v, f, d, names, w = _tiny()
    args = {"v": v, "f": f, "d": d, "names": names, "w": w, "rate": 50.0} | change
    with pytest.raises(ValueError, match=match):
        write_glb(tmp_path / "x.glb", args["v"], args["f"], args["d"], args["names"],
                  args["w"], args["rate"])
    assert not list(tmp_path.iterdir())


@pytest.mark.shared
@pytest.mark.skipif(not ICT.is_dir(), reason="needs ../shared (ICT FaceKit rig)")
def test_ict_rig(tmp_path):
    from lsfcorpus.io.rig import load_rig

    rig = load_rig(ICT, neutral="generic_neutral_mesh.obj", units="cm")
    w = np.random.default_rng(3).random((5, rig.n_shapes))
    path = tmp_path / "ict.glb"
    write_glb(path, rig.neutral, rig.faces, rig.deltas, rig.shape_names, w, 200.0, name="ict")
    js, blob = _glb(path)
    _check_structure(js, blob)
    targets = js["meshes"][0]["primitives"][0]["targets"]
    assert len(targets) == rig.n_shapes == 53
    assert js["meshes"][0]["extras"]["targetNames"] == list(rig.shape_names)
    for j in (0, rig.shape_names.index("jawOpen"), rig.n_shapes - 1):
        np.testing.assert_array_equal(_accessor(js, blob, targets[j]["POSITION"]),
                                      (rig.deltas[j] / 1000).astype(np.float32))
    np.testing.assert_array_equal(_weights(js, blob), w.astype(np.float32))


# --------------------------------------------------------------------------------------
# ARKit / Live Link Face CSV
# --------------------------------------------------------------------------------------

def test_live_link_names():
    assert live_link_name("browDown_L") == "BrowDownLeft"
    assert live_link_name("jawOpen") == "JawOpen"
    assert live_link_name("mouthSmile_L") == "MouthSmileLeft"
    assert live_link_name("eyeLookIn_R") == "EyeLookInRight"
    assert live_link_name("EyeBlinkLeft") == live_link_name("eyeBlinkLeft") == "EyeBlinkLeft"
    assert live_link_name("browInnerUp_L") is None  # ARKit's browInnerUp is one shape
    assert live_link_name("smirk") is None
    assert len(ARKIT_SHAPES) == len(set(ARKIT_SHAPES)) == 52


def test_csv_layout_and_values(tmp_path):
    names = ["mouthSmile_L", "browDown_L", "jawOpen", "browInnerUp_L", "browInnerUp_R", "smirk"]
    w = np.array([[0.1, 0.2, 0.3, 0.4, 0.6, 0.9],
                  [np.nan, 0.0, 0.0, 0.0, 0.0, 0.0],
                  [0.123456789, 1.0, -0.0000001, 0.2, 0.4, 0.5]])
    time_s = np.array([0.0, 1.005, 3661.5])
    header = write_arkit_csv(tmp_path / "take.csv", time_s, w, names, 200.0)
    assert header == ["Timecode", "BlendShapeCount", "JawOpen", "MouthSmileLeft",
                      "BrowDownLeft", "BrowInnerUp", "smirk"]
    text = (tmp_path / "take.csv").read_text()
    assert text.splitlines()[0] == ",".join(header)
    df = pd.read_csv(tmp_path / "take.csv", dtype={"Timecode": str})
    assert len(df) == 3
    assert df["Timecode"].tolist() == ["00:00:00:000.000", "00:00:01:001.000",
                                       "01:01:01:100.000"]
    assert (df["BlendShapeCount"] == 5).all()
    np.testing.assert_allclose(df["MouthSmileLeft"], [0.1, 0.1, 0.123457])  # NaN frame held
    np.testing.assert_allclose(df["BrowInnerUp"], [0.5, 0.5, 0.3])  # mean of both sides
    np.testing.assert_allclose(df["smirk"], [0.9, 0.9, 0.5])
    assert "-0.000000" not in text


def test_csv_timecode_subframes_and_two_digit_frames(tmp_path):
    write_arkit_csv(tmp_path / "t.csv", np.array([0.5, 0.51, 59.99]), np.zeros((3, 1)),
                    ["jawOpen"], 30.0)
    df = pd.read_csv(tmp_path / "t.csv", dtype={"Timecode": str})
    # 0.51 s at 30 Hz is frame 15.3 of second 0; 59.99 s is frame 29.7 of second 59
    assert df["Timecode"].tolist() == ["00:00:00:15.000", "00:00:00:15.300", "00:00:59:29.700"]


def test_csv_demo_rig_names_all_map():
    _, _, deltas = build_demo_rig()
    cols = arkit_columns(list(deltas))
    live = {a[0].upper() + a[1:] for a in ARKIT_SHAPES}
    assert all(c in live for c, _ in cols)
    assert len(cols) == 45 - 2  # browInnerUp and cheekPuff pairs become one column each
    assert sorted(i for _, idx in cols for i in idx) == list(range(45))


def test_csv_rejects_collisions_and_bad_times(tmp_path):
    with pytest.raises(ValueError, match="both map to the ARKit column 'JawOpen'"):
        write_arkit_csv(tmp_path / "x.csv", [0.0], np.zeros((1, 2)), ["jawOpen", "JawOpen"],
                        30.0)
    with pytest.raises(ValueError, match="non-negative"):
        write_arkit_csv(tmp_path / "x.csv", [-1.0], np.zeros((1, 1)), ["jawOpen"], 30.0)
    with pytest.raises(ValueError, match=r"time_s must be \(1,\)"):
        write_arkit_csv(tmp_path / "x.csv", [0.0, 1.0], np.zeros((1, 1)), ["jawOpen"], 30.0)
    assert not list(tmp_path.iterdir())
