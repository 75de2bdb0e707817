"""Atomic writes: the target is the old file, absent, or the new file; temporaries of killed
writers are never trusted and are cleaned up by the next successful write of the target."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lsfcorpus.corpus.manifest import corpus_files
from lsfcorpus.io import atomic
from lsfcorpus.io.atomic import atomic_path, atomic_write_text, stale_temporaries


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _temp(target: Path, pid: int, host: str = atomic._HOST, tag: str = "abc") -> Path:
    return target.parent / f".{target.name}.part-{host}-{pid}-{tag}{''.join(target.suffixes)}"


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "t.parquet"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet"]


def test_temporary_is_hidden_beside_the_target_and_names_this_process(tmp_path):
    target = tmp_path / "sub" / "x.tar.gz"
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and not tmp.exists()
        assert tmp.name.startswith(f".x.tar.gz.part-{atomic._HOST}-{os.getpid()}-")
        assert tmp.name.endswith(".tar.gz")
        tmp.write_bytes(b"1")
    assert target.read_bytes() == b"1"


def test_stale_temporaries_of_dead_writers_are_removed_on_the_next_write(tmp_path):
    target = tmp_path / "x.parquet"
    dead, alive = _dead_pid(), os.getpid()
    stale_file = _temp(target, dead)
    stale_file.write_bytes(b"half a parquet file")
    stale_dir = _temp(tmp_path / "frames", dead)
    (stale_dir / "actor=a").mkdir(parents=True)
    (stale_dir / "actor=a" / "part-0.parquet").write_bytes(b"half")
    live = _temp(target, alive, tag="live")  # a concurrent writer of the same target
    live.write_bytes(b"in progress")
    foreign = _temp(target, dead, host="otherhost")  # another node of a shared file system
    foreign.write_bytes(b"in progress elsewhere")
    other = _temp(tmp_path / "y.parquet", dead)  # another target's leftover
    other.write_bytes(b"not ours")
    assert stale_temporaries(target) == [stale_file]

    atomic_write_text(target, "complete")
    assert target.read_text() == "complete"
    assert not stale_file.exists()
    assert live.exists() and foreign.exists() and other.exists()

    with atomic_path(tmp_path / "frames") as tmp:
        (tmp / "actor=a").mkdir(parents=True)
        (tmp / "actor=a" / "part-0.parquet").write_bytes(b"whole")
    assert not stale_dir.exists()
    assert (tmp_path / "frames/actor=a/part-0.parquet").read_bytes() == b"whole"


def test_a_folder_target_is_replaced_whole(tmp_path):
    target = tmp_path / "frames"
    (target / "actor=old").mkdir(parents=True)
    (target / "actor=old" / "part-0.parquet").write_bytes(b"old")
    with atomic_path(target, suffix="") as tmp:
        (tmp / "actor=new").mkdir(parents=True)
        np.save(tmp / "actor=new" / "x.npy", np.arange(3))
    assert sorted(p.name for p in target.iterdir()) == ["actor=new"]
    assert [p.name for p in tmp_path.iterdir()] == ["frames"]


def test_manifest_never_hashes_a_temporary(tmp_path):
    corpus = tmp_path / "corpus"
    atomic_write_text(corpus / "segments.parquet", "s")
    (corpus / "frames" / "actor=a").mkdir(parents=True)
    (corpus / "frames" / "actor=a" / "part-0.parquet").write_text("f")
    half = _temp(corpus / "frames", _dead_pid()) / "actor=a"  # a killed corpus write
    half.mkdir(parents=True)
    (half / "part-0.parquet").write_text("half")
    _temp(corpus / "segments.parquet", _dead_pid()).write_text("half")
    files = [p.relative_to(corpus).as_posix() for p in corpus_files(corpus)]
    assert files == ["frames/actor=a/part-0.parquet", "segments.parquet"]


def test_write_killed_by_sigkill_leaves_target_and_a_hidden_temporary(tmp_path):
    """A real SIGKILL in the middle of a write: the target keeps its old bytes."""
    target = tmp_path / "big.bin"
    target.write_bytes(b"old")
    code = (
        "import sys, time\n"
        "from lsfcorpus.io.atomic import atomic_path\n"
        f"with atomic_path({str(target)!r}) as tmp:\n"
        "    fh = open(tmp, 'wb'); fh.write(b'x' * 1000); fh.flush()\n"
        "    print('writing', flush=True); time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    proc.kill()
    proc.wait()
    proc.stdout.close()
    assert target.read_bytes() == b"old"
    (leftover,) = stale_temporaries(target)
    assert leftover.name.startswith(".big.bin.part-") and leftover.stat().st_size == 1000
    time.sleep(0.01)
    atomic_write_text(target, "new")
    assert target.read_text() == "new" and not leftover.exists()


def test_flushing_flushes_what_was_written_not_the_folder_around_it(tmp_path, monkeypatch):
    """A file is flushed, then its folder's entry; files already in the folder (a study's
    results/, or /tmp) are not each flushed again. A folder target is flushed file by file."""
    for i in range(30):
        (tmp_path / "other" / str(i % 3)).mkdir(parents=True, exist_ok=True)
        (tmp_path / "other" / str(i % 3) / f"{i}.bin").write_bytes(b"x")
    flushed: list[str] = []
    real_open = os.open

    def spy_open(path, flags, *args):
        fd = real_open(path, flags, *args)
        names[fd] = str(path)
        return fd

    names: dict[int, str] = {}
    monkeypatch.setattr(atomic.os, "open", spy_open)
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: flushed.append(names[fd]))
    atomic_write_text(tmp_path / "x.txt", "hello")
    assert len(flushed) == 2 and flushed[-1] == str(tmp_path), flushed
    assert Path(flushed[0]).name.startswith(".x.txt.part-")
    flushed.clear()
    with atomic_path(tmp_path / "folder") as tmp:
        (tmp / "sub").mkdir(parents=True)
        for name in ("a", "sub/b"):
            (tmp / name).write_text(name)
    # a, sub/b, the temporary folder and sub, then the parent's entry: never tmp_path/other
    assert len(flushed) == 5 and flushed[-1] == str(tmp_path), flushed
    assert not any("other" in f for f in flushed)
