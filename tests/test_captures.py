"""Discovery of actors and takes in a captures folder."""

from __future__ import annotations

import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.io.captures import discover_takes

EMOTIONS = ["joy", "anger"]


def _touch(path, text="x"):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_discovers_types_emotions_and_annotations(tmp_path):
    root = tmp_path / "captures"
    _touch(root / "bob" / "IE_joy.c3d")
    _touch(root / "bob" / "IE_joy.eaf")
    _touch(root / "bob" / "SE_anger.trc")
    _touch(root / "bob" / "SE_anger.csv", "start_s,end_s,label\n0,1,neutral\n")
    _touch(root / "bob" / "reading.csv", "time_s,a_x,a_y,a_z\n0,1,2,3\n")
    _touch(root / "bob" / "reading.labels.csv", "start_s,end_s,label\n")
    _touch(root / "bob" / "marker_map.csv", "marker,vertex,role\n")
    _touch(root / "bob" / "IE_joy.truth.parquet")
    _touch(root / "alice" / "IE_fear.c3d")  # fear is not a configured emotion: an "other" take
    takes = discover_takes(root, EMOTIONS)
    got = [
        (t.actor, t.take, t.take_type, t.emotion, t.annotation and t.annotation.name) for t in takes
    ]
    assert got == [
        ("alice", "IE_fear", "other", None, None),
        ("bob", "IE_joy", "IE", "joy", "IE_joy.eaf"),
        ("bob", "SE_anger", "SE", "anger", "SE_anger.csv"),
        ("bob", "reading", "other", None, "reading.labels.csv"),
    ]


def test_duplicate_stems_and_empty_folders_are_errors(tmp_path):
    root = tmp_path / "captures"
    with pytest.raises(InputError, match="folder not found"):
        discover_takes(root, EMOTIONS)
    (root / "bob").mkdir(parents=True)
    with pytest.raises(InputError, match="no actor folder"):
        discover_takes(root, EMOTIONS)
    _touch(root / "bob" / "IE_joy.c3d")
    _touch(root / "bob" / "IE_joy.trc")
    with pytest.raises(InputError, match="share the stem"):
        discover_takes(root, EMOTIONS)
