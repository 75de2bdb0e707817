"""ELAN export of annotated takes: tiers, vocabularies, media, determinism, the correction loop."""

from __future__ import annotations

import re

import defusedxml.ElementTree as DET
import numpy as np
import pandas as pd
import pympi
import pytest

from lsfcorpus.corpus.elan import (
    EAF_DATE,
    LABELS,
    PHASES,
    manual_tier_status,
    review_spans,
    take_eaf_tiers,
    write_take_eaf,
)
from lsfcorpus.io.annotations import manual_labels, read_annotations, segments_to_frames, write_eaf

RATE = 100.0
N = 200
TIERS = ["emotion", "auto_emotion", "auto_confidence", "review", "ie_segmentation"]


def _take():
    """A 2 s take at 100 Hz with hand-checked expected tiers (times in ms)."""
    auto = np.array(["neutral"] * 50 + ["joy"] * 100 + [None] * 10 + ["joy"] * 40, dtype=object)
    conf = np.full(N, 0.9)
    conf[50:100] = 0.3  # first half of the first joy: low -> review 500-1000 ms
    conf[20] = 0.1  # a one-frame blip: dropped (shorter than 3 frames, 0.29 s from the next)
    conf[150:160] = np.nan  # unlabelled frames: never marked
    conf[160:200] = 0.8
    conf[180:185] = 0.2  # two low runs 2 frames apart: merged into 1800-1920 ms
    conf[187:192] = 0.2
    phase = np.array(["neutral"] * 40 + ["transition"] * 20 + ["peak"] * 140, dtype=object)
    manual = np.array(["neutral"] * 60 + ["joy"] * 140, dtype=object)
    expected = {
        "auto_emotion": [(0, 500, "neutral"), (500, 1500, "joy"), (1600, 2000, "joy")],
        # means: 0.9 minus the 0.1 blip -> (49*0.9+0.1)/50 = 0.884; (50*0.3+50*0.9)/100 = 0.6;
        # (30*0.8+10*0.2)/40 = 0.65
        "auto_confidence": [(0, 500, "0.88"), (500, 1500, "0.60"), (1600, 2000, "0.65")],
        "review": [(500, 1000, "review"), (1800, 1920, "review")],
        "ie_segmentation": [(0, 400, "neutral"), (400, 600, "transition"), (600, 2000, "peak")],
    }
    return auto, conf, phase, manual, expected


def _layout(root):
    (root / "captures" / "A").mkdir(parents=True)
    media = root / "captures" / "A" / "IE_joy.c3d"
    media.write_bytes(b"not a real capture")
    return media, root / "results" / "elan" / "A" / "IE_joy.eaf"


def _tier_data(eaf, tier):
    return sorted(eaf.get_annotation_data_for_tier(tier))


def test_pympi_round_trip_tiers_times_values(tmp_path):
    auto, conf, phase, manual, expected = _take()
    media, path = _layout(tmp_path)
    write_take_eaf(path, RATE, N, auto, conf, phase=phase, label_manual=manual, media=media,
                   participant="A")
    eaf = pympi.Elan.Eaf(str(path))
    assert list(eaf.tiers) == TIERS
    expected["emotion"] = [(0, 600, "neutral"), (600, 2000, "joy")]
    for tier, want in expected.items():
        got = _tier_data(eaf, tier)
        assert [g[2] for g in got] == [w[2] for w in want], tier
        np.testing.assert_allclose([g[:2] for g in got], [w[:2] for w in want], atol=1)
    assert {eaf.tiers[t][2]["PARTICIPANT"] for t in TIERS} == {"A"}
    assert eaf.header["TIME_UNITS"] == "milliseconds"
    assert eaf.adocument["DATE"] == EAF_DATE and eaf.adocument["VERSION"] == "3.0"
    # controlled vocabularies on the label tiers
    for tier, values in (("emotion", LABELS), ("auto_emotion", LABELS),
                         ("ie_segmentation", PHASES), ("review", ("review",))):
        lt = eaf.linguistic_types[eaf.tiers[tier][2]["LINGUISTIC_TYPE_REF"]]
        entries = eaf.controlled_vocabularies[lt["CONTROLLED_VOCABULARY_REF"]][1]
        assert [v[0][0][0] for v in entries.values()] == list(values), tier
    assert "CONTROLLED_VOCABULARY_REF" not in eaf.linguistic_types[
        eaf.tiers["auto_confidence"][2]["LINGUISTIC_TYPE_REF"]]
    # the capture is linked by an absolute file URI (as ELAN writes it) and its path
    # relative to the .eaf
    (md,) = eaf.media_descriptors
    assert md["RELATIVE_MEDIA_URL"] == "../../../captures/A/IE_joy.c3d"
    assert md["MEDIA_URL"] == media.resolve().as_uri()
    assert (path.parent / md["RELATIVE_MEDIA_URL"]).resolve() == media.resolve()
    assert dict(eaf.properties)["lsfcorpus:manual_tier_source"] == "manual"
    assert eaf.tiers["emotion"][2].get("ANNOTATOR") is None


def test_relative_media_url_option(tmp_path):
    """absolute_media_url=False: bytes that do not depend on where the study is."""
    auto, conf, *_ = _take()
    media, path = _layout(tmp_path)
    write_take_eaf(path, RATE, N, auto, conf, media=media, absolute_media_url=False)
    (md,) = pympi.Elan.Eaf(str(path)).media_descriptors
    assert md["MEDIA_URL"] == md["RELATIVE_MEDIA_URL"] == "../../../captures/A/IE_joy.c3d"


def test_structure_elan_requires(tmp_path):
    """What ELAN and the EAF 3.0 XSD require of the document structure."""
    auto, conf, phase, _, _ = _take()
    media, path = _layout(tmp_path)
    write_take_eaf(path, RATE, N, auto, conf, phase=phase, media=media)
    root = DET.parse(path).getroot()
    assert root.tag == "ANNOTATION_DOCUMENT"
    assert {"AUTHOR", "DATE", "VERSION"} <= set(root.attrib)
    # child order of the XSD's sequence
    order = ["LICENSE", "HEADER", "TIME_ORDER", "TIER", "LINGUISTIC_TYPE", "LOCALE", "LANGUAGE",
             "CONSTRAINT", "CONTROLLED_VOCABULARY", "LEXICON_REF", "REF_LINK_SET", "EXTERNAL_REF"]
    ranks = [order.index(c.tag) for c in root]
    assert ranks == sorted(ranks)
    header = root.find("HEADER")
    assert header.get("TIME_UNITS") == "milliseconds"
    md = header.find("MEDIA_DESCRIPTOR")
    assert md is not None and md.get("MEDIA_URL") and md.get("MIME_TYPE")
    assert [c.tag for c in header] == ["MEDIA_DESCRIPTOR"] + ["PROPERTY"] * (len(header) - 1)
    slots = root.find("TIME_ORDER").findall("TIME_SLOT")
    ids = [s.get("TIME_SLOT_ID") for s in slots]
    values = [int(s.get("TIME_VALUE")) for s in slots]
    assert len(set(ids)) == len(ids)
    assert values == sorted(values) and values[0] >= 0  # slots listed in time order
    value_of = dict(zip(ids, values, strict=True))
    ltypes = {lt.get("LINGUISTIC_TYPE_ID"): lt for lt in root.findall("LINGUISTIC_TYPE")}
    cvs = {cv.get("CV_ID"): cv for cv in root.findall("CONTROLLED_VOCABULARY")}
    langs = {la.get("LANG_ID") for la in root.findall("LANGUAGE")}
    refs, ann_ids = [], []
    for tier in root.findall("TIER"):
        lt = ltypes[tier.get("LINGUISTIC_TYPE_REF")]  # every tier's type exists
        cv_id = lt.get("CONTROLLED_VOCABULARY_REF")
        allowed = None
        if cv_id is not None:
            entries = cvs[cv_id].findall("CV_ENTRY_ML")
            assert entries
            assert all(v.get("LANG_REF") in langs for e in entries for v in e.findall("CVE_VALUE"))
            allowed = {v.text for e in entries for v in e.findall("CVE_VALUE")}
        for ann in tier.iter("ALIGNABLE_ANNOTATION"):
            t1, t2 = ann.get("TIME_SLOT_REF1"), ann.get("TIME_SLOT_REF2")
            assert value_of[t1] < value_of[t2]
            refs += [t1, t2]
            ann_ids.append(ann.get("ANNOTATION_ID"))
            if allowed is not None:
                assert ann.find("ANNOTATION_VALUE").text in allowed
    assert {t.get("TIER_ID") for t in root.findall("TIER")} == set(TIERS)
    assert sorted(refs) == sorted(ids)  # every slot used once: no slot shared by annotations
    assert len(set(ann_ids)) == len(ann_ids)
    last = {p.get("NAME"): p.text for p in header.findall("PROPERTY")}["lastUsedAnnotation"]
    assert int(last) == max(int(a[1:]) for a in ann_ids)
    assert {"emotion-cv", "phase-cv", "review-cv"} <= set(cvs)


def test_low_confidence_spans_marked_for_review(tmp_path):
    auto, conf, *_ = _take()
    path = tmp_path / "t.eaf"
    write_take_eaf(path, RATE, N, auto, conf)
    review = read_annotations(path, tier="review")
    np.testing.assert_allclose(review[["start_s", "end_s"]].to_numpy(),
                               [[0.5, 1.0], [1.8, 1.92]], atol=1e-3)
    frames = segments_to_frames(review, N, RATE) == "review"
    low = np.isfinite(conf) & (conf < 0.6)
    assert frames[low & (np.arange(N) != 20)].all()  # every low frame but the blip
    assert not frames[20] and not frames[150:160].any()


def test_review_tier_follows_the_review_confidence_when_given(tmp_path):
    """The annotate stage's review confidence (posterior and boundary distance) makes the
    review tier; the auto_confidence tier keeps the label confidence."""
    auto, conf, *_ = _take()
    rconf = np.full(N, 0.99)
    rconf[45:55] = 0.4  # the frames about the neutral -> joy boundary at 500 ms
    path = tmp_path / "t.eaf"
    tiers = write_take_eaf(path, RATE, N, auto, conf, review_below=0.5, review_confidence=rconf)
    review = read_annotations(path, tier="review")
    np.testing.assert_allclose(review[["start_s", "end_s"]].to_numpy(), [[0.45, 0.55]],
                               atol=1e-3)
    assert tiers["auto_confidence"]["label"].tolist() == ["0.88", "0.60", "0.65"]
    eaf = pympi.Elan.Eaf(str(path))
    assert dict(eaf.properties)["lsfcorpus:review_below"] == "0.5"
    with pytest.raises(ValueError, match="review_confidence"):
        take_eaf_tiers(RATE, auto, conf, review_confidence=rconf[:-1])


def test_review_spans_thresholds():
    rate = 100.0
    labelled = np.ones(100, bool)

    def spans(conf, **kw):
        return review_spans(conf, labelled, rate, **kw)[["start_s", "end_s"]].to_numpy()

    c = np.ones(100)
    c[10:15] = c[34:39] = 0.5  # gap 34 - 15 = 19 frames = 0.19 s < 0.2 s: merged
    np.testing.assert_allclose(spans(c), [[0.10, 0.39]])
    c = np.ones(100)
    c[10:15] = c[35:40] = 0.5  # gap 20 frames = 0.2 s: kept apart
    np.testing.assert_allclose(spans(c), [[0.10, 0.15], [0.35, 0.40]])
    c = np.ones(100)
    c[10:13] = 0.5  # 3 frames: kept
    c[50:52] = 0.5  # 2 frames: dropped
    np.testing.assert_allclose(spans(c), [[0.10, 0.13]])
    c[60] = 0.6  # not below the threshold
    np.testing.assert_allclose(spans(c, review_below=0.6), [[0.10, 0.13]])
    assert len(review_spans(c, np.zeros(100, bool), rate)) == 0  # unlabelled frames


def test_prefilled_then_corrected_loop(tmp_path):
    """No manual annotation: the manual tier is pre-filled; a user's correction is read back."""
    auto, conf, phase, _, _ = _take()
    media, path = _layout(tmp_path)
    write_take_eaf(path, RATE, N, auto, conf, phase=phase, media=media)
    eaf = pympi.Elan.Eaf(str(path))
    assert _tier_data(eaf, "emotion") == _tier_data(eaf, "auto_emotion")
    assert "uncorrected" in eaf.tiers["emotion"][2]["ANNOTATOR"]
    assert dict(eaf.properties)["lsfcorpus:manual_tier_source"] == "prefilled from auto_emotion"
    assert manual_tier_status(path) == "prefilled"
    said: list[str] = []
    got = manual_labels(str(path), "emotion", N, RATE, warn=said.append)
    assert (got == None).all() and "uncorrected automatic labels" in said[0]  # noqa: E711

    # The user relabels the second annotation (joy -> surprise), moves its start from 1600 to
    # 1550 ms, and saves; the file goes back beside the capture.
    aid, (ts1, ts2, value, svg) = sorted(
        eaf.tiers["emotion"][0].items(), key=lambda kv: eaf.timeslots[kv[1][0]])[2]
    assert value == "joy" and eaf.timeslots[ts1] == 1600
    eaf.tiers["emotion"][0][aid] = (ts1, ts2, "surprise", svg)
    eaf.timeslots[ts1] = 1550
    back = media.with_suffix(".eaf")
    pympi.Elan.to_eaf(str(back), eaf)

    manual = read_annotations(back, tier="emotion", labels=LABELS)
    assert manual["label"].tolist() == ["neutral", "joy", "surprise"]
    np.testing.assert_allclose(manual[["start_s", "end_s"]].to_numpy(),
                               [[0, 0.5], [0.5, 1.5], [1.55, 2.0]], atol=1e-3)
    frames = segments_to_frames(manual, N, RATE)
    want = np.array(["neutral"] * 50 + ["joy"] * 100 + [None] * 5 + ["surprise"] * 45,
                    dtype=object)
    assert frames.tolist() == want.tolist()
    assert manual_tier_status(back) == "manual"
    # The neutral frames: none from the uncorrected file, the corrected file's first 50.
    from lsfcorpus.io.annotations import manual_neutral_frames

    assert manual_neutral_frames(str(path), "emotion", N, RATE, warn=said.append) is None
    assert manual_neutral_frames(None, "emotion", N, RATE) is None
    neutral = manual_neutral_frames(str(back), "emotion", N, RATE)
    assert neutral.dtype == bool and neutral.tolist() == [True] * 50 + [False] * 150
    # the automatic tier is untouched by the correction
    assert read_annotations(back, tier="auto_emotion")["label"].tolist() == ["neutral", "joy",
                                                                             "joy"]


def test_manual_tier_status_absent(tmp_path):
    seg = pd.DataFrame({"start_s": [0.0], "end_s": [1.0], "label": ["joy"]})
    write_eaf(tmp_path / "other.eaf", {"notes": seg})
    assert manual_tier_status(tmp_path / "other.eaf") == "absent"
    write_eaf(tmp_path / "user.eaf", {"emotion": seg})  # a user's own file: no auto tier
    assert manual_tier_status(tmp_path / "user.eaf") == "manual"


def test_custom_manual_tier_name(tmp_path):
    auto, conf, _, manual, _ = _take()
    path = tmp_path / "t.eaf"
    write_take_eaf(path, RATE, N, auto, conf, label_manual=manual, manual_tier="gold")
    assert read_annotations(path, tier="gold")["label"].tolist() == ["neutral", "joy"]
    assert manual_tier_status(path, manual_tier="gold") == "manual"
    with pytest.raises(ValueError, match="clashes"):
        take_eaf_tiers(RATE, auto, conf, manual_tier="review")


def test_all_none_manual_counts_as_absent():
    auto, conf, *_ = _take()
    tiers = take_eaf_tiers(RATE, auto, conf, label_manual=[None] * N)
    pd.testing.assert_frame_equal(tiers["emotion"], tiers["auto_emotion"])
    assert "ie_segmentation" not in tiers


def test_same_bytes_twice_and_across_checkouts(tmp_path):
    """The same input gives the same bytes; in another place only the absolute media URL
    differs, and nothing at all with absolute_media_url=False."""
    auto, conf, phase, manual, _ = _take()
    blobs = {}
    for where in ("a", "b"):
        for absolute in (True, False):
            media, path = _layout(tmp_path / where / str(absolute))
            for k in range(2):
                write_take_eaf(path, RATE, N, auto, conf, phase=phase, label_manual=manual,
                               media=media, absolute_media_url=absolute)
                blobs[where, absolute, k] = path.read_bytes()
    assert len({blobs[w, a, 0] for w in "ab" for a in (True, False)}) == 3
    assert all(blobs[w, a, 0] == blobs[w, a, 1] for w in "ab" for a in (True, False))
    assert blobs["a", False, 0] == blobs["b", False, 0]
    assert b"file:" not in blobs["a", False, 0]  # nothing tied to the checkout location
    url = rb' MEDIA_URL="[^"]*"'
    assert re.sub(url, b"", blobs["a", True, 0]) == re.sub(url, b"", blobs["b", True, 0])


def test_rejects_bad_input(tmp_path):
    auto, conf, *_ = _take()
    with pytest.raises(ValueError, match=r"outside the vocabulary"):
        write_take_eaf(tmp_path / "x.eaf", RATE, N, np.where(auto == "joy", "glee", auto), conf)
    with pytest.raises(ValueError, match=r"label_confidence must be \(200,\)"):
        write_take_eaf(tmp_path / "x.eaf", RATE, N, auto, conf[:-1])
    with pytest.raises(ValueError, match=r"n_frames=199"):
        write_take_eaf(tmp_path / "x.eaf", RATE, N - 1, auto, conf)
    with pytest.raises(ValueError, match=r"phase has labels \['apex'\]"):
        take_eaf_tiers(RATE, auto, conf, phase=["apex"] * N)
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_existing_file_replaced_atomically(tmp_path):
    auto, conf, *_ = _take()
    path = tmp_path / "t.eaf"
    path.write_text("old")
    write_take_eaf(path, RATE, N, auto, conf)
    assert read_annotations(path, tier="auto_emotion")["label"].tolist()[0] == "neutral"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.eaf"]  # no .bak, no temp file



def test_cli_labels_outside_the_vocabulary_are_one_line(tmp_path):
    """An annotate table with a label --labels does not list: exit 2, one line naming the
    table, the labels and the fix; no .eaf written."""
    import subprocess
    import sys

    from lsfcorpus.io.tables import write_table

    n = 40
    table = tmp_path / "IE_joy.parquet"
    write_table(table, pd.DataFrame({
        "label_hmm": np.array(["neutral"] * 20 + ["fear"] * 20, dtype=object),
        "confidence_hmm": np.full(n, 0.9),
        "label_manual": np.full(n, None, dtype=object)}), {"rate": 100.0})
    out = tmp_path / "IE_joy.eaf"
    proc = subprocess.run([sys.executable, "-m", "lsfcorpus", "elan", str(table), "--labels",
                           "neutral", "joy", "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert f"{table}: labels: labels ['fear'] are not in --labels ['neutral', 'joy']" in lines[0]
    assert not out.exists()
