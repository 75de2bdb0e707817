"""OBJ reading/writing and blendshape rigs (synthetic folders and the ICT rig)."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

import lsfcorpus.io.rig as rig_module
from lsfcorpus.errors import InputError
from lsfcorpus.io.rig import Rig, default_cache_dir, load_rig, read_obj, write_obj

ICT = "data/ict-facekit"
ICT_NEUTRAL = "generic_neutral_mesh.obj"

QUAD_OBJ = """# a unit square made of one quad and a triangle with every index form
mtllib x.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vn 0 0 1
o square
usemtl skin
f 1/1/1 2/2/1 3/3/1 4/1/1
f -4//1 -2//1 -1//1
v 2 2 2 1.0
f 5/3 1/1 2/2
"""


def test_read_obj_forms_negative_indices_and_fans(tmp_path):
    path = tmp_path / "q.obj"
    path.write_text(QUAD_OBJ)
    v, f = read_obj(path)
    np.testing.assert_array_equal(v, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 2, 2]])
    assert v.dtype == np.float64 and f.dtype == np.int64
    # quad fan: (0,1,2), (0,2,3); negative: -4,-2,-1 of 4 vertices -> 0, 2, 3; then 4, 0, 1
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3], [0, 2, 3], [4, 0, 1]])


def test_read_obj_fan_of_a_pentagon(tmp_path):
    path = tmp_path / "p.obj"
    path.write_text("".join(f"v {i} 0 0\n" for i in range(5)) + "f 1 2 3 4 5\n")
    _, f = read_obj(path)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])


def test_obj_round_trip(tmp_path, rng):
    v = rng.normal(size=(50, 3))
    f = rng.integers(0, 50, size=(70, 3))
    path = tmp_path / "m.obj"
    write_obj(path, v, f)
    v2, f2 = read_obj(path)
    np.testing.assert_allclose(v2, v, rtol=1e-8)
    np.testing.assert_array_equal(f2, f)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("# nothing\nvt 0 0\n", "no vertices"),
        ("", "no vertices"),
        ("v 1 2\n", "bad 'v' line"),
        ("v 1 x 3\n", "bad 'v' line"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "outside 1..3"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "index 0"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "at least 3"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 a 2\n", "non-integer"),
        ("v 0 0 nan\n", "non-finite"),
    ],
)
def test_read_obj_errors(tmp_path, text, match):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        read_obj(path)


def test_negative_index_is_relative_to_the_face_line(tmp_path):
    # -1 in the first face is vertex 3 (the last defined so far), not vertex 4.
    path = tmp_path / "r.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nf -4 -3 -1\n")
    _, f = read_obj(path)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 1, 3]])


# ---- rigs -------------------------------------------------------------------------------

def _make_rig(folder, rng, names=("smile", "blink", "Jaw"), n=12, neutral="neutral.obj"):
    folder.mkdir(parents=True, exist_ok=True)
    base = rng.normal(size=(n, 3))
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    write_obj(folder / neutral, base, faces)
    shapes = {}
    for name in names:
        delta = np.zeros((n, 3))
        delta[rng.integers(0, n, 3)] = rng.normal(size=(3, 3))
        shapes[name] = delta
        write_obj(folder / f"{name}.obj", base + delta, faces)
    return base, faces, shapes


def test_load_rig_units_sorting_and_deltas(tmp_path, rng):
    base, faces, shapes = _make_rig(tmp_path / "rig", rng)
    (tmp_path / "rig" / "sub").mkdir()
    write_obj(tmp_path / "rig" / "sub" / "ignored.obj", base, faces)  # not top-level
    (tmp_path / "rig" / "notes.txt").write_text("not a mesh")
    rig = load_rig(tmp_path / "rig", units="cm")
    assert isinstance(rig, Rig)
    assert rig.shape_names == ("Jaw", "blink", "smile")  # sorted by name
    assert rig.units == "cm" and rig.path == str(tmp_path / "rig")
    np.testing.assert_allclose(rig.neutral, base * 10.0, rtol=1e-8)
    for k, name in enumerate(rig.shape_names):
        np.testing.assert_allclose(rig.deltas[k], shapes[name] * 10.0, atol=1e-7)
    np.testing.assert_array_equal(rig.faces, faces)
    assert rig.n_vertices == 12 and rig.n_shapes == 3
    with pytest.raises(ValueError):
        rig.deltas[0, 0, 0] = 1.0
    for units, factor in (("mm", 1.0), ("m", 1000.0)):
        np.testing.assert_allclose(load_rig(tmp_path / "rig", units=units).neutral,
                                   base * factor, rtol=1e-8)


def test_load_rig_errors(tmp_path, rng):
    base, faces, _ = _make_rig(tmp_path / "rig", rng)
    with pytest.raises(InputError, match="'mm', 'cm' or 'm'"):
        load_rig(tmp_path / "rig", units="inch")
    with pytest.raises(InputError, match="rig folder not found"):
        load_rig(tmp_path / "nope")
    with pytest.raises(InputError, match=r"'face\.obj' not found"):
        load_rig(tmp_path / "rig", neutral="face.obj")

    write_obj(tmp_path / "rig" / "extra.obj", base[:-1], faces)
    with pytest.raises(InputError, match="11 vertices where the neutral") as exc:
        load_rig(tmp_path / "rig")
    assert exc.value.path.endswith("extra.obj")
    (tmp_path / "rig" / "extra.obj").write_text("# empty\n")
    with pytest.raises(InputError, match="no vertices"):
        load_rig(tmp_path / "rig")
    (tmp_path / "rig" / "extra.obj").unlink()

    lone = tmp_path / "lone"
    lone.mkdir()
    write_obj(lone / "neutral.obj", base, faces)
    with pytest.raises(InputError, match="no blendshape"):
        load_rig(lone)


@pytest.mark.parametrize("clash", ["SMILE.OBJ", "Neutral.obj", "smile.Obj"])
def test_load_rig_clashing_names(tmp_path, rng, clash):
    base, faces, _ = _make_rig(tmp_path / "rig", rng)
    target = tmp_path / "rig" / clash
    if target.exists():  # case-insensitive file system: nothing to test
        pytest.skip("case-insensitive file system")
    write_obj(target, base, faces)
    with pytest.raises(InputError, match="clash"):
        load_rig(tmp_path / "rig")


def test_rig_cache_reused_and_invalidated(tmp_path, rng):
    _make_rig(tmp_path / "rig", rng)
    cache = tmp_path / "cache"
    fresh = load_rig(tmp_path / "rig", cache_dir=cache)
    files = list(cache.glob("rig-*.npz"))
    assert len(files) == 1
    cached = load_rig(tmp_path / "rig", cache_dir=cache)
    np.testing.assert_array_equal(cached.deltas, fresh.deltas)
    np.testing.assert_array_equal(cached.neutral, fresh.neutral)
    np.testing.assert_array_equal(cached.faces, fresh.faces)
    assert cached.shape_names == fresh.shape_names
    # The cache is really used: poison it and the poisoned values come back (in a process
    # that has not read the rig yet: this one keeps what it read, test below).
    with np.load(files[0]) as z:
        data = dict(z)
    data["neutral"] = data["neutral"] + 1.0
    np.savez(files[0], **data)
    rig_module._MEMO.clear()
    np.testing.assert_allclose(load_rig(tmp_path / "rig", cache_dir=cache).neutral,
                               fresh.neutral + 1.0)
    # Other units -> other key; a touched file -> other key.
    load_rig(tmp_path / "rig", units="mm", cache_dir=cache)
    assert len(list(cache.glob("rig-*.npz"))) == 2
    shape = tmp_path / "rig" / "smile.obj"
    st = shape.stat()
    os.utime(shape, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    again = load_rig(tmp_path / "rig", cache_dir=cache)
    np.testing.assert_array_equal(again.neutral, fresh.neutral)
    assert len(list(cache.glob("rig-*.npz"))) == 3


def test_a_process_reads_an_unchanged_rig_once(tmp_path, rng):
    """A batch of stages (lsfcorpus batch) shares the rig it read; a changed file is re-read."""
    _make_rig(tmp_path / "rig", rng)
    first = load_rig(tmp_path / "rig")
    assert load_rig(tmp_path / "rig") is first
    assert load_rig(tmp_path / "rig", units="mm") is not first
    shape = tmp_path / "rig" / "smile.obj"
    shape.write_text(shape.read_text().replace("v ", "v 1", 1))
    again = load_rig(tmp_path / "rig")
    assert again is not first and not np.array_equal(again.deltas, first.deltas)
    assert not first.deltas.flags.writeable  # shared arrays cannot be changed by a stage


def test_the_default_cache_is_the_users_never_the_study(tmp_path, monkeypatch):
    monkeypatch.setenv("LSFCORPUS_CACHE", str(tmp_path / "mine"))
    assert default_cache_dir() == tmp_path / "mine"
    monkeypatch.delenv("LSFCORPUS_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "lsfcorpus"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "lsfcorpus"


def test_a_cache_folder_that_cannot_be_written_only_costs_time(tmp_path, rng):
    _make_rig(tmp_path / "rig", rng)
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")  # mkdir of the cache below it fails (ENOTDIR)
    rig = load_rig(tmp_path / "rig", cache_dir=blocked / "cache")
    np.testing.assert_array_equal(rig.neutral, load_rig(tmp_path / "rig").neutral)


def test_rig_cache_corrupt_file_is_rebuilt(tmp_path, rng):
    _make_rig(tmp_path / "rig", rng)
    cache = tmp_path / "cache"
    fresh = load_rig(tmp_path / "rig", cache_dir=cache)
    (f,) = cache.glob("rig-*.npz")
    f.write_bytes(b"garbage")
    np.testing.assert_array_equal(load_rig(tmp_path / "rig", cache_dir=cache).deltas,
                                  fresh.deltas)


def test_load_rig_never_writes_into_a_read_only_rig_folder(tmp_path, rng):
    _make_rig(tmp_path / "rig", rng)
    folder = tmp_path / "rig"
    before = sorted(p.name for p in folder.iterdir())
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        load_rig(folder, cache_dir=tmp_path / "cache")
        load_rig(folder, cache_dir=tmp_path / "cache")
    finally:
        folder.chmod(stat.S_IRWXU)
    assert sorted(p.name for p in folder.iterdir()) == before


# ---- the ICT rig ------------------------------------------------------------------------

@pytest.mark.shared
def test_ict_neutral_keeps_file_vertex_order(shared_dir):
    # No wall-clock assert: it failed beside a running workflow on 2 cores (issue 13 §8).
    v, f = read_obj(shared_dir / ICT / ICT_NEUTRAL)
    assert v.shape == (26_719, 3)
    assert f.min() == 0 and f.max() == 26_718
    with open(shared_dir / ICT / ICT_NEUTRAL) as fh:
        lines = fh.readlines()
    # first and last 'v' lines of the file, verbatim
    v_lines = [line for line in lines if line.startswith("v ")]
    np.testing.assert_allclose(v[0], [float(x) for x in v_lines[0].split()[1:4]])
    np.testing.assert_allclose(v[-1], [float(x) for x in v_lines[-1].split()[1:4]])
    # 26,384 polygons (README), each n-gon giving n - 2 triangles
    polygons = [line.split()[1:] for line in lines if line.startswith("f ")]
    assert len(polygons) == 26_384
    assert len(f) == sum(len(p) - 2 for p in polygons)


@pytest.mark.shared
def test_ict_rig(shared_dir, tmp_path):
    folder = shared_dir / ICT
    expected = json.loads((folder / "vertex_indices.json").read_text())
    landmarks = expected["idx_to_landmark_verts"]
    rig = load_rig(folder, neutral=ICT_NEUTRAL, units="cm", cache_dir=tmp_path / "cache")
    assert rig.neutral.shape == (26_719, 3)
    assert rig.deltas.shape == (53, 26_719, 3)
    assert sorted(rig.shape_names) == sorted(expected["expressions"])
    assert "identity000" not in rig.shape_names  # sub-folder, not a blendshape
    # mm: the head is ~25 cm wide
    width = rig.neutral[:, 0].max() - rig.neutral[:, 0].min()
    assert 200.0 < width < 300.0
    # jawOpen lowers the chin (Multi-PIE landmark 8) by centimetres, leaves the nose tip (30)
    jaw = rig.deltas[rig.shape_names.index("jawOpen")]
    assert jaw[landmarks[8], 1] < -10.0
    assert np.linalg.norm(jaw[landmarks[30]]) < 1.0
    # eyeBlink_L moves the +x side, eyeBlink_R the -x side
    for name, sign in (("eyeBlink_L", 1.0), ("eyeBlink_R", -1.0)):
        moved = np.linalg.norm(rig.deltas[rig.shape_names.index(name)], axis=1) > 1.0
        assert moved.sum() > 100
        assert np.all(sign * rig.neutral[moved, 0] > 0)

    cached = load_rig(folder, neutral=ICT_NEUTRAL, units="cm", cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(cached.deltas, rig.deltas)
    np.testing.assert_array_equal(cached.neutral, rig.neutral)
    np.testing.assert_array_equal(cached.faces, rig.faces)
    assert cached.shape_names == rig.shape_names
