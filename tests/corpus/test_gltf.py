"""glTF (.glb) and ARKit CSV export: structure, morph targets, animation, values, speed."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from corpus_helpers import LLF_HEADER, read_live_link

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


def test_morph_targets_carry_normal_deltas_and_a_material(tmp_path):
    from lsfcorpus.corpus.gltf import SKIN_RGBA
    from lsfcorpus.io.mesh import vertex_normals

    v, f, d, names, w = _tiny()
    write_glb(tmp_path / "n.glb", v, f, d, names, w, 50.0)
    js, blob = _glb(tmp_path / "n.glb")
    prim = js["meshes"][0]["primitives"][0]
    base = _accessor(js, blob, prim["attributes"]["NORMAL"])
    for j, tgt in enumerate(prim["targets"]):
        dn = _accessor(js, blob, tgt["NORMAL"])
        # the deformed shape's normals (neutral + delta) minus the neutral's, as glTF adds them
        np.testing.assert_allclose(base + dn, vertex_normals(v + d[j], f, isolated="+z"), atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(base + dn, axis=1), 1.0, atol=1e-6)
    apex = _accessor(js, blob, prim["targets"][0]["NORMAL"])
    assert np.abs(apex[[0, 1, 2, 3, 4]]).max() > 0.01  # raising the apex tilts the sides
    assert (_accessor(js, blob, prim["targets"][2]["NORMAL"]) == 0).all()  # "nothing"
    (mat,) = js["materials"]
    assert prim["material"] == 0
    pbr = mat["pbrMetallicRoughness"]
    assert pbr["baseColorFactor"] == list(SKIN_RGBA) and pbr["metallicFactor"] == 0.0


def _validator() -> tuple[list[str], dict] | None:
    """``node`` with the Khronos glTF validator (npm ``gltf-validator``), or None."""
    import os
    import shutil
    import subprocess

    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        return None
    root = subprocess.run([npm, "root", "-g"], capture_output=True, text=True).stdout.strip()
    env = dict(os.environ, NODE_PATH=root)
    probe = subprocess.run([node, "-e", "require('gltf-validator')"], env=env,
                           capture_output=True)
    return ([node, "-e", _VALIDATE_JS], env) if probe.returncode == 0 else None


_VALIDATE_JS = """
const v = require('gltf-validator');
const data = new Uint8Array(require('fs').readFileSync(process.argv[1]));
v.validateBytes(data, {maxIssues: 0}).then(r => console.log(JSON.stringify(r.issues)))
  .catch(e => { console.error(String(e)); process.exit(3); });
"""


@pytest.mark.skipif(_validator() is None, reason="needs node and npm's gltf-validator")
def test_khronos_validator_reports_no_issue(tmp_path):
    import subprocess

    cmd, env = _validator()
    neutral, faces, deltas = build_demo_rig()
    names = list(deltas)
    d = np.stack([deltas[k] for k in names]) * 10.0
    w = np.random.default_rng(2).random((40, len(names)))
    paths = [tmp_path / "demo.glb", tmp_path / "tiny.glb"]
    write_glb(paths[0], neutral * 10.0, faces, d, names, w, 200.0)
    v, f, dt, nt, wt = _tiny()
    write_glb(paths[1], v, f, dt, nt, wt, 50.0)
    for path in paths:
        proc = subprocess.run([*cmd, str(path)], env=env, capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 0, proc.stderr
        issues = json.loads(proc.stdout)
        assert (issues["numErrors"], issues["numWarnings"], issues["numInfos"],
                issues["numHints"]) == (0, 0, 0, 0), issues["messages"]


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

    from lsfcorpus.corpus.gltf import head_angles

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
