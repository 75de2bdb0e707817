"""Helpers for the io tests: a byte-level C3D builder for every processor and data format.

ezc3d writes only Intel float files; the tolerant reader must also read DEC (VAX
float), MIPS (big-endian), integer-scaled and analog-carrying files, so the
tests build those byte by byte from the C3D specification.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np
import pytest

from lsfcorpus.io.c3dfallback import DEC, INTEL, MIPS, float_to_dec

__all__ = ["build_c3d"]


def _end(processor: int) -> str:
    return ">" if processor == MIPS else "<"


def _floats(values, processor: int) -> bytes:
    v = np.asarray(values, dtype=np.float64).ravel()
    if processor == DEC:
        return float_to_dec(v).tobytes()
    return v.astype(_end(processor) + "f4").tobytes()


def _ints(values, processor: int) -> bytes:
    return np.asarray(values, dtype=np.int64).ravel().astype(_end(processor) + "i2").tobytes()


def _chars(strings: Sequence[str]) -> tuple[tuple[int, ...], bytes]:
    width = max([len(s) for s in strings] + [1])
    return (width, len(strings)), b"".join(s.ljust(width).encode("latin-1") for s in strings)


def build_c3d(
    positions: np.ndarray,
    labels: Sequence[str],
    rate: float,
    *,
    processor: int = INTEL,
    scale: float = -1.0,
    units: str = "mm",
    analog: np.ndarray | None = None,
    analog_per_frame: int = 1,
    analog_group: bool = True,
    desc_bytes: bool = True,
) -> bytes:
    """Build a C3D file from scratch.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_points, 3)
        Coordinates in ``units``; NaN samples are written as invalid (residual -1,
        coordinates 0).
    labels : sequence of str
        Point labels (more than 255 go to ``POINT:LABELS2``).
    rate : float
        Point rate, Hz.
    processor : int
        84 Intel, 85 DEC, 86 MIPS.
    scale : float
        ``POINT:SCALE``: < 0 float data, > 0 16-bit integers times ``scale``.
    analog : ndarray, shape (n_frames * analog_per_frame, n_channels), optional
        Analog samples stored after each frame's points.
    analog_group : bool
        Write the ANALOG group (vendors sometimes leave it out).
    desc_bytes : bool
        Write the description-length byte of each parameter (a vendor error when not).
    """
    pos = np.asarray(positions, dtype=np.float64)
    n_frames, n_points, _ = pos.shape
    e = _end(processor)
    is_float = scale < 0
    n_ch = 0 if analog is None else analog.shape[1]
    analog_words = n_ch * analog_per_frame

    records: list[tuple] = []

    def group(gid: int, name: str) -> None:
        records.append(("g", gid, name))

    def param(gid: int, name: str, ptype: int, dims: tuple[int, ...], data: bytes) -> None:
        records.append(("p", gid, name, ptype, dims, data))

    group(1, "POINT")
    param(1, "USED", 2, (), _ints([n_points], processor))
    param(1, "SCALE", 4, (), _floats([scale], processor))
    param(1, "RATE", 4, (), _floats([rate], processor))
    param(1, "FRAMES", 2, (), _ints([n_frames], processor))
    u_dims, u_data = _chars([units])
    param(1, "UNITS", -1, (u_dims[0],), u_data)
    for k in range(0, max(n_points, 1), 255):
        chunk = list(labels[k:k + 255])
        if not chunk:
            break
        dims, data = _chars(chunk)
        param(1, "LABELS" if k == 0 else f"LABELS{k // 255 + 1}", -1, dims, data)
    if analog_group:
        group(2, "ANALOG")
        param(2, "USED", 2, (), _ints([n_ch], processor))
        param(2, "RATE", 4, (), _floats([rate * analog_per_frame], processor))
        param(2, "GEN_SCALE", 4, (), _floats([1.0], processor))
        param(2, "SCALE", 4, (n_ch,), _floats(np.ones(n_ch), processor))
        param(2, "OFFSET", 2, (n_ch,), _ints(np.zeros(n_ch), processor))
        dims, data = _chars([f"A{i + 1}" for i in range(n_ch)]) if n_ch else ((0, 0), b"")
        param(2, "LABELS", -1, dims, data)
        dims, data = _chars(["V"] * n_ch) if n_ch else ((0, 0), b"")
        param(2, "UNITS", -1, dims, data)

    def encode(rec: tuple, last: bool) -> bytes:
        name = rec[2].encode("latin-1")
        if rec[0] == "g":
            body = b"\x00"
            head = struct.pack("bb", len(name), -rec[1])
        else:
            _, _, _, ptype, dims, data = rec
            body = struct.pack("bB", ptype, len(dims)) + bytes(dims) + data
            if desc_bytes:
                body += b"\x00"
            head = struct.pack("bb", len(name), rec[1])
        offset = 0 if last else 2 + len(body)
        return head + name + struct.pack(e + "H", offset) + body

    # DATA_START depends on the parameter size: encode once with a placeholder.
    param(1, "DATA_START", 2, (), _ints([0], processor))
    for _ in range(2):
        blob = b"".join(encode(r, i == len(records) - 1) for i, r in enumerate(records))
        n_blocks = (4 + len(blob) + 511) // 512
        data_start = 2 + n_blocks
        records[-1] = ("p", 1, "DATA_START", 2, (), _ints([data_start], processor))
    psec = bytes([1, 0x50, n_blocks, processor]) + blob
    psec = psec.ljust(n_blocks * 512, b"\x00")

    header = bytearray(512)
    header[0], header[1] = 2, 0x50
    header[2:12] = struct.pack(e + "5H", n_points, analog_words, 1, n_frames, 10)
    header[12:16] = _floats([scale], processor)
    header[16:20] = struct.pack(e + "2H", data_start, analog_per_frame)
    header[20:24] = _floats([rate], processor)

    invalid = np.isnan(pos).any(axis=2)
    xyz = np.where(invalid[..., None], 0.0, pos)
    res = np.where(invalid, -1.0, 0.0)[..., None]
    if is_float:
        pts = np.concatenate([xyz, res], axis=2).reshape(n_frames, 4 * n_points)
        ana = np.zeros((n_frames, 0)) if analog is None else analog.reshape(n_frames, analog_words)
        frame = np.concatenate([pts, ana], axis=1)
        data = _floats(frame, processor)
    else:
        q = np.rint(xyz / scale)
        pts = np.concatenate([q, res], axis=2).reshape(n_frames, 4 * n_points)
        ana = (np.zeros((n_frames, 0)) if analog is None
               else np.rint(analog).reshape(n_frames, analog_words))
        data = _ints(np.concatenate([pts, ana], axis=1), processor)
    return bytes(header) + psec + data.ljust(-(-len(data) // 512) * 512, b"\x00")


@pytest.fixture(scope="session")
def c3d_builder():
    """The :func:`build_c3d` function."""
    return build_c3d
