"""Helpers of the fault tests: a tiny study, the workflow runner, bad inputs, folder hashes.

Every bad input is made from a good file of the demo study, the way a user's files go bad:
cut short, overwritten, exported without data, edited by hand.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus.io.markers import Markers, read_c3d, write_c3d, write_marker_csv, write_trc
from studykit import BIN, CAPTURES, REPO, TINY, env, make_study, snakemake, snakemake_cmd  # noqa: F401


def start_snakemake(work: Path, *extra: str) -> subprocess.Popen:
    """Start the workflow in its own session (process group), output to ``work/run.log``."""
    with open(work / "run.log", "w") as log:  # the child keeps its own copy of the file
        return subprocess.Popen(
            snakemake_cmd(work, *extra), cwd=REPO.parent, stdout=log, stderr=subprocess.STDOUT,
            env=env(work), start_new_session=True,
        )


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the whole process group of ``proc`` (snakemake, its shells, lsfcorpus)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=30)
    deadline = time.monotonic() + 10
    while group_commands(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.02)


def group_commands(pgid: int) -> list[str]:
    """Command lines of the live processes of process group ``pgid`` (from /proc)."""
    out = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()
            if int(fields[2]) != pgid or fields[0] == "Z":
                continue
            cmd = Path(entry.path, "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
        out.append(cmd)
    return out


def wait_for(pred: Callable[[], bool], timeout: float, interval: float = 0.002) -> bool:
    """Poll ``pred`` until it is true or ``timeout`` seconds pass; return its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval)
    return pred()


def copy_study(study: Path, to: Path) -> Path:
    """A copy of a built study, mtimes kept (Snakemake sees it as up to date)."""
    shutil.copytree(study, to, symlinks=True)
    (to / "run.log").unlink(missing_ok=True)
    return to


def snapshot(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (hidden ones too), by relative path."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            out[p.relative_to(folder).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def visible(snap: dict[str, str]) -> dict[str, str]:
    """The entries of a snapshot that are not hidden (no part of the path starts with '.'),
    e.g. without Snakemake's ``.snakemake_timestamp`` in ``directory()`` outputs."""
    return {k: v for k, v in snap.items() if not any(p.startswith(".") for p in k.split("/"))}


def changes(before: dict[str, str], after: dict[str, str]) -> tuple[set, set, set]:
    """(changed, removed, added) relative paths between two snapshots."""
    changed = {p for p in before.keys() & after.keys() if before[p] != after[p]}
    return changed, before.keys() - after.keys(), after.keys() - before.keys()


def failed_outputs(text: str) -> set[str]:
    """Outputs of the jobs Snakemake reports as failed ("Error in rule ..." blocks)."""
    out: set[str] = set()
    for block in re.split(r"\n(?=Error in rule )", text)[1:]:
        m = re.search(r"^\s+output: (.+)$", block, re.M)
        if m:
            out.update(x.strip() for x in m.group(1).split(","))
    return out


def failed_jobs(text: str) -> set[str]:
    """The rules of the jobs Snakemake reports as failed (``Error in rule X:``)."""
    return set(re.findall(r"^Error in rule (\S+?):", text, re.M))


def error_lines(work: Path) -> dict[str, str]:
    """``lsfcorpus ... error|training failed`` lines of every rule log, by log path."""
    out = {}
    for log in sorted((work / "logs").rglob("*.log")):
        lines = [ln for ln in log.read_text(errors="replace").splitlines()
                 if ln.startswith("lsfcorpus ") and (": error: " in ln or "training failed" in ln)]
        if lines:
            out[log.relative_to(work).as_posix()] = "\n".join(lines)
    return out


# ---- bad inputs -----------------------------------------------------------------------------

def _load_c3d_builder():
    """``build_c3d`` of tests/io/conftest.py (a byte-level C3D writer for odd files)."""
    spec = importlib.util.spec_from_file_location(
        "lsfcorpus_io_test_conftest", REPO / "tests" / "io" / "conftest.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.build_c3d


def write_bad_marker_file(kind: str, good: Path, out_dir: Path) -> Path:
    """Write a bad marker file made from the good C3D ``good``; return its path.

    Kinds: ``truncated`` (cut in the middle of the frames), ``corrupt`` (the header
    overwritten), ``no_points``, ``zero_frames``, ``all_nan``, ``all_inf``, ``trc_ragged``
    (a data row lost its last marker), ``csv_missing_column`` (one ``_z`` column gone).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    data = good.read_bytes()
    take = read_c3d(good)
    if kind == "truncated":
        path = out_dir / "truncated.c3d"
        path.write_bytes(data[: len(data) * 2 // 3])
    elif kind == "corrupt":
        path = out_dir / "corrupt.c3d"
        path.write_bytes(np.random.default_rng(6).bytes(512) + data[512:])
    elif kind in ("no_points", "zero_frames"):
        build = _load_c3d_builder()
        path = out_dir / f"{kind}.c3d"
        if kind == "no_points":
            path.write_bytes(build(np.zeros((take.n_frames, 0, 3)), [], take.rate))
        else:
            path.write_bytes(build(np.zeros((0, take.n_markers, 3)), take.labels, take.rate))
    elif kind in ("all_nan", "all_inf"):
        path = out_dir / f"{kind}.c3d"
        fill = np.nan if kind == "all_nan" else np.inf
        write_c3d(path, Markers(np.full(take.positions.shape, fill), take.labels, take.rate))
    elif kind == "trc_ragged":
        path = out_dir / "ragged.trc"
        write_trc(path, take)
        lines = path.read_text().splitlines()
        lines[12] = "\t".join(lines[12].split("\t")[:-3])  # the last marker's x y z gone
        path.write_text("\n".join(lines) + "\n")
    elif kind in ("trc_numframes_inf", "trc_joined_rows"):
        path = out_dir / f"{kind}.trc"
        write_trc(path, take)
        lines = path.read_text().splitlines()
        if kind == "trc_numframes_inf":
            values = lines[2].split("\t")
            values[2] = "inf"
            lines[2] = "\t".join(values)
        else:  # 100 rows from line 21 lost their line breaks
            lines[20:120] = ["".join(lines[20:120])]
        path.write_text("\n".join(lines) + "\n")
    elif kind.startswith("c3d_"):
        path = out_dir / f"{kind}.c3d"
        path.write_bytes(edit_c3d(data, kind))
    elif kind == "csv_missing_column":
        path = out_dir / "missing_column.csv"
        write_marker_csv(path, take)
        df = pd.read_csv(path)
        df.drop(columns=[f"{take.labels[5]}_z"]).to_csv(path, index=False)
    else:
        raise ValueError(kind)
    return path


#: What each bad marker file's message must say (the field, the problem).
MARKER_FILE_CASES = {
    "truncated": ("data", "truncated"),
    "corrupt": ("header", "not a C3D file"),
    "no_points": ("POINT:USED", "no 3D points"),
    "zero_frames": ("header", "zero frames"),
    "all_nan": ("data", "every marker sample is missing"),
    "all_inf": ("data", "every marker sample is missing"),
    "trc_ragged": ("line 13", "ragged row"),
    "csv_missing_column": ("columns", "missing coordinate columns"),
    "trc_numframes_inf": ("NumFrames", "non-finite value 'inf'"),
    "trc_joined_rows": ("line 21", "row longer than"),
    "c3d_rate_huge": ("POINT:RATE", "frame rate 2e+09 Hz is outside 1-10,000 Hz"),
    "c3d_rate_tiny": ("POINT:RATE", "e-41 Hz is outside 1-10,000 Hz"),
    "c3d_scale_huge": ("data", "beyond ±10 m"),
    "c3d_frames_disagree": ("POINT:FRAMES", "but the header's first and last frame (1, 1)"),
    "c3d_points_disagree": ("POINT:USED", "but the header says 2"),
}


def edit_c3d(data: bytes, kind: str) -> bytes:
    """The C3D file ``data`` edited in place the way the fuzz suite found it accepted
    (issue 13 §3): ``c3d_rate_huge`` / ``c3d_rate_tiny`` (POINT:RATE and the header rate
    2e9 / 1e-40 Hz), ``c3d_scale_huge`` (coordinates times 1e30), ``c3d_frames_disagree``
    (header last frame 1), ``c3d_points_disagree`` (header point count 2),
    ``c3d_analog_rate`` (ANALOG:RATE = 2^31 with ANALOG:USED = 0)."""
    from lsfcorpus.io.c3dfallback import read_c3d_parameters

    buf = bytearray(data)
    where = read_c3d_parameters(data).locations

    def put_float(offset: int, value: float) -> None:
        buf[offset:offset + 4] = np.array([value], dtype="<f4").tobytes()

    if kind in ("c3d_rate_huge", "c3d_rate_tiny"):
        rate = 2e9 if kind == "c3d_rate_huge" else 1e-40
        put_float(where[("POINT", "RATE")][0], rate)
        put_float(20, rate)
    elif kind == "c3d_scale_huge":
        layout_start = (int.from_bytes(data[16:18], "little") - 1) * 512
        floats = np.frombuffer(data, dtype="<f4", offset=layout_start,
                               count=(len(data) - layout_start) // 4).copy()
        n_points = int.from_bytes(data[2:4], "little")
        n_frames = int.from_bytes(data[8:10], "little")
        xyz = floats[: n_points * n_frames * 4].reshape(-1, 4)
        xyz[:, :3] *= 1e30
        floats[: xyz.size] = xyz.ravel()
        buf[layout_start:layout_start + floats.nbytes] = floats.tobytes()
    elif kind == "c3d_frames_disagree":
        buf[8:10] = (1).to_bytes(2, "little")
    elif kind == "c3d_points_disagree":
        buf[2:4] = (2).to_bytes(2, "little")
    elif kind == "c3d_analog_rate":
        put_float(where[("ANALOG", "RATE")][0], 2.0**31)
    else:
        raise ValueError(kind)
    return bytes(buf)


def write_bad_marker_map(kind: str, good: Path, path: Path) -> tuple[str, str]:
    """Write a bad marker map made from ``good``; return (field, text the message must hold)."""
    df = pd.read_csv(good)
    if kind == "absent":
        df.loc[[3, 7], "marker"] = ["chin_tip", "nose_bridge"]
        expect = ("marker", "['chin_tip', 'nose_bridge'] are not in the capture")
    elif kind == "vertex_range":
        df.loc[4, "vertex"] = 123456
        expect = ("vertex", f"{df.loc[4, 'marker']}->123456")
    elif kind == "duplicate":
        df = pd.concat([df, df.iloc[[6]]], ignore_index=True)
        expect = ("marker", f"duplicate markers ['{df.loc[6, 'marker']}']")
    else:
        raise ValueError(kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(path, index=False)
    return expect


def break_rig(kind: str, rig: Path) -> tuple[Path, str, str]:
    """Break the rig folder in place; return (file the message names, field, text)."""
    shapes = sorted(p for p in rig.glob("*.obj") if p.name != "neutral.obj")
    victim = shapes[1]
    if kind == "vertex_count":
        lines = victim.read_text().splitlines()
        v = [i for i, ln in enumerate(lines) if ln.startswith("v ")]
        drop = set(v[-25:])
        victim.write_text("\n".join(ln for i, ln in enumerate(lines) if i not in drop) + "\n")
        n = len(v)
        return victim, "v", f"{n - 25} vertices where the neutral 'neutral.obj' has {n}"
    if kind == "no_vertices":
        lines = victim.read_text().splitlines()
        victim.write_text("\n".join(ln for ln in lines if not ln.startswith("v ")) + "\n")
        return victim, "v", "no vertices"
    if kind == "name_clash":
        twin = rig / (victim.stem[0].swapcase() + victim.stem[1:] + ".obj")
        shutil.copy2(victim, twin)
        return rig, "shape names", "file names clash"
    raise ValueError(kind)


_BOMB = (
    '<?xml version="1.0"?>\n<!DOCTYPE lolz [\n <!ENTITY lol "lol">\n'
    ' <!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">\n'
    ' <!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">\n'
    ' <!ENTITY lol4 "&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;">\n]>\n'
    "<ANNOTATION_DOCUMENT>&lol4;</ANNOTATION_DOCUMENT>\n"
)
_XXE = (
    '<?xml version="1.0"?>\n<!DOCTYPE d [<!ENTITY x SYSTEM "file:///etc/passwd">]>\n'
    "<ANNOTATION_DOCUMENT>&x;</ANNOTATION_DOCUMENT>\n"
)


def write_bad_eaf(kind: str, good: Path, path: Path) -> tuple[str, str]:
    """Write a bad ELAN file made from the demo's SE_joy.eaf; return (field, text).

    The demo SE take alternates neutral, joy, anger, joy, neutral; its time slots are
    edited as a user would in a text editor.
    """
    text = good.read_text()
    slots = dict(re.findall(r'TIME_SLOT_ID="(ts\d+)" TIME_VALUE="(\d+)"', text))
    values = re.findall(r"<ANNOTATION_VALUE>([^<]*)</ANNOTATION_VALUE>", text)
    assert values[:3] == ["neutral", "joy", "anger"], values
    ends = sorted(slots, key=lambda k: int(k[2:]))
    if kind == "unknown_label":
        text = text.replace("<ANNOTATION_VALUE>anger<", "<ANNOTATION_VALUE>angry<", 1)
        expect = ("tier 'emotion'", "unknown labels ['angry']")
    elif kind == "overlap":
        # the joy annotation (2nd) ends 40 ms after the anger annotation (3rd) starts
        joy_end = ends[3]
        text = text.replace(f'"{joy_end}" TIME_VALUE="{slots[joy_end]}"',
                            f'"{joy_end}" TIME_VALUE="{int(slots[ends[4]]) + 40}"')
        expect = ("tier 'emotion'", "annotations overlap: 'joy'")
    elif kind == "missing_tier":
        text = text.replace('TIER_ID="emotion"', 'TIER_ID="emotions"')
        expect = ("tier 'emotion'", "no such tier (tiers present: ['emotions'])")
    elif kind == "past_end":
        last = ends[-1]
        text = text.replace(f'"{last}" TIME_VALUE="{slots[last]}"',
                            f'"{last}" TIME_VALUE="{int(slots[last]) + 5000}"')
        expect = ("annotations", "run past the end of the take")
    elif kind == "malformed":
        text = text.replace("</ALIGNABLE_ANNOTATION>", "</ALIGNABLE_ANOTATION>", 1)
        expect = ("line ", "malformed XML")
    elif kind == "entity_bomb":
        text = _BOMB
        expect = ("XML", "refused unsafe XML")
    elif kind == "external_entity":
        text = _XXE
        expect = ("XML", "refused unsafe XML")
    elif kind == "time_overflow":  # 1 followed by 400 zeros: a valid int, no float
        last = ends[-1]
        text = text.replace(f'"{last}" TIME_VALUE="{slots[last]}"',
                            f'"{last}" TIME_VALUE="1{"0" * 400}"')
        expect = ("tier 'emotion'", "time slot beyond any take")
    else:
        raise ValueError(kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return expect


EAF_CASES = ("unknown_label", "overlap", "missing_tier", "past_end", "malformed",
             "entity_bomb", "external_entity", "time_overflow")


def write_scaled_take(good: Path, path: Path, factor: float, centred: bool = False) -> None:
    """The take ``good`` with every coordinate times ``factor`` (its units mislabelled);
    ``centred``: scaled about the take's mean position instead of the lab's origin."""
    take = read_c3d(good)
    centre = np.nanmean(take.positions, axis=(0, 1)) if centred else np.zeros(3)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_c3d(path, Markers((take.positions - centre) * factor + centre, take.labels,
                            take.rate))


def assert_names(message: str, path: str | Path, field: str, text: str) -> None:
    """The one-line message names the file, the field, the problem and the fix."""
    assert str(path) in message, (str(path), message)
    assert f": {field}" in message, (field, message)
    assert text in message, (text, message)
    assert ". Fix: " in message and len(message.split(". Fix: ", 1)[1]) > 10, message
