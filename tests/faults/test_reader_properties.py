"""Property-based tests of the readers tests/io does not cover with hypothesis: annotations
(EAF, CSV) and marker maps round trip, and hand-edited text files (TRC, marker CSV, marker
map, annotation CSV) give a correct read or an InputError, nothing else.

tests/io holds the round trips of C3D, TRC and CSV marker files and the byte-corruption fuzz
of C3D and EAF.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lsfcorpus.errors import InputError
from lsfcorpus.io.annotations import read_annotations, write_annotation_csv, write_eaf
from lsfcorpus.io.markermap import MarkerMap, read_marker_map, write_marker_map
from lsfcorpus.io.markers import Markers, read_marker_csv, read_trc, write_marker_csv, write_trc

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow,
                                           HealthCheck.function_scoped_fixture])
LABELS = ["neutral", "joy", "anger", "surprise"]


@st.composite
def segments(draw) -> pd.DataFrame:
    """Sorted, non-overlapping segments on whole milliseconds (ELAN's resolution)."""
    n = draw(st.integers(0, 12))
    gaps = draw(st.lists(st.integers(0, 400), min_size=n, max_size=n))
    lengths = draw(st.lists(st.integers(1, 3000), min_size=n, max_size=n))
    start, t = [], 0
    for g, ln in zip(gaps, lengths, strict=True):
        t += g
        start.append(t)
        t += ln
    start_ms = np.array(start, dtype=np.int64)
    end_ms = start_ms + np.array(lengths, dtype=np.int64)
    labels = draw(st.lists(st.sampled_from(LABELS), min_size=n, max_size=n))
    return pd.DataFrame({"start_s": start_ms / 1000.0, "end_s": end_ms / 1000.0,
                         "label": pd.Series(labels, dtype=object)})


@SETTINGS
@given(seg=segments(), tier=st.sampled_from(["emotion", "Emotion 2", "émotion"]))
def test_eaf_round_trip(tmp_path, seg, tier):
    path = tmp_path / "t.eaf"
    write_eaf(path, {tier: seg}, vocabularies={tier: LABELS})
    back = read_annotations(path, tier=tier, labels=LABELS)
    pd.testing.assert_frame_equal(back, seg.reset_index(drop=True), check_dtype=False)


@SETTINGS
@given(seg=segments())
def test_annotation_csv_round_trip(tmp_path, seg):
    path = tmp_path / "t.labels.csv"
    write_annotation_csv(path, seg)
    back = read_annotations(path, labels=LABELS)
    pd.testing.assert_frame_equal(back, seg.reset_index(drop=True), check_dtype=False)


LABEL = st.from_regex(r"[A-Za-z][A-Za-z0-9_\-]{0,12}", fullmatch=True)


@SETTINGS
@given(data=st.data())
def test_marker_map_round_trip(tmp_path, data):
    n = data.draw(st.integers(1, 30))
    markers = data.draw(st.lists(LABEL, min_size=n, max_size=n, unique=True))
    vertices = data.draw(st.lists(st.integers(0, 30_000), min_size=n, max_size=n))
    roles = data.draw(st.lists(st.sampled_from(["face", "head"]), min_size=n, max_size=n))
    roles[0] = "face"
    mm = MarkerMap(tuple(markers), vertices, tuple(roles))
    path = tmp_path / "map.csv"
    write_marker_map(path, mm)
    back = read_marker_map(path)
    assert back.markers == mm.markers and back.roles == mm.roles
    np.testing.assert_array_equal(back.vertices, mm.vertices)


# ---- hand-edited text files ---------------------------------------------------------------

EDIT = st.one_of(
    st.tuples(st.just("drop_line"), st.integers(0, 10**6)),
    st.tuples(st.just("drop_field"), st.integers(0, 10**6), st.integers(0, 10**6)),
    st.tuples(st.just("set_field"), st.integers(0, 10**6), st.integers(0, 10**6),
              st.sampled_from(["", "nan", "inf", "-", "1e400", "x", "3,5", "\t", '"', "0"])),
    st.tuples(st.just("truncate"), st.integers(0, 10**6)),
    st.tuples(st.just("duplicate_line"), st.integers(0, 10**6)),
)


def _edit(text: str, edits, sep: str) -> str:
    lines = text.splitlines()
    for e in edits:
        if not lines:
            break
        i = e[1] % len(lines)
        if e[0] == "drop_line":
            del lines[i]
        elif e[0] == "duplicate_line":
            lines.insert(i, lines[i])
        elif e[0] == "truncate":
            joined = "\n".join(lines)
            lines = joined[: e[1] % (len(joined) + 1)].splitlines()
        else:
            fields = lines[i].split(sep)
            j = e[2] % len(fields)
            if e[0] == "drop_field":
                del fields[j]
            else:
                fields[j] = e[3]
            lines[i] = sep.join(fields)
    return "\n".join(lines) + "\n"


def _take() -> Markers:
    rng = np.random.default_rng(6)
    pos = rng.normal(0, 50, (6, 3, 3))
    pos[2, 1] = np.nan
    return Markers(pos, ("a", "b", "c"), 100.0)


def _check_markers(m: Markers) -> None:
    assert m.positions.ndim == 3 and m.positions.shape[2] == 3
    assert m.n_frames > 0 and m.n_markers == len(m.labels) > 0
    assert not np.isinf(m.positions).any() and np.isfinite(m.positions).any()
    assert np.isfinite(m.rate) and m.rate > 0


@pytest.mark.parametrize("fmt", ["trc", "csv"])
@SETTINGS
@given(edits=st.lists(EDIT, min_size=1, max_size=4))
def test_edited_marker_file_reads_or_refuses(tmp_path, fmt, edits):
    good = tmp_path / f"good.{fmt}"
    (write_trc if fmt == "trc" else write_marker_csv)(good, _take())
    path = tmp_path / f"edited.{fmt}"
    path.write_text(_edit(good.read_text(), edits, "\t" if fmt == "trc" else ","))
    try:
        m = read_trc(path) if fmt == "trc" else read_marker_csv(path)
    except InputError as exc:
        assert exc.path == str(path) and exc.fix
        return
    _check_markers(m)


@SETTINGS
@given(edits=st.lists(EDIT, min_size=1, max_size=4))
def test_edited_marker_map_reads_or_refuses(tmp_path, edits):
    good = tmp_path / "good.csv"
    write_marker_map(good, MarkerMap(("a", "b", "h1"), [3, 5, 7], ("face", "face", "head")))
    path = tmp_path / "edited.csv"
    path.write_text(_edit(good.read_text(), edits, ","))
    try:
        mm = read_marker_map(path)
    except InputError as exc:
        assert exc.path == str(path) and exc.fix
        return
    assert len(set(mm.markers)) == len(mm) and "face" in mm.roles
    assert set(mm.roles) <= {"face", "head"} and mm.vertices.dtype == np.int64


@SETTINGS
@given(seg=segments(), edits=st.lists(EDIT, min_size=1, max_size=4))
def test_edited_annotation_csv_reads_or_refuses(tmp_path, seg, edits):
    good = tmp_path / "good.labels.csv"
    write_annotation_csv(good, seg)
    path = tmp_path / "edited.labels.csv"
    path.write_text(_edit(good.read_text(), edits, ","))
    try:
        df = read_annotations(path, labels=LABELS)
    except InputError as exc:
        assert exc.path == str(path) and exc.fix
        return
    s, e = df["start_s"].to_numpy(), df["end_s"].to_numpy()
    assert (e > s).all() and (s[1:] >= e[:-1]).all() and (s >= 0).all()
    assert set(df["label"]) <= set(LABELS)
