"""What the fuzz suite broke (issue 13 §1-5): numbers beyond float64, a TRC with lost line
breaks, impossible C3D content, a slow C3D for ezc3d, huge vertex indices and huge labels.
Each is a clean :class:`InputError` with a capped one-line message."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.errors import FIELD_LIMIT, InputError, cap, parse_number
from lsfcorpus.io.annotations import read_annotations, write_annotation_csv, write_eaf
from lsfcorpus.io.c3dfallback import c3d_layout, read_c3d_parameters
from lsfcorpus.io.markermap import read_marker_map
from lsfcorpus.io.markers import Markers, read_c3d, read_marker_csv, read_trc, write_c3d, write_trc

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "faults"))
from faultkit import edit_c3d

SEG = pd.DataFrame({"start_s": [0.0, 0.5], "end_s": [0.4, 0.9], "label": ["joy", "anger"]})


@pytest.fixture
def take(rng) -> Markers:
    pos = rng.normal(0, 100, (200, 8, 3))
    return Markers(pos, tuple(f"m{i}" for i in range(8)), 100.0)


# ---- message fields are capped -------------------------------------------------------------

def test_cap_keeps_short_text_and_cuts_long_text_on_one_line():
    assert cap("line 4") == "line 4"
    long = "label-" + "W" * 5_000_000 + "-end"
    out = cap(long)
    assert len(out) <= FIELD_LIMIT and out.startswith("label-W") and out.endswith("W-end")
    assert "(5,000,010 characters)" in out
    assert cap("a\nb\rc\x00") == "a\\x0ab\\x0dc\\x00"


def test_a_5_mb_label_gives_a_short_one_line_message(tmp_path):
    path = tmp_path / "ann.csv"
    write_annotation_csv(path, SEG)
    path.write_text(path.read_text().replace("anger", "x\n" * 10 + "A" * 5_000_000))
    with pytest.raises(InputError) as exc:
        read_annotations(path, labels=["joy", "anger"])
    text = str(exc.value)
    assert "\n" not in text and len(text) < 5 * FIELD_LIMIT
    assert str(path) in text and "Fix: " in text


# ---- numbers beyond float64 ----------------------------------------------------------------

@pytest.mark.parametrize("text", ["inf", "-inf", "nan", "1e400", "1" + "0" * 400, "x", ""])
def test_parse_number_refuses_what_is_not_a_finite_number(text):
    with pytest.raises(InputError, match=r"non-(numeric|finite) value"):
        parse_number(text, "f.trc", "NumFrames", integer=True)


def test_parse_number_integer():
    assert parse_number("3341", None, "NumFrames", integer=True) == 3341
    with pytest.raises(InputError, match="not an integer"):
        parse_number("2.5", None, "NumMarkers", integer=True)


@pytest.mark.parametrize("key", ["NumFrames", "NumMarkers", "DataRate"])
@pytest.mark.parametrize("value", ["inf", "1e400", "nan"])
def test_trc_header_overflow_is_an_input_error(tmp_path, take, key, value):
    path = tmp_path / "x.trc"
    write_trc(path, take)
    lines = path.read_text().split("\n")
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    values[keys.index(key)] = value
    lines[2] = "\t".join(values)
    path.write_text("\n".join(lines))
    with pytest.raises(InputError) as exc:
        read_trc(path)
    assert exc.value.field == key and value in exc.value.problem


def test_eaf_time_value_of_400_digits_is_an_input_error(tmp_path):
    path = tmp_path / "x.eaf"
    write_eaf(path, {"emotion": SEG})
    text = path.read_text()
    path.write_text(text.replace('TIME_VALUE="900"', f'TIME_VALUE="1{"0" * 400}"'))
    assert path.read_text() != text
    with pytest.raises(InputError, match="time slot beyond any take") as exc:
        read_annotations(path)
    assert len(str(exc.value)) < 5 * FIELD_LIMIT


# ---- TRC: bounded and streaming ------------------------------------------------------------

def test_trc_with_joined_rows_fails_fast_in_little_memory(tmp_path):
    """A 3,341-frame, 59-marker TRC (~7 MB) with 100 rows joined: the old reader built a
    string array as wide as the longest row (5 GB); this one refuses the long row at once.
    Run in a child under a 1.5 GiB address-space limit."""
    rng = np.random.default_rng(2)
    take = Markers(rng.normal(0, 300, (3341, 59, 3)), tuple(f"m{i}" for i in range(59)), 100.0)
    path = tmp_path / "joined.trc"
    write_trc(path, take)
    lines = path.read_text().split("\n")
    lines[1000:1100] = ["".join(lines[1000:1100])]
    path.write_text("\n".join(lines))
    assert path.stat().st_size > 6_000_000
    code = (
        "import resource, sys\n"
        "resource.setrlimit(resource.RLIMIT_AS, (1536 << 20, 1536 << 20))\n"
        "from lsfcorpus.io.markers import read_trc\n"
        "from lsfcorpus.errors import InputError\n"
        "try:\n"
        f"    read_trc({str(path)!r})\n"
        "except InputError as exc:\n"
        "    print(exc)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "line 1001: row longer than" in proc.stdout, proc.stdout
    assert "lost line breaks" in proc.stdout


def test_trc_blank_and_whitespace_lines_and_crlf_are_read(tmp_path, take):
    path = tmp_path / "x.trc"
    write_trc(path, take)
    lines = path.read_text().split("\n")
    lines.insert(50, "   ")
    lines.insert(80, "")
    path.write_bytes("\r\n".join(lines).encode())
    back = read_trc(path)
    np.testing.assert_allclose(back.positions, take.positions, atol=5e-7)


# ---- C3D plausibility ----------------------------------------------------------------------

@pytest.mark.parametrize(("kind", "field", "text"), [
    ("c3d_rate_huge", "POINT:RATE", "outside 1-10,000 Hz"),
    ("c3d_rate_tiny", "POINT:RATE", "outside 1-10,000 Hz"),
    ("c3d_scale_huge", "data", "beyond ±10 m"),
    ("c3d_frames_disagree", "POINT:FRAMES", "header's first and last frame (1, 1) make 1"),
    ("c3d_points_disagree", "POINT:USED", "8 points, but the header says 2"),
])
def test_impossible_c3d_content_is_refused(tmp_path, take, kind, field, text):
    good = tmp_path / "good.c3d"
    write_c3d(good, take)
    bad = tmp_path / f"{kind}.c3d"
    bad.write_bytes(edit_c3d(good.read_bytes(), kind))
    with pytest.raises(InputError, match=text.replace("(", r"\(").replace(")", r"\)")) as exc:
        read_c3d(bad)
    assert exc.value.field == field


def test_point_scale_1e38_is_refused(tmp_path, take, c3d_builder):
    """Integer data with POINT:SCALE = 1e38 puts every coordinate beyond 10 m."""
    path = tmp_path / "int.c3d"
    data = bytearray(c3d_builder(take.positions[:20], take.labels, 100.0, scale=0.05))
    off = read_c3d_parameters(bytes(data)).locations[("POINT", "SCALE")][0]
    data[off:off + 4] = np.array([1e38], dtype="<f4").tobytes()
    data[12:16] = np.array([1e38], dtype="<f4").tobytes()
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="beyond ±10 m"):
        read_c3d(path)


@pytest.mark.shared
def test_facial_sing_is_still_read(shared_dir):
    m = read_c3d(shared_dir / "data/real-captures/Facial-Sing.c3d")
    assert m.positions.shape == (3000, 38, 3) and m.rate == 100.0


def test_analog_rate_2_31_goes_to_the_tolerant_reader(tmp_path, take):
    """ANALOG:RATE = 2^31 with no analog channel took ezc3d 10-14 s: such a file is not
    given to ezc3d; the tolerant reader reads the same points."""
    good = tmp_path / "good.c3d"
    write_c3d(good, take)
    bad = tmp_path / "analog.c3d"
    bad.write_bytes(edit_c3d(good.read_bytes(), "c3d_analog_rate"))
    assert c3d_layout(good.read_bytes()).strict_ok
    assert not c3d_layout(bad.read_bytes()).strict_ok
    np.testing.assert_array_equal(read_c3d(bad).positions, read_c3d(good).positions)


# ---- other readers ---------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["1e30", "inf", "-inf", str(2**63), "2147483648"])
def test_huge_vertex_is_not_a_valid_vertex_index(tmp_path, value):
    path = tmp_path / "map.csv"
    path.write_text(f"marker,vertex,role\na,12,head\nb,{value},face\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no pandas RuntimeWarning either
        with pytest.raises(InputError, match="not a valid vertex index") as exc:
            read_marker_map(path)
    assert "line 3" in str(exc.value) and "-9223372036854775808" not in str(exc.value)


def test_negative_vertex_is_refused_by_the_reader(tmp_path):
    path = tmp_path / "map.csv"
    path.write_text("marker,vertex,role\na,12,head\nb,-4,face\n")
    with pytest.raises(InputError, match=r"negative vertex indices: \['b->-4'\]"):
        read_marker_map(path)


def test_marker_csv_rate_above_10_khz_is_refused(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("time_s,a_x,a_y,a_z\n0,1,2,3\n0.00001,1,2,3\n0.00002,1,2,3\n")
    with pytest.raises(InputError, match="outside 1-10,000 Hz") as exc:
        read_marker_csv(path)
    assert exc.value.field == "time_s"


@pytest.mark.parametrize(("text", "problem"), [
    (b"seed: 1\n\xff\xfe", "not UTF-8"),
    (b"extra: " + b"[" * 1500 + b"]" * 1500 + b"\n", "nested too deeply"),
])
def test_config_that_is_not_text_or_too_deep(tmp_path, text, problem):
    from lsfcorpus.config import load_config

    path = tmp_path / "c.yaml"
    path.write_bytes(text)
    with pytest.raises(InputError, match=problem):
        load_config(path)
