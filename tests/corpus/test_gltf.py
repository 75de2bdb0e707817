"""glTF (.glb) export: structure, morph targets, animation, values, speed."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from lsfcorpus.corpus.gltf import write_glb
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
