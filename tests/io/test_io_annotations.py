"""Annotations: EAF and CSV reading/writing, safety of XML parsing, frames <-> segments."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.io.annotations import (
    check_annotations,
    empty_segments,
    frames_to_segments,
    read_annotations,
    segments_to_frames,
    validate_segments,
    write_annotation_csv,
    write_eaf,
)

EMOTIONS = ["neutral", "joy", "surprise", "anger", "fear", "sadness", "disgust"]


def seg(rows) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=["start_s", "end_s", "label"])


@pytest.fixture
def emotion() -> pd.DataFrame:
    return seg([(0.0, 1.25, "neutral"), (1.25, 2.5, "joy"), (3.0, 4.001, "neutral")])


# ---- an EAF 3.0 conformance check written from the EAFv3.0.xsd rules ---------------------

_NCNAME = re.compile(r"^[A-Za-z_][\w.\-]*$")
_ROOT_ORDER = ["LICENSE", "HEADER", "TIME_ORDER", "TIER", "LINGUISTIC_TYPE", "LOCALE",
               "LANGUAGE", "CONSTRAINT", "CONTROLLED_VOCABULARY", "LEXICON_REF",
               "REF_LINK_SET", "EXTERNAL_REF"]
_DATETIME = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)?$")


def assert_valid_eaf30(path) -> ET.Element:
    """Structure, required attributes, ID uniqueness and key references of EAF 3.0."""
    root = ET.parse(path).getroot()
    assert root.tag == "ANNOTATION_DOCUMENT"
    assert root.get("VERSION") == "3.0"
    assert root.get("AUTHOR") is not None
    assert _DATETIME.match(root.get("DATE", "")), root.get("DATE")
    tags = [child.tag for child in root]
    assert tags.count("HEADER") == 1 and tags.count("TIME_ORDER") == 1
    assert set(tags) <= set(_ROOT_ORDER)
    ranks = [_ROOT_ORDER.index(t) for t in tags]
    assert ranks == sorted(ranks), f"elements out of order: {tags}"

    header = root.find("HEADER")
    htags = [c.tag for c in header]
    order = ["MEDIA_DESCRIPTOR", "LINKED_FILE_DESCRIPTOR", "PROPERTY"]
    assert [order.index(t) for t in htags] == sorted(order.index(t) for t in htags)
    assert header.get("TIME_UNITS", "milliseconds") in ("milliseconds", "NTSC-frames",
                                                       "PAL-frames")
    for md in header.findall("MEDIA_DESCRIPTOR"):
        assert md.get("MEDIA_URL") and md.get("MIME_TYPE")

    ids: list[str] = []  # every xsd:ID in the document must be unique and an NCName
    slots = {}
    for ts in root.find("TIME_ORDER"):
        assert ts.tag == "TIME_SLOT"
        ids.append(ts.get("TIME_SLOT_ID"))
        if ts.get("TIME_VALUE") is not None:
            assert int(ts.get("TIME_VALUE")) >= 0
        slots[ts.get("TIME_SLOT_ID")] = ts.get("TIME_VALUE")
    ling = {lt.get("LINGUISTIC_TYPE_ID"): lt for lt in root.findall("LINGUISTIC_TYPE")}
    assert len(ling) == len(root.findall("LINGUISTIC_TYPE"))
    for lt in ling.values():
        for flag in ("TIME_ALIGNABLE", "GRAPHIC_REFERENCES"):
            assert lt.get(flag, "true") in ("true", "false")
    cvs = {cv.get("CV_ID"): cv for cv in root.findall("CONTROLLED_VOCABULARY")}
    langs = {lang.get("LANG_ID") for lang in root.findall("LANGUAGE")}
    ids += list(langs)
    ids += [c.get("STEREOTYPE") for c in root.findall("CONSTRAINT")]
    tier_ids = [t.get("TIER_ID") for t in root.findall("TIER")]
    assert len(set(tier_ids)) == len(tier_ids)
    for tier in root.findall("TIER"):
        assert tier.get("LINGUISTIC_TYPE_REF") in ling
        for ann in tier:
            assert ann.tag == "ANNOTATION" and len(ann) == 1
            (al,) = ann
            assert al.tag == "ALIGNABLE_ANNOTATION"
            ids.append(al.get("ANNOTATION_ID"))
            t1, t2 = al.get("TIME_SLOT_REF1"), al.get("TIME_SLOT_REF2")
            assert t1 in slots and t2 in slots
            assert int(slots[t1]) < int(slots[t2])
            assert [c.tag for c in al] == ["ANNOTATION_VALUE"]
    for lt in ling.values():
        if lt.get("CONTROLLED_VOCABULARY_REF") is not None:
            assert lt.get("CONTROLLED_VOCABULARY_REF") in cvs
    for cv in cvs.values():
        ctags = [c.tag for c in cv]
        assert ctags == sorted(ctags, key=["DESCRIPTION", "CV_ENTRY_ML"].index)
        entry_ids = [e.get("CVE_ID") for e in cv.findall("CV_ENTRY_ML")]
        assert len(set(entry_ids)) == len(entry_ids) and all(entry_ids)
        for d in cv.findall("DESCRIPTION"):
            assert d.get("LANG_REF") in langs
        for e in cv.findall("CV_ENTRY_ML"):
            values = e.findall("CVE_VALUE")
            assert values and all(v.get("LANG_REF") in langs for v in values)
    assert all(i and _NCNAME.match(i) for i in ids), ids
    assert len(set(ids)) == len(ids), "duplicate xsd:ID values"
    return root


# ---- EAF round trips ---------------------------------------------------------------------

def test_eaf_round_trip_with_vocabulary_and_media(tmp_path, emotion):
    path = tmp_path / "take.eaf"
    (tmp_path / "take.mp4").write_bytes(b"")
    other = seg([(0.5, 0.75, "blink")])
    write_eaf(path, {"emotion": emotion, "events": other}, media="take.mp4",
              vocabularies={"emotion": EMOTIONS})
    root = assert_valid_eaf30(path)
    back = read_annotations(path, tier="emotion", labels=EMOTIONS)
    pd.testing.assert_frame_equal(back, validate_segments(emotion, None))
    assert back["start_s"].dtype == np.float64 and back["end_s"].dtype == np.float64
    pd.testing.assert_frame_equal(read_annotations(path, tier="events"),
                                  validate_segments(other, None))
    # vocabulary linked to the tier through its linguistic type
    tier = next(t for t in root.findall("TIER") if t.get("TIER_ID") == "emotion")
    lt = next(x for x in root.findall("LINGUISTIC_TYPE")
              if x.get("LINGUISTIC_TYPE_ID") == tier.get("LINGUISTIC_TYPE_REF"))
    cv = next(c for c in root.findall("CONTROLLED_VOCABULARY")
              if c.get("CV_ID") == lt.get("CONTROLLED_VOCABULARY_REF"))
    assert [v.text for v in cv.iter("CVE_VALUE")] == EMOTIONS
    events = next(t for t in root.findall("TIER") if t.get("TIER_ID") == "events")
    assert events.get("LINGUISTIC_TYPE_REF") != tier.get("LINGUISTIC_TYPE_REF")
    (md,) = root.find("HEADER").findall("MEDIA_DESCRIPTOR")
    assert md.get("MEDIA_URL") == (tmp_path / "take.mp4").as_uri()
    assert md.get("RELATIVE_MEDIA_URL") == "./take.mp4"
    assert md.get("MIME_TYPE") == "video/mp4"
    assert [t.get("TIER_ID") for t in root.findall("TIER")] == ["emotion", "events"]
    # ELAN continues annotation ids from lastUsedAnnotation
    prop = root.find("HEADER/PROPERTY[@NAME='lastUsedAnnotation']")
    assert int(prop.text) == 4


def test_eaf_times_are_milliseconds(tmp_path):
    path = tmp_path / "t.eaf"
    write_eaf(path, {"emotion": seg([(0.0014, 1.2346, "joy")])})
    root = assert_valid_eaf30(path)
    values = sorted(int(ts.get("TIME_VALUE")) for ts in root.iter("TIME_SLOT"))
    assert values == [1, 1235]
    back = read_annotations(path)
    np.testing.assert_allclose(back[["start_s", "end_s"]].to_numpy(), [[0.001, 1.235]])


def test_write_eaf_refuses_bad_input(tmp_path, emotion):
    path = tmp_path / "t.eaf"
    with pytest.raises(InputError, match=r"unknown labels \['joy'\]"):
        write_eaf(path, {"emotion": emotion}, vocabularies={"emotion": ["neutral"]})
    with pytest.raises(InputError, match="vocabularies for tiers"):
        write_eaf(path, {"emotion": emotion}, vocabularies={"other": ["neutral"]})
    with pytest.raises(InputError, match="shorter than 1 ms"):
        write_eaf(path, {"emotion": seg([(0.0001, 0.0003, "joy")])})
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_write_eaf_empty_tier_and_default_name(tmp_path):
    path = tmp_path / "t.eaf"
    write_eaf(path, {"default": seg([(0, 1, "a")]), "empty": empty_segments()},
              vocabularies={"default": ["a"]})
    root = assert_valid_eaf30(path)
    refs = {t.get("TIER_ID"): t.get("LINGUISTIC_TYPE_REF") for t in root.findall("TIER")}
    assert refs["default"] != refs["empty"]  # only "default" carries the vocabulary
    assert len(read_annotations(path, tier="empty")) == 0
    assert len(read_annotations(path, tier="default")) == 1


# ---- EAF errors -------------------------------------------------------------------------

def _eaf_text(tmp_path, emotion) -> str:
    path = tmp_path / "base.eaf"
    write_eaf(path, {"emotion": emotion})
    return path.read_text()


def test_missing_tier_lists_present_tiers(tmp_path, emotion):
    path = tmp_path / "t.eaf"
    write_eaf(path, {"emotion": emotion, "gloss": emotion})
    with pytest.raises(InputError, match=r"tiers present: \['emotion', 'gloss'\]") as exc:
        read_annotations(path, tier="Emotion")
    assert exc.value.field == "tier 'Emotion'"


def test_unknown_label_lists_allowed(tmp_path, emotion):
    path = tmp_path / "t.eaf"
    write_eaf(path, {"emotion": emotion})
    with pytest.raises(InputError, match=r"unknown labels \['joy'\].*one of \['neutral'\]"):
        read_annotations(path, labels=["neutral"])


def _edit_slot(text: str, slot: str, value: int) -> str:
    return re.sub(rf'TIME_SLOT_ID="{slot}" TIME_VALUE="\d+"',
                  f'TIME_SLOT_ID="{slot}" TIME_VALUE="{value}"', text)


def test_overlap_and_reversed_annotations(tmp_path, emotion):
    text = _eaf_text(tmp_path, emotion)
    slots = re.findall(r'TIME_SLOT_ID="(ts\d+)"', text)
    path = tmp_path / "bad.eaf"
    # second annotation starts (slot 3) before the first ends (1250 ms)
    path.write_text(_edit_slot(text, slots[2], 1000))
    with pytest.raises(InputError, match="overlap") as exc:
        read_annotations(path)
    assert "'neutral' 0.000 s–1.250 s" in str(exc.value) and "'joy' 1.000 s" in str(exc.value)
    # third annotation ends before it starts
    path.write_text(_edit_slot(text, slots[5], 2900))
    with pytest.raises(InputError, match="ends at or before its start"):
        read_annotations(path)


def test_unaligned_time_slot(tmp_path, emotion):
    text = _eaf_text(tmp_path, emotion)
    slot = re.findall(r'TIME_SLOT_ID="(ts\d+)"', text)[1]
    path = tmp_path / "bad.eaf"
    path.write_text(re.sub(rf'(TIME_SLOT_ID="{slot}") TIME_VALUE="\d+"', r"\1", text))
    with pytest.raises(InputError, match="unaligned time slot"):
        read_annotations(path)


BILLION_LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE lolz [
 <!ENTITY lol "lol">
 <!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
 <!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
 <!ENTITY lol4 "&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;">
 <!ENTITY lol5 "&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;">
 <!ENTITY lol6 "&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;">
 <!ENTITY lol7 "&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;">
 <!ENTITY lol8 "&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;">
 <!ENTITY lol9 "&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;">
]>
<ANNOTATION_DOCUMENT AUTHOR="&lol9;" DATE="2020-01-01T00:00:00" VERSION="3.0">
<HEADER/><TIME_ORDER/></ANNOTATION_DOCUMENT>
"""

EXTERNAL_ENTITY = """<?xml version="1.0"?>
<!DOCTYPE doc [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>
<ANNOTATION_DOCUMENT AUTHOR="&xxe;" DATE="2020-01-01T00:00:00" VERSION="3.0">
<HEADER/><TIME_ORDER/></ANNOTATION_DOCUMENT>
"""


@pytest.mark.parametrize("text", [BILLION_LAUGHS, EXTERNAL_ENTITY])
def test_entity_attacks_are_refused(tmp_path, text):
    path = tmp_path / "attack.eaf"
    path.write_text(text)
    with pytest.raises(InputError, match="refused unsafe XML") as exc:
        read_annotations(path)
    assert exc.value.path == str(path)


def test_malformed_xml_names_the_line(tmp_path, emotion):
    text = _eaf_text(tmp_path, emotion).splitlines()
    k = next(i for i, line in enumerate(text) if "<TIME_SLOT " in line)
    text[k] = text[k].replace("/>", ">")  # an unclosed TIME_SLOT
    path = tmp_path / "broken.eaf"
    path.write_text("\n".join(text))
    with pytest.raises(InputError, match="malformed XML") as exc:
        read_annotations(path)
    # expat reports the closing tag that does not match: </TIME_ORDER>
    close = next(i for i, line in enumerate(text) if "</TIME_ORDER>" in line)
    assert exc.value.field.startswith(f"line {close + 1}, column ")
    assert str(path) in str(exc.value)


def test_unknown_encoding(tmp_path):
    path = tmp_path / "x.eaf"
    path.write_text('<?xml version="1.0" encoding="bogus"?><ANNOTATION_DOCUMENT/>')
    with pytest.raises(InputError, match="unsupported encoding"):
        read_annotations(path)


def test_not_an_eaf(tmp_path):
    path = tmp_path / "x.eaf"
    path.write_text("<?xml version='1.0'?><html><body/></html>")
    with pytest.raises(InputError, match="not a readable ELAN file"):
        read_annotations(path)
    with pytest.raises(InputError, match="no such file"):
        read_annotations(tmp_path / "none.eaf")
    with pytest.raises(InputError, match=r"\.eaf or a \.csv"):
        read_annotations(tmp_path / "x.txt")


# ---- CSV --------------------------------------------------------------------------------

def test_csv_round_trip(tmp_path, emotion):
    path = tmp_path / "a.csv"
    write_annotation_csv(path, emotion)
    back = read_annotations(path, labels=EMOTIONS)
    pd.testing.assert_frame_equal(back, validate_segments(emotion, None))
    np.testing.assert_array_equal(back["end_s"], emotion["end_s"])  # exact floats


def test_csv_sorted_and_tier_column(tmp_path):
    path = tmp_path / "a.csv"
    path.write_text("tier,start_s,end_s,label\nemotion,2,3,joy\nemotion,0,1,anger\n"
                    "gloss,0,3,HELLO\n")
    back = read_annotations(path)
    assert back["label"].tolist() == ["anger", "joy"]
    assert read_annotations(path, tier="gloss")["label"].tolist() == ["HELLO"]
    with pytest.raises(InputError, match=r"tiers present: \['emotion', 'gloss'\]"):
        read_annotations(path, tier="other")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("start_s,label\n0,joy\n", r"missing columns \['end_s'\]"),
        ("start_s,end_s,label\n0,1,joy\n0.5,2,anger\n", "overlap"),
        ("start_s,end_s,label\n1,1,joy\n", "ends at or before its start"),
        ("start_s,end_s,label\n-1,1,joy\n", "starts before 0 s"),
        ("start_s,end_s,label\n0,1,\n", "has no label"),
        ("start_s,end_s,label\n0,,joy\n", "missing or non-finite time"),
        ("start_s,end_s,label\n0,x,joy\n", "non-numeric time"),
        ("start_s,end_s,label\n0,1,happy\n", r"unknown labels \['happy'\]"),
    ],
)
def test_csv_errors(tmp_path, text, match):
    path = tmp_path / "a.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=match) as exc:
        read_annotations(path, labels=EMOTIONS)
    assert exc.value.path == str(path)


def test_check_annotations(emotion):
    check_annotations(emotion, 4.001, "a.eaf")
    with pytest.raises(InputError, match=r"1 annotation\(s\) run past the end") as exc:
        check_annotations(emotion, 4.0, "a.eaf")
    assert "'neutral' 3.000 s–4.001 s" in str(exc.value)
    assert exc.value.path == "a.eaf"


def test_annotation_ending_at_the_media_end_is_clipped_to_the_take(tmp_path):
    """Issue 10 §7: ELAN ends the last annotation at n / fps rounded to ms (1001 frames at
    120 Hz: 8342 ms > 8.3417 s); up to one frame period past the take is clipped, further out
    is refused."""
    n, rate = 1001, 120.0
    duration = n / rate
    eaf = tmp_path / "take.eaf"
    write_eaf(eaf, {"emotion": seg([(0.0, 4.0, "neutral"), (4.0, 8.342, "joy")])})
    got = read_annotations(eaf)
    assert got["end_s"].iloc[-1] == pytest.approx(8.342)
    with pytest.raises(InputError, match="run past the end"):
        check_annotations(got, duration, eaf)  # without the frame rate: no grace
    clipped = check_annotations(got, duration, eaf, rate=rate)
    assert clipped["end_s"].iloc[-1] == duration and clipped["end_s"].iloc[0] == 4.0
    assert clipped["label"].tolist() == ["neutral", "joy"]
    assert got["end_s"].iloc[-1] == pytest.approx(8.342)  # the input is not modified
    frames = segments_to_frames(clipped, n, rate)
    assert frames[-1] == "joy" and (frames != None).all()  # noqa: E711
    # Within one frame period after the take: accepted; a segment left empty is dropped.
    late = seg([(0.0, 5.0, "neutral"), (5.0, duration + 0.9 / rate, "joy")])
    assert check_annotations(late, duration, rate=rate)["end_s"].iloc[-1] == duration
    tail = seg([(0.0, duration, "neutral"), (duration, duration + 0.5 / rate, "joy")])
    assert check_annotations(tail, duration, rate=rate)["label"].tolist() == ["neutral"]
    # Further out: still the error, which names the allowance.
    far = seg([(0.0, 5.0, "neutral"), (5.0, duration + 1.5 / rate, "joy")])
    with pytest.raises(InputError, match=r"run past the end of the take \(8.342 s \+ one frame"):
        check_annotations(far, duration, "a.eaf", rate=rate)


def test_manual_labels_accept_the_media_end(tmp_path):
    from lsfcorpus.io.annotations import manual_labels

    path = tmp_path / "take.csv"
    path.write_text("start_s,end_s,label\n0,0.5,neutral\n0.5,1.01,joy\n")  # 100 frames at 100 Hz
    labels = manual_labels(str(path), "emotion", 100, 100.0)
    assert labels[-1] == "joy" and (labels[:50] == "neutral").all()
    path.write_text("start_s,end_s,label\n0,0.5,neutral\n0.5,1.02,joy\n")
    with pytest.raises(InputError, match="run past the end"):
        manual_labels(str(path), "emotion", 100, 100.0)


# ---- frames <-> segments ----------------------------------------------------------------

def test_segments_to_frames_known_answer():
    s = seg([(0.1, 0.3, "joy"), (0.3, 0.35, "anger"), (0.5, 10.0, "fear")])
    frames = segments_to_frames(s, 7, 10.0)
    assert frames.dtype == object
    assert frames.tolist() == [None, "joy", "joy", "anger", None, "fear", "fear"]
    assert segments_to_frames(empty_segments(), 3, 10.0).tolist() == [None, None, None]
    # unsorted input is sorted first
    assert segments_to_frames(s.iloc[::-1], 7, 10.0).tolist() == frames.tolist()


def test_frames_to_segments_known_answer():
    labels = [None, "a", "a", "b", None, None, "a", np.nan]
    s = frames_to_segments(labels, 4.0)
    assert s["label"].tolist() == ["a", "b", "a"]
    np.testing.assert_array_equal(s["start_s"], [0.25, 0.75, 1.5])
    np.testing.assert_array_equal(s["end_s"], [0.75, 1.0, 1.75])
    assert len(frames_to_segments([], 10.0)) == 0
    assert len(frames_to_segments([None, None], 10.0)) == 0


def test_frames_segments_round_trip(rng):
    for rate in (200.0, 29.97, 100.0):
        labels = np.array([*EMOTIONS, None], dtype=object)[
            np.repeat(rng.integers(0, 8, 60), rng.integers(1, 30, 60))]
        s = frames_to_segments(labels, rate)
        validate_segments(s, None)  # sorted, non-overlapping, end > start
        back = segments_to_frames(s, len(labels), rate)
        assert back.tolist() == labels.tolist()
