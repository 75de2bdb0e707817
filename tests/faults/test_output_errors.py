"""A full, read-only or forbidden output folder (issue 13 §6): one line naming the file and
the fix, exit code 4, nothing half-written. In-process with a patched ``os.replace`` or
writer, and for real on a full and on a read-only tmpfs mounted for the test (root only;
skipped where mounting is not allowed)."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lsfcorpus.cli import main
from lsfcorpus.errors import OutputError
from lsfcorpus.io.atomic import atomic_path, atomic_write_text
from lsfcorpus.io.markers import Markers, write_trc


def _take_and_map(folder: Path) -> tuple[Path, Path]:
    """A 400-frame TRC take of 18 markers (3 head) and its marker map."""
    rng = np.random.default_rng(4)
    pos = rng.normal(0, 50, (1, 18, 3)) + rng.normal(0, 0.3, (400, 18, 3))
    labels = [f"m{i}" for i in range(18)]
    take = folder / "take.trc"
    write_trc(take, Markers(pos, tuple(labels), 100.0))
    mmap = folder / "marker_map.csv"
    mmap.write_text("marker,vertex,role\n" + "".join(
        f"{lab},{i},{'head' if i < 3 else 'face'}\n" for i, lab in enumerate(labels)))
    return take, mmap


def _hidden(folder: Path) -> list[Path]:
    return sorted(folder.rglob(".*.part-*"))


@pytest.mark.parametrize(("code", "fix"), [
    (errno.ENOSPC, "free space on that disk"),
    (errno.EROFS, "the file system is read-only"),
    (errno.EACCES, "write permission"),
])
def test_refused_rename_is_an_output_error_and_the_old_file_stays(tmp_path, monkeypatch,
                                                                  code, fix):
    target = tmp_path / "out.txt"
    target.write_text("old")

    def refuse(src, dst):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OutputError) as exc:
        atomic_write_text(target, "new")
    text = str(exc.value)
    assert text.startswith(f"{target}: output: cannot write the file ({os.strerror(code)})")
    assert fix in text and "\n" not in text
    assert target.read_text() == "old" and not _hidden(tmp_path)


def test_errno_only_in_the_message_as_pyarrow_raises_it(tmp_path):
    with pytest.raises(OutputError, match="No space left on device"):
        with atomic_path(tmp_path / "t.parquet"):
            raise OSError("Error writing bytes to file. Detail: [errno 28] No space left")
    assert not _hidden(tmp_path)


def test_other_os_errors_stay_what_they_are(tmp_path):
    with pytest.raises(FileNotFoundError):
        with atomic_path(tmp_path / "t.txt"):
            open(tmp_path / "no-such-input.txt").close()


def test_cli_prints_one_line_and_exits_4(tmp_path, monkeypatch, capsys):
    take, mmap = _take_and_map(tmp_path)
    out = tmp_path / "results/stabilise/take.parquet"

    def refuse(src, dst):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(os, "replace", refuse)
    capsys.readouterr()
    code = main(["stabilise", str(take), "--marker-map", str(mmap), "--out", str(out)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("lsfcorpus")]
    assert code == 4
    assert err == [f"lsfcorpus stabilise: error: {out}: output: cannot write the file "
                   "(Read-only file system). Fix: the file system is read-only: run the study "
                   "from a writable folder"]
    assert not out.exists() and not _hidden(tmp_path)


@pytest.fixture
def mount(tmp_path):
    """Mount a tmpfs with the given options at a fresh folder; unmounted afterwards."""
    mounted: list[Path] = []

    def do(options: str) -> Path:
        where = tmp_path / f"mnt{len(mounted)}"
        where.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                              capture_output=True, text=True)
        if proc.returncode:
            pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.strip()})")
        mounted.append(where)
        return where

    yield do
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.mark.parametrize(("options", "reason"), [
    ("size=8k", "No space left on device"),
    ("ro", "Read-only file system"),
])
def test_stage_on_a_full_or_read_only_disk(tmp_path, mount, options, reason):
    take, mmap = _take_and_map(tmp_path)
    disk = mount(options)
    if options != "ro":
        (disk / "results").mkdir()
    out = disk / "results/take.parquet"
    proc = subprocess.run([sys.executable, "-m", "lsfcorpus", "stabilise", str(take),
                           "--marker-map", str(mmap), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("lsfcorpus")]
    assert proc.returncode == 4, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1 and str(out.parent if options == "ro" else out) in lines[0], lines
    assert f"({reason})" in lines[0] and ". Fix: " in lines[0]
    assert not out.exists() and not _hidden(disk)
