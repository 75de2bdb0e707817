"""The fuzz suite (issue 13): mutated user files through every reader, each case in a child
process with a memory and a time limit, classified by outcome.

Good files of every kind the package reads are written once (``write_seeds``): a C3D written
by ezc3d, the real vendor file Facial-Sing.c3d when the shared data is present, TRC and marker
CSV of the same take, an EAF and a CSV annotation, a marker map and the repository's config.
Each case ``(seed, index)`` picks a kind and a mutation (bit flips, interesting bytes and
numbers, C3D header words and parameters, cut, joined or duplicated lines, number tokens
replaced by ``inf``/``nan``/400 digits, huge labels, XML and YAML bombs …), derived only from
the seed and the index, so any case is reproduced by its number.

Worker processes (``python fuzzkit.py --worker``) import the readers once and run a batch
of cases, each in a forked child under ``RLIMIT_AS`` and a time limit, so one case cannot
disturb the next; the parent restarts a worker that stops answering. Outcomes:

``ok``            the reader accepted the file and what it returned is plausible;
``clean error``   :class:`~lsfcorpus.errors.InputError` with a one-line, capped message;
``crash``         any other exception (a traceback for the user), or a multi-line or huge message;
``hang``          no result within the time limit;
``hard crash``    the child died (signal, or exit without a result);
``implausible``   accepted, but impossible: frame rate outside 1 Hz-10 kHz, coordinates beyond
                  ±10 m, a C3D/TRC take whose frame or marker count changed, non-finite times,
                  vertex indices outside [0, 2^31).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

OUTCOMES = ("ok", "clean error", "crash", "hang", "hard crash", "implausible")
KINDS = ("c3d", "c3d-facial", "trc", "marker-csv", "eaf", "annotation-csv", "marker-map",
         "config")
SUFFIX = {"c3d": ".c3d", "c3d-facial": ".c3d", "trc": ".trc", "marker-csv": ".csv",
          "eaf": ".eaf", "annotation-csv": ".csv", "marker-map": ".csv", "config": ".yaml"}
REPO = Path(__file__).resolve().parents[2]
FACIAL_SING = Path(os.environ.get("LSF_SHARED", "/work/shared")) / "data/real-captures" \
    / "Facial-Sing.c3d"
#: Longest one-line error message accepted as clean (the capped path, field, problem and fix).
MAX_MESSAGE = 5 * 500 + 100


# --------------------------------------------------------------------------------------
# Seeds
# --------------------------------------------------------------------------------------

def write_seeds(folder: Path) -> list[str]:
    """Write one good file of every kind to ``folder``; return the kinds available."""
    import pandas as pd

    from lsfcorpus.io.annotations import write_annotation_csv, write_eaf
    from lsfcorpus.io.markermap import MarkerMap, write_marker_map
    from lsfcorpus.io.markers import Markers, write_c3d, write_marker_csv, write_trc

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(13)
    n, m = 120, 12
    pos = 100.0 * rng.normal(size=(1, m, 3)) + np.cumsum(rng.normal(size=(n, m, 3)), axis=0)
    pos[rng.random((n, m)) < 0.05] = np.nan
    labels = tuple(f"mk{i:02d}" for i in range(m))
    take = Markers(pos, labels, 100.0)
    write_c3d(folder / "c3d.c3d", take)
    write_trc(folder / "trc.trc", take)
    write_marker_csv(folder / "marker-csv.csv", take)
    seg = pd.DataFrame({"start_s": [0.0, 0.4, 0.9], "end_s": [0.3, 0.8, 1.1],
                        "label": ["joy", "neutral", "anger"]})
    write_eaf(folder / "eaf.eaf", {"emotion": seg})
    write_annotation_csv(folder / "annotation-csv.csv", seg)
    write_marker_map(folder / "marker-map.csv", MarkerMap(
        labels, np.arange(m) * 7, ("head",) * 3 + ("face",) * (m - 3)))
    shutil.copy(REPO / "config.yaml", folder / "config.yaml")
    kinds = [k for k in KINDS if k != "c3d-facial"]
    if FACIAL_SING.is_file():
        shutil.copy(FACIAL_SING, folder / "c3d-facial.c3d")
        kinds.append("c3d-facial")
    return sorted(kinds, key=KINDS.index)


# --------------------------------------------------------------------------------------
# Mutations
# --------------------------------------------------------------------------------------

BYTES = [0x00, 0xFF, 0x7F, 0x80, 0x01, 0x50, 0x20, 0x0A, 0x09, 0x2C]
INT16 = [0, 1, 2, -1, 0x7FFF, -0x8000, 0xFFFF, 255, 256, 1000, 3000]
FLOATS = [0.0, -0.0, 1.0, -1.0, 1e38, -1e38, 3.4e38, 1e-40, 2.0**31, 2.0**63, 1e9, 1e5,
          float("inf"), float("-inf"), float("nan"), 0.001, 100.0]
NUMBERS = ["inf", "-inf", "nan", "NaN", "1e400", "-1e400", "1" + "0" * 400, "9223372036854775808",
           "-9223372036854775809", "1e30", "2147483648", "-1", "0", "", "x", "1e-40", "0x10",
           "1_000", "１２", "1.5", "-0", "1e308", "2e9", "4294967296"]
YAML_BOMB = ("a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
             "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c]\n"
             "e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d]\nf: &f [*e, *e, *e, *e, *e, *e, *e, *e]\n"
             "g: &g [*f, *f, *f, *f, *f, *f, *f, *f, *f]\nseed: *g\n")
XML_ATTACKS = [
    '<?xml version="1.0"?>\n<!DOCTYPE l [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;'
    '&a;&a;&a;"><!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;">]>\n<ANNOTATION_DOCUMENT>&c;'
    '</ANNOTATION_DOCUMENT>\n',
    '<?xml version="1.0"?>\n<!DOCTYPE x [<!ENTITY e SYSTEM "file:///etc/passwd">]>\n'
    '<ANNOTATION_DOCUMENT>&e;</ANNOTATION_DOCUMENT>\n',
]


def _interesting_float(rng: np.random.Generator) -> float:
    return float(FLOATS[rng.integers(len(FLOATS))])


def _put(buf: bytearray, pos: int, data: bytes) -> None:
    pos = max(0, min(pos, len(buf) - len(data)))
    buf[pos:pos + len(data)] = data


def _binary_generic(buf: bytearray, rng: np.random.Generator) -> str:
    """Generic byte mutations of any file."""
    op = int(rng.integers(8))
    n = len(buf)
    pos = int(rng.integers(n))
    if op == 0:
        k = int(rng.integers(1, 9))
        for p in rng.integers(n, size=k):
            buf[int(p)] ^= 1 << int(rng.integers(8))
        return f"flip {k} bits"
    if op == 1:
        b = BYTES[rng.integers(len(BYTES))]
        buf[pos] = b
        return f"byte {pos} = {b:#x}"
    if op == 2:
        v = INT16[rng.integers(len(INT16))]
        _put(buf, pos, (v & 0xFFFF).to_bytes(2, "little" if rng.random() < 0.5 else "big"))
        return f"int16 at {pos} = {v}"
    if op == 3:
        v = _interesting_float(rng)
        _put(buf, pos, np.array([v], dtype="<f4" if rng.random() < 0.7 else ">f4").tobytes())
        return f"float32 at {pos} = {v}"
    if op == 4:
        del buf[pos:]
        return f"cut at {pos}"
    if op == 5:
        k = int(rng.integers(1, max(2, n // 20)))
        del buf[pos:pos + k]
        return f"delete {k} bytes at {pos}"
    if op == 6:
        k = int(rng.integers(1, max(2, n // 10)))
        buf[pos:pos] = buf[pos:pos + k]
        return f"duplicate {k} bytes at {pos}"
    k = int(rng.integers(1, 64))
    buf[pos:pos] = rng.integers(256, size=k, dtype=np.uint8).tobytes()
    return f"insert {k} random bytes at {pos}"


def _c3d_targeted(buf: bytearray, rng: np.random.Generator) -> str:
    """Header words, parameter values and data floats of a C3D file."""
    from lsfcorpus.io.c3dfallback import read_c3d_parameters

    op = int(rng.integers(3))
    if op == 0:
        word = int(rng.integers(1, 13))  # 1-based header words
        if word in (7, 11) and rng.random() < 0.7:  # scale, frame rate (float)
            v = _interesting_float(rng)
            _put(buf, 2 * (word - 1), np.array([v], dtype="<f4").tobytes())
            return f"header float word {word} = {v}"
        v = INT16[rng.integers(len(INT16))]
        _put(buf, 2 * (word - 1), (v & 0xFFFF).to_bytes(2, "little"))
        return f"header word {word} = {v}"
    if op == 1:
        locs = sorted(read_c3d_parameters(bytes(buf)).locations.items())
        if not locs:
            return _binary_generic(buf, rng)
        (group, name), (off, ptype, _dims) = locs[int(rng.integers(len(locs)))]
        if ptype == 4:
            v = _interesting_float(rng)
            _put(buf, off, np.array([v], dtype="<f4").tobytes())
        elif ptype == 2:
            v = INT16[rng.integers(len(INT16))]
            _put(buf, off, (v & 0xFFFF).to_bytes(2, "little"))
        elif ptype == 1:
            v = BYTES[rng.integers(len(BYTES))]
            buf[off] = v
        else:
            v = bytes(rng.integers(256, size=4, dtype=np.uint8)).hex()
            _put(buf, off, bytes.fromhex(v))
        return f"{group}:{name} = {v}"
    start = (buf[0] + int.from_bytes(buf[16:18], "little") - 1) * 512 if len(buf) > 20 else 0
    pos = int(rng.integers(min(start, len(buf) - 4), len(buf) - 3))
    v = _interesting_float(rng)
    _put(buf, pos - pos % 4, np.array([v], dtype="<f4").tobytes())
    return f"data float at {pos - pos % 4} = {v}"


def _text_targeted(text: str, kind: str, rng: np.random.Generator) -> tuple[str, str]:
    """Line and token mutations of a text file, and attacks on its format."""
    lines = text.split("\n")
    op = int(rng.integers(9))
    i = int(rng.integers(len(lines)))
    if op <= 2:  # a number token replaced
        spots = [(m.start(), m.end()) for m in re.finditer(r"-?\d+(\.\d+)?([eE][-+]?\d+)?", text)]
        if spots:
            a, b = spots[int(rng.integers(len(spots)))]
            v = NUMBERS[rng.integers(len(NUMBERS))]
            return text[:a] + v + text[b:], f"number at {a} = {v[:20]!r}"
    if op == 3:
        k = int([2, 10, 100, 400][rng.integers(4)])
        joined = [*lines[:i], "".join(lines[i:i + k]), *lines[i + k:]]
        return "\n".join(joined), f"join {k} lines from {i + 1}"
    if op == 4:
        del lines[i]
        return "\n".join(lines), f"delete line {i + 1}"
    if op == 5:
        lines.insert(i, lines[i])
        return "\n".join(lines), f"duplicate line {i + 1}"
    if op == 6:  # a huge field
        size = int([1_000, 100_000, 2_000_000][rng.integers(3)])
        spots = [m.start() for m in re.finditer(r"[A-Za-z]+", text)] or [0]
        a = spots[int(rng.integers(len(spots)))]
        return text[:a] + "W" * size + text[a:], f"insert a {size:,}-character word at {a}"
    if op == 7:
        ch = ["\x00", "\r", "\t", ",", '"', "'", "\ufeff", "\u2028", ";", ":", "&", "<",
              "{", "*", "\\"][rng.integers(15)]
        a = int(rng.integers(len(text) + 1))
        return text[:a] + ch + text[a:], f"insert {ch!r} at {a}"
    if kind == "eaf":
        if rng.random() < 0.3:
            return XML_ATTACKS[int(rng.integers(len(XML_ATTACKS)))], "XML attack"
        return re.sub(r'TIME_VALUE="\d+"', f'TIME_VALUE="{"1" + "0" * 400}"', text, count=1), \
            "TIME_VALUE of 401 digits"
    if kind == "config":
        if rng.random() < 0.3:
            return YAML_BOMB, "YAML alias bomb"
        if rng.random() < 0.5:
            return text + "\nextra: " + "[" * 5000 + "]" * 5000 + "\n", "5000 nested lists"
        keys = [m.start(1) for m in re.finditer(r"^\s*\w+:\s*(\S)", text, re.M)]
        a = keys[int(rng.integers(len(keys)))]
        v = [".inf", ".nan", "-.inf", "1" + "0" * 400, "[]", "{}", "null", "~", "-1", "0",
             "1e999", "!!binary AAAA", "!!python/object:os.system {}", "&x 1", "*x"][
            rng.integers(15)]
        end = text.find("\n", a)
        return text[:a] + v + text[end:], f"config value at {a} = {v[:20]!r}"
    lines[i] = lines[i][: int(rng.integers(len(lines[i]) + 1))]
    return "\n".join(lines), f"cut line {i + 1}"


def mutate(base: bytes, kind: str, rng: np.random.Generator) -> tuple[bytes, str]:
    """One mutation of the good file ``base`` of ``kind``; returns (bytes, description)."""
    binary = kind.startswith("c3d")
    if binary and rng.random() < 0.5:
        buf = bytearray(base)
        what = _c3d_targeted(buf, rng)
        return bytes(buf), what
    if not binary and rng.random() < 0.7:
        text, what = _text_targeted(base.decode("utf-8"), kind, rng)
        data = text.encode("utf-8", errors="surrogatepass")
        if rng.random() < 0.05:  # invalid UTF-8 too
            p = int(rng.integers(len(data) + 1))
            data = data[:p] + b"\xff\xfe\xc3" + data[p:]
            what += " + invalid UTF-8"
        return data, what
    buf = bytearray(base)
    what = _binary_generic(buf, rng)
    return bytes(buf), what


def case_of(seed: int, index: int, kinds: list[str]) -> tuple[str, np.random.Generator]:
    """The kind and the random generator of case ``index`` (reproducible)."""
    rng = np.random.default_rng([seed, index])
    return kinds[index % len(kinds)], rng


# --------------------------------------------------------------------------------------
# One case, in the child
# --------------------------------------------------------------------------------------

def _check(kind: str, result, base) -> str | None:
    """Why an accepted result is implausible, or None."""
    if kind in ("c3d", "c3d-facial", "trc", "marker-csv"):
        pos = np.asarray(result.positions)
        if not 1.0 <= result.rate <= 10_000.0:
            return f"rate {result.rate:g} Hz"
        with np.errstate(invalid="ignore"):
            far = np.nanmax(np.abs(pos)) if np.isfinite(pos).any() else 0.0
        if far > 10_000.0:
            return f"coordinate {far:.3g} mm"
        if kind != "marker-csv" and pos.shape != base.positions.shape:
            return f"shape {pos.shape} where the good file has {base.positions.shape}"
    elif kind in ("eaf", "annotation-csv"):
        t = result[["start_s", "end_s"]].to_numpy(dtype=np.float64)
        if t.size and not (np.isfinite(t).all() and (t >= 0).all()):
            return "non-finite or negative times"
    elif kind == "marker-map":
        v = np.asarray(result.vertices)
        if v.size and not ((v >= 0).all() and (v < 2**31).all()):
            return f"vertex {v.min()}..{v.max()}"
    return None


def _reader(kind: str):
    from lsfcorpus.config import load_config
    from lsfcorpus.io.annotations import read_annotations
    from lsfcorpus.io.markermap import read_marker_map
    from lsfcorpus.io.markers import read_markers

    if kind in ("c3d", "c3d-facial", "trc", "marker-csv"):
        return read_markers
    if kind in ("eaf", "annotation-csv"):
        return lambda p: read_annotations(p, tier="emotion")
    if kind == "marker-map":
        return read_marker_map
    return load_config


def run_case(kind: str, path: Path, base) -> tuple[str, str]:
    """Read one file; return (outcome, detail)."""
    import warnings

    from lsfcorpus.errors import InputError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a warning on a user's screen counts as a crash
            result = _reader(kind)(path)
    except InputError as exc:
        text = str(exc)
        if "\n" in text or "\r" in text or len(text) > MAX_MESSAGE:
            return "crash", f"InputError of {len(text):,} characters / not one line"
        return "clean error", text[:300]
    except Exception as exc:
        tb = traceback.extract_tb(exc.__traceback__)
        where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?"
        return "crash", f"{type(exc).__name__} at {where}: {str(exc)[:200]}"
    why = _check(kind, result, base)
    return ("implausible", why) if why else ("ok", "")


def _in_child(kind: str, path: Path, base, mem_mb: int, timeout_s: float) -> tuple[str, str]:
    """Run one case in a forked child under ``RLIMIT_AS`` = ``mem_mb`` and a time limit;
    a child killed by a signal is a hard crash, one that does not answer in time a hang."""
    import resource
    import select
    import signal

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: limits, the case, the answer, and out without clean-up
        os.close(r)
        try:
            import faulthandler

            faulthandler.disable()  # a crash is classified, not dumped on the terminal
            resource.setrlimit(resource.RLIMIT_AS, (mem_mb << 20, mem_mb << 20))
            outcome, detail = run_case(kind, path, base)
            os.write(w, json.dumps([outcome, detail]).encode()[:60_000])
        finally:
            os._exit(0)
    os.close(w)
    ready, _, _ = select.select([r], [], [], timeout_s)
    answer = b""
    if ready:
        while chunk := os.read(r, 65536):
            answer += chunk
    else:
        os.kill(pid, signal.SIGKILL)
    os.close(r)
    _, status = os.waitpid(pid, 0)
    if not ready:
        return "hang", f"no result after {timeout_s:g} s"
    if os.WIFSIGNALED(status):
        return "hard crash", f"killed by signal {os.WTERMSIG(status)}"
    if not answer:
        return "hard crash", f"exit code {os.waitstatus_to_exitcode(status)} without a result"
    outcome, detail = json.loads(answer)
    return outcome, detail


def worker(seeds: Path, seed: int, indices: list[int], out: Path, mem_mb: int,
           timeout_s: float) -> None:
    """Run cases ``indices`` one after the other, each in a forked child of this process
    (start-up paid once per batch); one 'S i' and one 'R {json}' line each."""
    from lsfcorpus.io.markers import read_markers

    for k in KINDS:  # import every reader before forking
        _reader(k)
    kinds = json.loads((seeds / "kinds.json").read_text())
    bases = {k: (seeds / f"{k}{SUFFIX[k]}").read_bytes() for k in kinds}
    takes = {k: read_markers(seeds / f"{k}{SUFFIX[k]}") for k in kinds
             if k in ("c3d", "c3d-facial", "trc")}
    tmp = Path(tempfile.mkdtemp(prefix="lsf-fuzz-"))
    try:
        with open(out, "a", buffering=1) as log:
            for i in indices:
                kind, rng = case_of(seed, i, kinds)
                data, what = mutate(bases[kind], kind, rng)
                path = tmp / f"case{i}{SUFFIX[kind]}"
                path.write_bytes(data)
                log.write(f"S {i}\n")
                outcome, detail = _in_child(kind, path, takes.get(kind), mem_mb, timeout_s)
                path.unlink(missing_ok=True)
                log.write("R " + json.dumps({"i": i, "kind": kind, "mutation": what,
                                             "outcome": outcome, "detail": detail}) + "\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------------------
# The parent
# --------------------------------------------------------------------------------------

@dataclass
class Result:
    i: int
    kind: str
    mutation: str
    outcome: str
    detail: str


def run(n_cases: int, seed: int = 1, *, batch: int = 200, timeout_s: float = 20.0,
        mem_mb: int = 4096, work: Path | None = None, jobs: int = 1,
        progress: bool = False) -> list[Result]:
    """Run cases ``0 .. n_cases-1`` of ``seed`` in child processes; return every result."""
    work = Path(tempfile.mkdtemp(prefix="lsf-fuzz-")) if work is None else work
    seeds = work / "seeds"
    kinds = write_seeds(seeds)
    (seeds / "kinds.json").write_text(json.dumps(kinds))
    pending = list(range(n_cases))
    results: dict[int, Result] = {}
    running: list[tuple[subprocess.Popen, Path, list[int], list]] = []
    n_started = 0

    def start(indices: list[int]) -> None:
        nonlocal n_started
        n_started += 1
        out = work / f"batch{n_started}.log"
        out.write_text("")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(seeds),
               str(seed), str(out), str(mem_mb), str(timeout_s), ",".join(map(str, indices))]
        one_thread = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                       "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True, env={**os.environ, **one_thread})
        running.append((proc, out, indices, [None, time.monotonic(), 0]))

    while pending or running:
        while pending and len(running) < jobs:
            start(pending[:batch])
            del pending[:batch]
        time.sleep(0.02)
        for entry in list(running):
            proc, out, indices, state = entry  # state: current case, its start, lines read
            lines = out.read_text().splitlines()
            for line in lines[state[2]:]:
                if line.startswith("S "):
                    state[0], state[1] = int(line[2:]), time.monotonic()
                elif line.startswith("R "):
                    r = json.loads(line[2:])
                    results[r["i"]] = Result(**r)
                    state[0] = None
            state[2] = len(lines)
            current = state[0]
            code = proc.poll()
            # The worker times its cases; this catches a worker that itself stops answering.
            hung = current is not None and time.monotonic() - state[1] > timeout_s + 60
            if code is None and not hung:
                continue
            if hung:
                os.killpg(proc.pid, 9)
                proc.wait()
            running.remove(entry)
            if code is not None and current is None and set(indices) <= set(results):
                continue  # finished
            if current is None:  # died before its first case (start-up)
                current = next(i for i in indices if i not in results)
            kind, rng = case_of(seed, current, kinds)
            what = mutate((seeds / f"{kind}{SUFFIX[kind]}").read_bytes(), kind, rng)[1]
            outcome = "hang" if hung else "hard crash"
            detail = f"no result after {timeout_s:g} s" if hung else f"exit code {code}"
            results[current] = Result(current, kind, what, outcome, detail)
            rest = [i for i in indices if i not in results]
            if rest:
                pending[:0] = rest
        if progress:
            print(f"\r{len(results):,}/{n_cases:,} cases", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return [results[i] for i in sorted(results)]


def table(results: list[Result]) -> str:
    """Outcome counts by kind, as a plain-text table."""
    counts = Counter((r.kind, r.outcome) for r in results)
    kinds = [k for k in KINDS if any(r.kind == k for r in results)]
    width = max(len(k) for k in [*kinds, "total"]) + 2
    head = "kind".ljust(width) + "".join(o.rjust(13) for o in OUTCOMES)
    rows = [head, "-" * len(head)]
    for k in [*kinds, "total"]:
        cells = [sum(counts[(kk, o)] for kk in kinds) if k == "total" else counts[(k, o)]
                 for o in OUTCOMES]
        rows.append(k.ljust(width) + "".join(str(c).rjust(13) for c in cells))
    return "\n".join(rows)


def reproduce(seed: int, index: int, out: Path, kinds: list[str] | None = None) -> Path:
    """Write the mutated file of case ``index`` to folder ``out``; return its path."""
    seeds = out / "seeds"
    kinds = kinds or write_seeds(seeds)
    kind, rng = case_of(seed, index, kinds)
    data, _ = mutate((seeds / f"{kind}{SUFFIX[kind]}").read_bytes(), kind, rng)
    path = out / f"case{index}{SUFFIX[kind]}"
    path.write_bytes(data)
    return path


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "--worker":
    _, _, seeds_dir, seed_arg, out_path, mem, limit, idx = sys.argv
    worker(Path(seeds_dir), int(seed_arg), [int(x) for x in idx.split(",")], Path(out_path),
           int(mem), float(limit))
