"""The tolerant C3D reader: vendor files, processors, data formats, cross-checks with ezc3d."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.io.c3dfallback import (
    DEC,
    INTEL,
    MIPS,
    c3d_layout,
    dec_to_float,
    float_to_dec,
    read_c3d_fallback,
    read_c3d_parameters,
)
from lsfcorpus.io.markers import Markers, _read_c3d_ezc3d, read_c3d, write_c3d

FACIAL_SING = "data/real-captures/Facial-Sing.c3d"


def _labels(n: int) -> list[str]:
    return [f"m{i}" for i in range(n)]


@pytest.fixture
def positions(rng) -> np.ndarray:
    pos = rng.uniform(-800.0, 800.0, size=(30, 6, 3))
    pos[2, 1] = np.nan
    pos[7:9, 5] = np.nan
    return pos


# ---- DEC floats -------------------------------------------------------------------------

def test_dec_known_values():
    # VAX F-floating: word 0 holds sign, excess-128 exponent and the high fraction bits.
    # 1.0 = 0x4080 0000, -2.5 = 0xC120 0000, 0.1 = 0x3ECC CCCD (bytes little-endian per word).
    raw = np.array([
        [0x80, 0x40, 0x00, 0x00],
        [0x20, 0xC1, 0x00, 0x00],
        [0xCC, 0x3E, 0xCD, 0xCC],
        [0x00, 0x00, 0x00, 0x00],
    ], dtype=np.uint8)
    np.testing.assert_allclose(dec_to_float(raw), [1.0, -2.5, 0.1, 0.0], rtol=1e-7)


def test_dec_reserved_operand_is_nan():
    assert np.isnan(dec_to_float(np.array([0x00, 0x80, 0x12, 0x34], dtype=np.uint8)))


def test_dec_encode_decode_inverse(rng):
    v = np.concatenate([rng.normal(0, 1000, 500), [0.0, 1.0, -1.0, 0.5, 1e-30, 3e37]])
    np.testing.assert_allclose(dec_to_float(float_to_dec(v)), v, rtol=6e-8)


# ---- the real vendor file ---------------------------------------------------------------

@pytest.mark.shared
@pytest.mark.parametrize("reader", [read_c3d_fallback, read_c3d])
def test_facial_sing_loads(shared_dir, reader):
    m = reader(shared_dir / FACIAL_SING)
    assert m.positions.shape == (3000, 38, 3)
    assert m.n_markers == 38 and len(m.labels) == 38
    assert m.labels[:6] == tuple(f"root-{i}" for i in range(1, 7))
    assert all(lab.startswith("section") for lab in m.labels[6:37])
    assert m.labels[37] == "Unlabeled1"
    assert m.rate == 100.0
    missing = np.isnan(m.positions).any(axis=2)
    assert np.isnan(m.positions).any(axis=2).sum() == np.isnan(m.positions).all(axis=2).sum()
    assert 0.025 < missing.mean() < 0.04  # README: about 3 % missing
    assert missing[:, 37].mean() > 0.9  # Unlabeled1 is nearly empty
    # millimetres: a head is ~ 150-250 mm wide, not 0.2 (m) or 20 (cm)
    head = m.positions[:, :6]
    span = np.nanmax(np.nanmax(head, axis=1) - np.nanmin(head, axis=1), axis=0)
    assert 50.0 < span.max() < 400.0


@pytest.mark.shared
def test_facial_sing_parameters(shared_dir):
    p = read_c3d_parameters((shared_dir / FACIAL_SING).read_bytes())
    assert p.processor == INTEL
    assert "ANALOG" not in p.groups
    assert p.get("POINT", "UNITS") == "mm"
    assert not p.clean  # LABELS has no description byte: the "minor error"
    assert any("LABELS" in msg for msg in p.irregular)


# ---- processors and formats, against the known positions -------------------------------

@pytest.mark.parametrize("processor", [INTEL, DEC, MIPS])
@pytest.mark.parametrize("scale", [-1.0, 0.05])
@pytest.mark.parametrize("with_analog", [False, True])
def test_fallback_reads_every_layout(tmp_path, c3d_builder, positions, rng, processor, scale,
                                     with_analog):
    analog = rng.normal(0, 500, size=(positions.shape[0] * 4, 3)) if with_analog else None
    path = tmp_path / "x.c3d"
    path.write_bytes(c3d_builder(positions, _labels(6), 120.0, processor=processor, scale=scale,
                                 analog=analog, analog_per_frame=4))
    m = read_c3d_fallback(path)
    assert m.labels == tuple(_labels(6))
    assert m.rate == 120.0
    np.testing.assert_array_equal(np.isnan(m.positions), np.isnan(positions))
    atol = 1e-3 if scale < 0 else scale / 2 + 1e-9  # float32, or integer quantisation
    np.testing.assert_allclose(m.positions, positions, atol=atol, equal_nan=True)


@pytest.mark.parametrize("processor", [INTEL, DEC])
@pytest.mark.parametrize("scale", [-1.0, 0.05])
@pytest.mark.parametrize("with_analog", [False, True])
def test_fallback_agrees_with_ezc3d(tmp_path, c3d_builder, positions, rng, processor, scale,
                                    with_analog):
    """ezc3d reads Intel and DEC files (not MIPS): both readers must agree exactly."""
    analog = rng.normal(0, 500, size=(positions.shape[0] * 2, 4)) if with_analog else None
    path = tmp_path / "x.c3d"
    path.write_bytes(c3d_builder(positions, _labels(6), 250.0, processor=processor, scale=scale,
                                 analog=analog, analog_per_frame=2))
    ours = read_c3d_fallback(path)
    theirs = _read_c3d_ezc3d(path)
    assert ours.labels == theirs.labels
    assert ours.rate == theirs.rate
    np.testing.assert_array_equal(ours.positions, theirs.positions)


def test_fallback_agrees_with_ezc3d_written_files(tmp_path, positions):
    """Files ezc3d writes itself, with and without analog channels."""
    import ezc3d

    m = Markers(positions, tuple(_labels(6)), 100.0)
    plain = tmp_path / "plain.c3d"
    write_c3d(plain, m)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = _labels(6)
    pts = np.ones((4, 6, positions.shape[0]))
    pts[:3] = positions.transpose(2, 1, 0)
    c["data"]["points"] = pts
    c["parameters"]["ANALOG"]["RATE"]["value"] = [1000.0]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = ["emg1", "emg2"]
    c["data"]["analogs"] = np.arange(2 * 10 * positions.shape[0], dtype=float).reshape(1, 2, -1)
    analog = tmp_path / "analog.c3d"
    c.write(str(analog))
    for path in (plain, analog):
        ours = read_c3d_fallback(path)
        theirs = _read_c3d_ezc3d(path)
        assert ours.labels == theirs.labels
        np.testing.assert_array_equal(ours.positions, theirs.positions)
    layout = c3d_layout(analog.read_bytes())
    assert layout.frame_bytes == 6 * 16 + 20 * 4  # 6 points + 2 channels x 10 subframes


def test_mips_goes_to_fallback_through_read_c3d(tmp_path, c3d_builder, positions):
    path = tmp_path / "sgi.c3d"
    path.write_bytes(c3d_builder(positions, _labels(6), 60.0, processor=MIPS))
    m = read_c3d(path)
    np.testing.assert_allclose(m.positions, positions, atol=1e-3, equal_nan=True)


# ---- vendor quirks ----------------------------------------------------------------------

def test_more_than_255_labels(tmp_path, c3d_builder, rng):
    pos = rng.normal(size=(3, 300, 3))
    labels = [f"p{i:03d}" for i in range(300)]
    path = tmp_path / "many.c3d"
    path.write_bytes(c3d_builder(pos, labels, 100.0))
    p = read_c3d_parameters(path.read_bytes())
    assert len(p.get("POINT", "LABELS")) == 255 and len(p.get("POINT", "LABELS2")) == 45
    for reader in (read_c3d_fallback, read_c3d):
        assert reader(path).labels == tuple(labels)


def test_no_analog_group_and_no_description_bytes(tmp_path, c3d_builder, positions):
    path = tmp_path / "vendor.c3d"
    path.write_bytes(c3d_builder(positions, _labels(6), 100.0, analog_group=False,
                                 desc_bytes=False))
    p = read_c3d_parameters(path.read_bytes())
    assert not p.clean and not p.skipped
    m = read_c3d(path)
    np.testing.assert_allclose(m.positions, positions, atol=1e-3, equal_nan=True)


def test_unreadable_parameter_is_skipped(tmp_path, c3d_builder, positions):
    good = c3d_builder(positions, _labels(6), 100.0)
    # A POINT parameter of unknown type 7, linked correctly to the next record.
    name = b"WEIRD"
    body = bytes([7, 1, 2]) + b"\x01\x02" + b"\x00"
    record = struct.pack("bb", len(name), 1) + name + struct.pack("<H", 2 + len(body)) + body
    # Keep the data section where DATA_START says: the parameter section has room to spare.
    psec_end = 512 + 512 * good[514]
    blob = good[516:psec_end].rstrip(b"\x00")
    assert len(blob) + len(record) + 4 <= 512 * good[514]
    psec = (good[512:516] + record + blob).ljust(psec_end - 512, b"\x00")
    path = tmp_path / "weird.c3d"
    path.write_bytes(good[:512] + psec + good[psec_end:])
    p = read_c3d_parameters(path.read_bytes())
    assert any("WEIRD" in s for s in p.skipped)
    assert p.get("POINT", "USED") == 6
    m = read_c3d(path)
    np.testing.assert_allclose(m.positions, positions, atol=1e-3, equal_nan=True)


def test_int_data_invalid_residual(tmp_path, c3d_builder):
    pos = np.full((3, 2, 3), 12.5)
    pos[1, 1] = np.nan
    path = tmp_path / "int.c3d"
    path.write_bytes(c3d_builder(pos, ["a", "b"], 100.0, scale=0.5))
    m = read_c3d_fallback(path)
    assert np.isnan(m.positions[1, 1]).all()
    np.testing.assert_allclose(m.positions[0], 12.5)


def test_fallback_truncated(tmp_path, c3d_builder, positions):
    data = c3d_builder(positions, _labels(6), 100.0)
    path = tmp_path / "cut.c3d"
    path.write_bytes(data[: len(data) - 1024])
    with pytest.raises(InputError, match="truncated"):
        read_c3d_fallback(path)
