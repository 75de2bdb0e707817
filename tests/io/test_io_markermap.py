"""Marker maps: reading, writing, subsets and checks against a capture and a rig."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.io.markermap import (
    MarkerMap,
    check_marker_map,
    read_marker_map,
    write_marker_map,
)

CSV = "marker,vertex,role\nroot-1,9500,head\nlip_top,120,face\nchin,966,face\nroot-2,9600,head\n"


@pytest.fixture
def mm(tmp_path) -> MarkerMap:
    path = tmp_path / "map.csv"
    path.write_text(CSV)
    return read_marker_map(path)


def test_read(mm, tmp_path):
    assert mm.markers == ("root-1", "lip_top", "chin", "root-2")
    assert mm.vertices.dtype == np.int64
    np.testing.assert_array_equal(mm.vertices, [9500, 120, 966, 9600])
    assert mm.roles == ("head", "face", "face", "head")
    assert mm.path == str(tmp_path / "map.csv")
    assert len(mm) == 4


def test_subsets_and_indices(mm):
    assert mm.face().markers == ("lip_top", "chin")
    np.testing.assert_array_equal(mm.face().vertices, [120, 966])
    assert mm.head().markers == ("root-1", "root-2")
    labels = ["chin", "x", "root-2", "lip_top", "root-1"]
    np.testing.assert_array_equal(mm.indices_in(labels), [4, 3, 0, 2])
    np.testing.assert_array_equal(mm.face().indices_in(labels), [3, 0])
    with pytest.raises(InputError) as exc:
        mm.indices_in(["chin"])
    assert all(name in str(exc.value) for name in ("root-1", "lip_top", "root-2"))


def test_round_trip(mm, tmp_path):
    out = tmp_path / "out.csv"
    write_marker_map(out, mm)
    back = read_marker_map(out)
    assert back.markers == mm.markers and back.roles == mm.roles
    np.testing.assert_array_equal(back.vertices, mm.vertices)


def test_read_tolerates_blanks_and_case(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("Marker, Vertex, Role\n a , 3 , FACE\n")
    m = read_marker_map(path)
    assert m.markers == ("a",) and m.roles == ("face",)
    np.testing.assert_array_equal(m.vertices, [3])


def test_read_ignores_the_extra_columns_map_markers_writes(tmp_path):
    """map-markers adds distance_mm and rigid_spread_mm (empty for face markers)."""
    path = tmp_path / "m.csv"
    path.write_text("marker,vertex,role,distance_mm,rigid_spread_mm\n"
                    "root-1,10746,head,54.429,1.567\nroot-5,748,head,4.580,4.553\n"
                    "lip,120,face,0.812,\n")
    m = read_marker_map(path)
    assert m.markers == ("root-1", "root-5", "lip") and m.roles == ("head", "head", "face")
    np.testing.assert_array_equal(m.vertices, [10746, 748, 120])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("marker,vertex\na,1\n", r"missing columns \['role'\]"),
        ("marker,vertex,role\na,1.5,face\n", "line 2: '1.5' is not an integer"),
        ("marker,vertex,role\na,x,face\n", "not an integer"),
        ("marker,vertex,role\na,,face\n", "empty value on line 2"),
        ("marker,vertex,role\na,1,face\na,2,face\n", r"duplicate markers \['a'\]"),
        ("marker,vertex,role\na,1,face\nb,2,jaw\n", r"unknown roles \['jaw'\]"),
        ("marker,vertex,role\na,1,head\n", "no marker has role 'face'"),
        ("", "not a readable CSV"),
    ],
)
def test_read_errors(tmp_path, text, match):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=match) as exc:
        read_marker_map(path)
    assert exc.value.path == str(path)


def test_read_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_marker_map(tmp_path / "none.csv")


def test_check_marker_map(mm):
    labels = ["root-1", "root-2", "lip_top", "chin", "extra"]
    check_marker_map(mm, labels, 26_719)  # passes
    with pytest.raises(InputError) as exc:
        check_marker_map(mm, ["root-1"], 26_719)
    msg = str(exc.value)
    assert "lip_top" in msg and "chin" in msg and "root-2" in msg  # all missing listed
    with pytest.raises(InputError, match=r"outside \[0, 9550\): \['root-2->9600'\]") as exc:
        check_marker_map(mm, labels, 9550)
    assert "chin" not in str(exc.value)
    bad = MarkerMap(("a", "b"), [1, -1], ("face", "face"))
    with pytest.raises(InputError, match="b->-1"):
        check_marker_map(bad, ["a", "b"], 10, path="given.csv")
    for markers, roles, match in (
        (("a", "a"), ("face", "face"), "duplicate"),
        (("a", "b"), ("face", "nose"), "unknown roles"),
        (("a", "b"), ("head", "head"), "no marker has role 'face'"),
    ):
        with pytest.raises(InputError, match=match) as exc:
            check_marker_map(MarkerMap(markers, [1, 2], roles), ["a", "b"], 10, "p.csv")
        assert exc.value.path == "p.csv"


def test_markermap_construction_checks():
    with pytest.raises(InputError):
        MarkerMap(("a", "b"), [1], ("face", "face"))
    with pytest.raises(InputError, match="integers"):
        MarkerMap(("a",), [1.5], ("face",))
    m = MarkerMap(("a",), [2.0], ("face",))
    assert m.vertices.dtype == np.int64
