"""The EAF pieces both writers share: one date policy, one ms conversion, one media policy."""

from __future__ import annotations

import numpy as np
import pandas as pd

from lsfcorpus.io.annotations import write_eaf
from lsfcorpus.io.eaf import EAF_DATE, media_descriptor, to_ms

SEG = pd.DataFrame({"start_s": [0.0, 1.0], "end_s": [1.0, 2.5], "label": ["neutral", "joy"]})


def test_write_eaf_dates_the_document_not_the_clock(tmp_path):
    a, b, c = tmp_path / "a.eaf", tmp_path / "b.eaf", tmp_path / "c.eaf"
    write_eaf(a, {"emotion": SEG})
    write_eaf(b, {"emotion": SEG})
    assert a.read_bytes() == b.read_bytes()
    assert f'DATE="{EAF_DATE}"'.encode() in a.read_bytes()
    write_eaf(c, {"emotion": SEG}, date="2016-11-16T00:00:00+01:00")
    assert b'DATE="2016-11-16T00:00:00+01:00"' in c.read_bytes()


def test_to_ms_rounds_to_whole_milliseconds():
    assert to_ms(pd.Series([0.0014, 1.2346])).tolist() == [1, 1235]
    assert to_ms(np.array([0.0005, 0.0015])).dtype == np.int64


def test_media_descriptor(tmp_path):
    eaf = tmp_path / "results" / "elan" / "a.eaf"
    md = media_descriptor(tmp_path / "captures" / "t.c3d", eaf)
    assert md["RELATIVE_MEDIA_URL"] == "../../captures/t.c3d"
    assert md["MEDIA_URL"] == (tmp_path / "captures" / "t.c3d").as_uri()
    assert md["MIME_TYPE"] == "application/octet-stream"  # ELAN plays audio and video only
    rel = media_descriptor("t.mp4", eaf, absolute=False, base=eaf.parent)
    assert rel["MEDIA_URL"] == rel["RELATIVE_MEDIA_URL"] == "./t.mp4"
    assert rel["MIME_TYPE"] == "video/mp4"
    url = media_descriptor("http://example.org/v.wav", eaf)
    assert url == {"MEDIA_URL": "http://example.org/v.wav", "RELATIVE_MEDIA_URL": None,
                   "MIME_TYPE": "audio/x-wav"}
