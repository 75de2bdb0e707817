"""A tolerant C3D reader in pure numpy/struct, for vendor files strict readers refuse.

It reads the header, walks the parameter section record by record (skipping any
record it cannot decode instead of failing), and reads the 3D point data of
Intel (processor 84, little-endian IEEE), DEC (85, VAX F-float) and MIPS/SGI
(86, big-endian IEEE) files, in float (``POINT:SCALE`` < 0) or scaled-integer
form, skipping the analog samples stored after each frame's points.

C3D layout used here (c3d.org, "The C3D File Format User Guide"):

- the file is made of 512-byte blocks; block 1 is the header, whose byte 0
  gives the first parameter block and byte 1 is the key 0x50;
- header words (16-bit, 1-based): 2 points, 3 analog words per frame, 4 first
  frame, 5 last frame, 7-8 scale (float), 9 data start block, 11-12 frame rate;
- parameter section: 4 bytes (reserved, 0x50, number of blocks, processor
  type), then group and parameter records linked by a 16-bit "next" offset;
- data: per frame, ``n_points`` × (x, y, z, residual word) then the analog
  words; a negative residual word marks an invalid (occluded) sample.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lsfcorpus.errors import InputError
from lsfcorpus.io.markertake import (
    C3D_UNITS_HINT,
    Markers,
    check_rate,
    finish_markers,
    unit_factor,
)

__all__ = [
    "C3DLayout",
    "C3DParameters",
    "c3d_layout",
    "dec_to_float",
    "decode_points",
    "float_to_dec",
    "read_c3d_fallback",
    "read_c3d_parameters",
]

INTEL, DEC, MIPS = 84, 85, 86
#: Most analog samples per point frame a strict reader is given (e.g. 100 kHz at 100 Hz).
MAX_ANALOG_PER_FRAME = 1000
_BLOCK = 512
_NAME = re.compile(r"^[A-Z0-9_]+$")


def dec_to_float(raw: np.ndarray) -> np.ndarray:
    """Convert DEC (VAX F-floating) numbers to float64.

    Parameters
    ----------
    raw : ndarray of uint8, shape (..., 4)
        The four bytes of each number as stored in the file.

    Returns
    -------
    ndarray of float64, shape (...)
        The values. VAX has no Inf/NaN; the reserved operand (sign set, exponent
        0) becomes NaN, and exponent 0 with sign clear is 0.

    Notes
    -----
    A VAX F-float is two little-endian 16-bit words; the first holds the sign
    (bit 15), an excess-128 exponent (bits 14-7) and the top 7 fraction bits,
    the second the low 16 fraction bits. The value is
    ``(-1)**s * 0.1f (binary) * 2**(e - 128)``, i.e. ``(0.5 + f / 2**24) * 2**(e-128)``.

    Examples
    --------
    >>> dec_to_float(np.array([0x80, 0x40, 0, 0], dtype=np.uint8))  # 1.0
    array(1.)
    """
    b = np.asarray(raw, dtype=np.uint32)
    w0 = b[..., 0] | (b[..., 1] << 8)
    w1 = b[..., 2] | (b[..., 3] << 8)
    sign = (w0 >> 15) & 1
    exp = (w0 >> 7) & 0xFF
    frac = ((w0 & 0x7F) << 16) | w1
    mant = 0.5 + frac.astype(np.float64) / float(1 << 24)
    val = np.ldexp(mant, exp.astype(np.int64) - 128)
    val = np.where(sign == 1, -val, val)
    val = np.where(exp == 0, np.where(sign == 1, np.nan, 0.0), val)
    return val


def float_to_dec(values: np.ndarray) -> np.ndarray:
    """Encode float values as DEC (VAX F-floating) bytes, the inverse of :func:`dec_to_float`.

    Parameters
    ----------
    values : array_like of float, shape (...)
        Finite values (NaN is encoded as the reserved operand).

    Returns
    -------
    ndarray of uint8, shape (..., 4)
    """
    v = np.asarray(values, dtype=np.float64)
    sign = (np.signbit(v) & ~np.isnan(v)).astype(np.uint32)
    mant, exp = np.frexp(np.where(np.isfinite(v), np.abs(v), 0.0))  # mant in [0.5, 1)
    e = exp.astype(np.int64) + 128
    frac = np.round((mant - 0.5) * float(1 << 24)).astype(np.int64)
    carry = frac >= (1 << 23)
    frac = np.where(carry, 0, frac)
    e = np.where(carry, e + 1, e)
    zero = (v == 0) | (e <= 0)
    e = np.clip(e, 0, 255).astype(np.uint32)
    frac = frac.astype(np.uint32)
    w0 = (sign << 15) | (e << 7) | (frac >> 16)
    w1 = frac & 0xFFFF
    w0 = np.where(zero, 0, w0)
    w1 = np.where(zero, 0, w1)
    w0 = np.where(np.isnan(v), 1 << 15, w0)
    out = np.stack([w0 & 0xFF, w0 >> 8, w1 & 0xFF, w1 >> 8], axis=-1)
    return out.astype(np.uint8)


@dataclass
class C3DParameters:
    """Decoded header and parameters of a C3D file.

    Attributes
    ----------
    processor : int
        84 (Intel), 85 (DEC) or 86 (MIPS).
    header : dict
        ``n_points``, ``analog_words``, ``first_frame``, ``last_frame``, ``scale``,
        ``data_start``, ``rate``.
    groups : dict of dict
        ``groups[GROUP][PARAM]`` -> decoded value (str, list of str, int, float or
        ndarray), names upper-case.
    skipped : list of str
        Records that could not be decoded and were skipped.
    clean : bool
        True when every record decoded, every record's length matches its link,
        no name repeats, every parameter has its group, and the walk ended on a
        terminating record inside the parameter section. Only such files are
        handed to strict readers (ezc3d crashes or loops on some corrupt ones).
    irregular : list of str
        Deviations from the format that were tolerated (they make ``clean`` False).
    locations : dict
        ``locations[(GROUP, PARAM)]`` -> ``(offset, type, dims)``: where each decoded
        parameter's data starts in the file (for tools that edit a file in place).
    """

    processor: int
    header: dict
    groups: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)
    clean: bool = False
    irregular: list = field(default_factory=list)
    locations: dict = field(default_factory=dict)

    def get(self, group: str, name: str, default=None):
        """Return ``groups[group][name]`` or ``default``."""
        return self.groups.get(group, {}).get(name, default)


def _endian(processor: int) -> str:
    return ">" if processor == MIPS else "<"


def _decode_floats(raw: bytes, processor: int) -> np.ndarray:
    if processor == DEC:
        return dec_to_float(np.frombuffer(raw, dtype=np.uint8).reshape(-1, 4))
    with np.errstate(invalid="ignore"):  # signalling NaNs in corrupt files
        return np.frombuffer(raw, dtype=_endian(processor) + "f4").astype(np.float64)


def _scalar_float(raw: bytes, processor: int) -> float:
    return float(_decode_floats(raw, processor)[0])


def _read_header(buf: bytes, processor: int) -> dict:
    e = _endian(processor)
    words = struct.unpack(e + "10H", buf[2:22])  # words 2..11 (1-based)
    n_points, analog_words, first, last, _gap = words[0:5]
    scale = _scalar_float(buf[12:16], processor)
    data_start = words[7]
    rate = _scalar_float(buf[20:24], processor)
    return {
        "n_points": int(n_points),
        "analog_words": int(analog_words),
        "first_frame": int(first),
        "last_frame": int(last),
        "scale": scale,
        "data_start": int(data_start),
        "rate": rate,
    }


def _decode_value(ptype: int, dims: tuple[int, ...], raw: bytes, processor: int):
    e = _endian(processor)
    if ptype == -1:
        if not dims:
            return raw.decode("latin-1")
        if len(dims) == 1:
            return raw.decode("latin-1").rstrip(" \x00")
        width = dims[0]
        count = int(np.prod(dims[1:]))
        return [raw[i * width:(i + 1) * width].decode("latin-1").rstrip(" \x00")
                for i in range(count)]
    if ptype == 1:
        arr = np.frombuffer(raw, dtype=np.uint8).astype(np.int64)
    elif ptype == 2:
        arr = np.frombuffer(raw, dtype=e + "i2").astype(np.int64)
    elif ptype == 4:
        arr = _decode_floats(raw, processor)
    else:  # pragma: no cover - guarded by the caller
        raise ValueError(f"parameter type {ptype}")
    if not dims:
        return arr[0].item()
    return arr.reshape(tuple(reversed(dims)))  # C3D is column-major (first dim fastest)


def read_c3d_parameters(buf: bytes, path: str | Path | None = None) -> C3DParameters:
    """Decode the header and parameter section of a C3D file held in ``buf``.

    Records whose type, dimensions or data cannot be decoded are skipped (and
    listed in ``skipped``); the walk stops at a zero "next" offset, at the end
    of the parameter section, or at a link that points backwards.

    The steps: find the parameter section (:func:`_parameter_section`), read the
    header in the processor's number format, walk the group and parameter records
    (:func:`_walk_records`), then name the groups and judge the file ``clean``
    (:func:`_collect`).

    Raises
    ------
    InputError
        If the file is too short or is not a C3D file (no 0x50 key).
    """
    pstart, pend, processor = _parameter_section(buf, path)
    known = processor in (INTEL, DEC, MIPS)
    if not known:
        processor = INTEL  # unknown: assume the most common layout
    out = C3DParameters(processor=processor, header=_read_header(buf, processor))
    walk = _Walk(tail=pend)
    if not known:
        walk.irregular.append(f"unknown processor type {buf[pstart + 3]}")
    _walk_records(buf, pstart + 4, pend, processor, walk)
    return _collect(out, walk, buf, pend)


def _parameter_section(buf: bytes, path: str | Path | None) -> tuple[int, int, int]:
    """``(start, end, processor byte)`` of the parameter section, from the header's pointer
    and the section's own block count (at least one block, at most the file)."""
    if len(buf) < 2 * _BLOCK:
        raise InputError(path, "header", f"{len(buf)} bytes: too short for a C3D file",
                         "re-export the C3D (it may be truncated)")
    first_block = buf[0]
    if buf[1] != 0x50 or first_block < 2:
        raise InputError(path, "header", "not a C3D file (header key byte is not 0x50)",
                         "give a .c3d file exported by the capture software")
    pstart = (first_block - 1) * _BLOCK
    if pstart + 4 > len(buf):
        raise InputError(path, "header", "parameter section lies past the end of the file",
                         "re-export the C3D (it is truncated or corrupt)")
    n_blocks = buf[pstart + 2]
    pend = min(len(buf), pstart + max(int(n_blocks), 1) * _BLOCK)
    return pstart, pend, buf[pstart + 3]


@dataclass
class _Walk:
    """What the walk over the parameter records has found so far.

    ``names`` maps group ids to group names, ``params`` group ids to their decoded
    parameters, ``where`` ``(group id, name)`` to ``(data offset, type, dims)``;
    ``ended`` is True when the walk stopped on a terminating record, ``tail`` is then
    where the records end (bytes after it must be zero).
    """

    tail: int
    names: dict[int, str] = field(default_factory=dict)
    params: dict[int, dict] = field(default_factory=dict)
    where: dict[tuple[int, str], tuple] = field(default_factory=dict)
    irregular: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    ended: bool = False


def _walk_records(buf: bytes, pos: int, pend: int, processor: int, walk: _Walk) -> None:
    """Follow the records' "next" links from ``pos`` to the end of the section.

    A record is a signed name length (0 ends the section), a signed group id (< 0 a
    group, > 0 a parameter of that group), the name, a 16-bit link to the next record
    (0: this is the last) and a body. A body that cannot be decoded is skipped; the walk
    stops at the last record, a link pointing backwards or out of the section, or after
    100,000 records.
    """
    e = _endian(processor)
    guard = 0
    while pos + 4 <= pend and guard < 100_000:
        guard += 1
        nchar, gid = struct.unpack_from("bb", buf, pos)
        if nchar == 0:
            walk.ended, walk.tail = True, pos
            return
        name, off_pos = _record_name(buf, pos, nchar, walk.irregular)
        if off_pos + 2 > pend:
            return
        offset = struct.unpack_from(e + "H", buf, off_pos)[0]
        nxt = off_pos + offset if offset else pend
        used = None
        try:
            body = buf[off_pos + 2:min(nxt, pend) if offset else pend]
            used = _record_body(body, gid, name, off_pos + 2, processor, walk)
            if offset and offset != 2 + used:
                walk.irregular.append(f"{name}: record length {2 + used} but link {offset}")
        except (ValueError, IndexError, struct.error, UnicodeDecodeError) as exc:
            walk.skipped.append(f"{name} ({exc})")
        if not offset:
            walk.ended = True
            walk.tail = off_pos + 2 + used if used is not None else pend
            return
        if nxt <= pos or nxt > pend:
            return
        pos = nxt


def _record_name(buf: bytes, pos: int, nchar: int, irregular: list[str]) -> tuple[str, int]:
    """The record's name (upper-case, stripped) and the offset of its link just after it."""
    n = abs(nchar)
    raw_name = buf[pos + 2:pos + 2 + n].decode("latin-1")
    if not _NAME.match(raw_name):
        irregular.append(f"name {raw_name!r} is not upper-case A-Z, 0-9, _")
    return raw_name.strip().upper(), pos + 2 + n


def _record_body(body: bytes, gid: int, name: str, body_at: int, processor: int,
                 walk: _Walk) -> int:
    """Decode a group (``gid`` < 0) or parameter (``gid`` > 0) record's body into ``walk``;
    the bytes it uses. ValueError, IndexError or struct.error when it cannot be decoded."""
    if gid < 0:
        return _group_record(body, -gid, name, walk)
    if gid > 0:
        return _parameter_record(body, gid, name, body_at, processor, walk)
    raise ValueError("group id 0")


def _group_record(body: bytes, gid: int, name: str, walk: _Walk) -> int:
    """A group: its name under ``gid``; the body is its description (length byte first)."""
    if gid in walk.names:
        walk.irregular.append(f"group id {gid} defined twice")
    walk.names[gid] = name
    if body and body[0] > 127:
        walk.irregular.append(f"{name}: description length {body[0]} > 127")
    return 1 + body[0] if body else 0


def _parameter_record(body: bytes, gid: int, name: str, body_at: int, processor: int,
                      walk: _Walk) -> int:
    """A parameter of group ``gid``: its typed value and where its data lies, then its
    description."""
    ptype, dims, raw = _typed_data(body)
    group = walk.params.setdefault(gid, {})
    if name in group:
        walk.irregular.append(f"parameter {name} defined twice")
    group[name] = _decode_value(ptype, dims, raw, processor)
    walk.where[(gid, name)] = (body_at + 2 + len(dims), ptype, dims)
    return _description_end(body, 2 + len(dims) + len(raw), name, walk.irregular)


def _typed_data(body: bytes) -> tuple[int, tuple[int, ...], bytes]:
    """``(type, dims, data bytes)`` of a parameter body: type -1 (char), 1 (byte), 2 (int16)
    or 4 (float), the dimension count and dimensions, then the data they size."""
    ptype = struct.unpack_from("b", body, 0)[0]
    ndims = body[1]
    if ptype not in (-1, 1, 2, 4):
        raise ValueError(f"type {ptype}")
    dims = tuple(body[2:2 + ndims])
    if len(dims) != ndims:
        raise ValueError("dimensions past the record")
    size = abs(ptype) * (int(np.prod(dims)) if ndims else 1)
    raw = body[2 + ndims:2 + ndims + size]
    if len(raw) != size:
        raise ValueError("data past the record")
    return ptype, dims, raw


def _description_end(body: bytes, used: int, name: str, irregular: list[str]) -> int:
    """The bytes used once the description (a length byte, then the text) after ``used``
    is counted; a missing length byte is irregular."""
    if used < len(body):
        if body[used] > 127:
            irregular.append(f"{name}: description length {body[used]} > 127")
        return used + 1 + body[used]
    irregular.append(f"{name}: no description length byte")
    return used


def _collect(out: C3DParameters, walk: _Walk, buf: bytes, pend: int) -> C3DParameters:
    """``out`` with the walk's parameters under their group names (``GROUP<id>`` for a
    group never defined), where they lie, what was skipped and whether the file is
    ``clean``."""
    if walk.ended and any(buf[walk.tail:pend]):
        walk.irregular.append("non-zero bytes after the last parameter")
    orphans = [g for g in walk.params if g not in walk.names]
    out.skipped = walk.skipped
    out.clean = walk.ended and not walk.skipped and not walk.irregular and not orphans
    out.irregular = walk.irregular
    for gid, plist in walk.params.items():
        gname = walk.names.get(gid, f"GROUP{gid}")
        out.groups.setdefault(gname, {}).update(plist)
    out.locations = {(walk.names.get(g, f"GROUP{g}"), n): loc for (g, n), loc in walk.where.items()}
    return out


def _as_int(value, default: int | None = None) -> int | None:
    """First element of an int/float parameter, or ``default``."""
    if value is None or isinstance(value, (str, list)):
        return default
    arr = np.asarray(value).ravel()
    if arr.size == 0 or not np.isfinite(arr[0]):
        return default
    return int(arr[0])


def _as_float(value, default: float | None = None) -> float | None:
    if value is None or isinstance(value, (str, list)):
        return default
    arr = np.asarray(value, dtype=np.float64).ravel()
    if arr.size == 0 or not np.isfinite(arr[0]):
        return default
    return float(arr[0])


def _labels(p: C3DParameters, n_points: int) -> list[str]:
    labels: list[str] = []
    k = 1
    while len(labels) < n_points:
        key = "LABELS" if k == 1 else f"LABELS{k}"
        value = p.get("POINT", key)
        if value is None:
            break
        labels.extend([value] if isinstance(value, str) else list(value) if isinstance(
            value, list) else [])
        k += 1
    labels = [str(lab).strip() for lab in labels[:n_points]]
    labels += [""] * (n_points - len(labels))
    return [lab if lab else f"POINT{i + 1}" for i, lab in enumerate(labels)]


@dataclass
class C3DLayout:
    """Where and how a C3D file stores its 3D points (all sizes in bytes).

    Attributes
    ----------
    params : C3DParameters
    n_points, n_frames : int
    is_float : bool
        Float data (``POINT:SCALE`` < 0) or scaled 16-bit integers.
    scale : float
        ``POINT:SCALE`` (mm per integer unit for integer data, before ``to_mm``).
    rate : float
        Frame rate, Hz.
    to_mm : float
        Factor from ``POINT:UNITS`` to millimetres.
    offset, frame_bytes, point_bytes : int
        Start of the data section, bytes per frame (points + analog), bytes of
        points per frame.
    labels : list of str
    strict_ok : bool
        The parameters are ``clean`` and agree with the header (points, frames,
        scale, rate, data start, analog words) and label every point: the file
        can safely go to a strict reader.
    """

    params: C3DParameters
    n_points: int
    n_frames: int
    is_float: bool
    scale: float
    rate: float
    to_mm: float
    offset: int
    frame_bytes: int
    point_bytes: int
    labels: list
    strict_ok: bool = False


def c3d_layout(buf: bytes, path: str | Path | None = None, size: int | None = None) -> C3DLayout:
    """Decode a C3D file's header and parameters and check that its data is all there.

    ``buf`` is the file, or (with ``size``, the file's length in bytes) its first blocks up to
    the end of the parameter section: enough to read the layout without the samples.

    Raises
    ------
    InputError
        Not a C3D, no points, zero frames, no valid rate, unknown units, or a data
        section shorter than the frames it announces (truncated file).
    """
    p = read_c3d_parameters(buf, path)
    n_points, scale, rate, to_mm = _point_format(p, path)
    offset = _data_offset(p, path)
    word = 4 if scale < 0 else 2
    point_bytes = n_points * 4 * word
    available = max((len(buf) if size is None else size) - offset, 0)
    n_frames, frames_param = _frame_count(p, path)
    analog_words, candidates = _analog_words(p, rate, point_bytes, word, n_frames, available)
    frame_bytes = point_bytes + analog_words * word
    if frame_bytes * n_frames > available:
        got = available // frame_bytes if frame_bytes else 0
        raise InputError(path, "data",
                         f"truncated: the file holds {got} of {n_frames} frames",
                         "re-export or re-copy the C3D file")
    strict_ok = _strict_ok(p, n_points, rate, frames_param, analog_words, candidates)
    return C3DLayout(p, n_points, n_frames, scale < 0, float(scale), float(rate), to_mm,
                     offset, frame_bytes, point_bytes, _labels(p, n_points), strict_ok)


def _point_format(p: C3DParameters, path: str | Path | None) -> tuple[int, float, float, float]:
    """``(n_points, scale, rate, to_mm)`` from the POINT group, the header filling gaps."""
    h = p.header
    n_points = _as_int(p.get("POINT", "USED"), None)
    n_points = h["n_points"] if n_points is None else n_points & 0xFFFF
    if n_points <= 0:
        raise InputError(path, "POINT:USED", "the file holds no 3D points",
                         "export the take with its marker trajectories")
    scale = _as_float(p.get("POINT", "SCALE"), None)
    scale = h["scale"] if scale is None or scale == 0 else scale
    if not np.isfinite(scale) or scale == 0:
        raise InputError(path, "POINT:SCALE", f"invalid scale factor {scale!r}",
                         "re-export the C3D")
    rate = _as_float(p.get("POINT", "RATE"), None)
    rate = h["rate"] if rate is None or not rate > 0 else rate
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(path, "POINT:RATE", f"no valid frame rate ({rate!r})",
                         "set POINT:RATE in the capture software's export")
    check_rate(rate, path, "POINT:RATE",
               "set POINT:RATE in the capture software's export (the file may be corrupt)")
    if h["n_points"] and h["n_points"] != n_points:
        raise InputError(path, "POINT:USED",
                         f"{n_points} points, but the header says {h['n_points']}",
                         "re-export the C3D (its header and parameters disagree)")
    units = p.get("POINT", "UNITS")
    if isinstance(units, list):
        units = units[0] if units else "mm"
    if not isinstance(units, str):
        units = "mm"
    return n_points, scale, rate, unit_factor(units.strip() or "mm", path, "POINT:UNITS")


def _data_offset(p: C3DParameters, path: str | Path | None) -> int:
    """Byte offset of the data section (``POINT:DATA_START``, else the header's block)."""
    data_start = _as_int(p.get("POINT", "DATA_START"), None)
    data_start = data_start & 0xFFFF if data_start else p.header["data_start"]
    if data_start < 2:
        raise InputError(path, "POINT:DATA_START", f"invalid data start block {data_start}",
                         "re-export the C3D")
    return (data_start - 1) * _BLOCK


def _frame_count(p: C3DParameters, path: str | Path | None) -> tuple[int, int | None]:
    """Number of frames (header, or ``POINT:FRAMES`` for long takes) and ``POINT:FRAMES``."""
    h = p.header
    n_frames = h["last_frame"] - h["first_frame"] + 1
    frames_param = _as_int(p.get("POINT", "FRAMES"), None)
    if frames_param is not None and frames_param < 0:
        frames_param += 1 << 16  # stored as signed int16, meant unsigned
    if (n_frames <= 0 or h["last_frame"] == 0xFFFF) and frames_param:
        n_frames = frames_param  # long takes: the 16-bit header frame number saturates
    elif frames_param and frames_param != n_frames:
        raise InputError(path, "POINT:FRAMES",
                         f"{frames_param} frames, but the header's first and last frame "
                         f"({h['first_frame']}, {h['last_frame']}) make {n_frames}",
                         "re-export the C3D (its header and parameters disagree)")
    if n_frames <= 0:
        raise InputError(path, "header", "the file holds zero frames",
                         "export the take with its frames")
    return n_frames, frames_param


def _analog_words(p: C3DParameters, rate: float, point_bytes: int, word: int, n_frames: int,
                  available: int) -> tuple[int, list[int]]:
    """Analog words per frame, and the candidates tried.

    The candidates are the header's count and ``ANALOG:USED`` × samples per frame; the first
    that fits the file is taken (the header's when none does).
    """
    candidates = [p.header["analog_words"]]
    a_used = _as_int(p.get("ANALOG", "USED"), None)
    a_rate = _as_float(p.get("ANALOG", "RATE"), None)
    if a_used and a_used > 0 and a_rate and a_rate > 0:
        candidates.append(int(a_used * round(a_rate / rate)))
    for cand in candidates:
        if (point_bytes + cand * word) * n_frames <= available:
            return cand, candidates
    return candidates[0], candidates


def _strict_ok(p: C3DParameters, n_points: int, rate: float, frames_param: int | None,
               analog_words: int, candidates: list[int]) -> bool:
    """Whether a strict reader (ezc3d) can be given the file: the parameters are clean, well
    formed and agree with the header (see :attr:`C3DLayout.strict_ok`)."""
    h = p.header
    n_labels = sum(len(v) if isinstance(v, list) else 1
                   for k, v in p.groups.get("POINT", {}).items()
                   if k == "LABELS" or (k.startswith("LABELS") and k[6:].isdigit()))

    def agree(name: str, header_value: float, group: str = "POINT") -> bool:
        value = _as_float(p.get(group, name), None)
        return value is None or value == header_value

    def has(group: str, name: str, size: int) -> bool:
        value = p.get(group, name)
        if value is None:
            return False
        return size <= (len(value) if isinstance(value, list) else np.asarray(value).size)

    def scalar(group: str, name: str, required: bool) -> bool:
        value = p.get(group, name)
        if value is None:
            return not required
        return not isinstance(value, (str, list)) and np.asarray(value).size == 1

    # What a strict reader needs, well formed (ezc3d crashes when some are missing).
    point_ok = all(scalar("POINT", n, True) for n in ("USED", "SCALE", "RATE", "DATA_START")) \
        and scalar("POINT", "FRAMES", False) and has("POINT", "LABELS", 1)
    analog_ok = True
    if "ANALOG" in p.groups:
        n_analog = _as_int(p.get("ANALOG", "USED"), -1)
        analog_ok = (all(scalar("ANALOG", n, True) for n in ("USED", "RATE", "GEN_SCALE"))
                     and n_analog is not None and n_analog >= 0
                     and all(has("ANALOG", n, n_analog) for n in ("SCALE", "OFFSET", "LABELS")))
        # A sample rate no analog device has makes ezc3d loop over billions of empty
        # subframes (ANALOG:RATE = 2^31 with no channel: 10-14 s instead of 0.15 s).
        a_ratio = (_as_float(p.get("ANALOG", "RATE"), -1.0) or 0.0) / rate
        analog_ok = analog_ok and 0 <= a_ratio <= MAX_ANALOG_PER_FRAME
    others_ok = all(_as_int(p.get(g, "USED"), 0) == 0 and scalar(g, "USED", False)
                    for g in ("ROTATION", "FORCE_PLATFORM"))
    return bool(
        p.clean
        and point_ok
        and analog_ok
        and others_ok
        and h["n_points"] == n_points
        and n_labels >= n_points
        and agree("SCALE", h["scale"])
        and agree("RATE", h["rate"])
        and agree("DATA_START", h["data_start"])
        and (frames_param is None or frames_param == h["last_frame"] - h["first_frame"] + 1)
        and h["last_frame"] >= h["first_frame"] >= 1
        and analog_words == h["analog_words"]
        and (len(candidates) == 1 or candidates[1] == h["analog_words"])
    )


def decode_points(buf: bytes, layout: C3DLayout) -> np.ndarray:
    """Decode the 3D points of a C3D file.

    Returns
    -------
    ndarray, shape (n_frames, n_points, 3)
        Positions in mm, NaN where the residual word is negative.
    """
    with np.errstate(all="ignore"):  # corrupt files: signalling NaNs, overflow to inf
        return _decode_points(buf, layout)


def _decode_points(buf: bytes, layout: C3DLayout) -> np.ndarray:
    n_frames, n_points = layout.n_frames, layout.n_points
    processor = layout.params.processor
    raw = np.frombuffer(buf, dtype=np.uint8, count=layout.frame_bytes * n_frames,
                        offset=layout.offset).reshape(n_frames, layout.frame_bytes)
    raw = np.ascontiguousarray(raw[:, :layout.point_bytes])
    e = _endian(processor)
    if layout.is_float:
        if processor == DEC:
            vals = dec_to_float(raw.reshape(n_frames, n_points, 4, 4))
        else:
            vals = raw.view(e + "f4").astype(np.float64).reshape(n_frames, n_points, 4)
        xyz = vals[..., :3]
    else:
        vals = raw.view(e + "i2").astype(np.float64).reshape(n_frames, n_points, 4)
        xyz = vals[..., :3] * layout.scale
    invalid = ~(vals[..., 3] >= 0)  # negative residual word (or NaN): not a valid sample
    positions = xyz * layout.to_mm
    positions[invalid] = np.nan
    return positions


def read_c3d_fallback(path: str | Path, buf: bytes | None = None) -> Markers:
    """Read the 3D points of a C3D file without ezc3d.

    Parameters
    ----------
    path : str or Path
        The ``.c3d`` file.
    buf : bytes, optional
        The file's content, if already read.

    Returns
    -------
    lsfcorpus.io.markers.Markers
        Positions ``(n_frames, n_points, 3)`` in mm, NaN where the residual
        word is negative (or the sample is not finite); labels from
        ``POINT:LABELS`` (+ ``LABELS2`` …); rate from ``POINT:RATE`` (header
        rate when absent).

    Raises
    ------
    InputError
        If the file is not a C3D, is truncated, or holds no points or frames.
    """
    path = Path(path)
    if buf is None:
        try:
            buf = path.read_bytes()
        except OSError as exc:
            raise InputError(path, None, f"cannot read the file ({exc.strerror})",
                             "check the path and permissions") from None
    layout = c3d_layout(buf, path)
    return finish_markers(decode_points(buf, layout), layout.labels, layout.rate, path,
                          rate_field="POINT:RATE", units_hint=C3D_UNITS_HINT)
