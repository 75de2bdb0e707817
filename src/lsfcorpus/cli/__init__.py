"""``lsfcorpus <stage>``: one sub-command per pipeline stage.

Each command parses its arguments, reads its inputs, calls one library function and
writes its output atomically. Bad input exits 2 with one line naming the file, the
field and the fix; a training failure exits 3; an output the disk refused (full,
read-only, no permission) exits 4 with one line naming the file and the fix. Heavy
modules are imported inside the commands so that ``lsfcorpus --help`` and short stages
start fast.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from lsfcorpus import __version__
from lsfcorpus.errors import InputError, OutputError, TrainingError, output_errno

Command = Callable[[argparse.Namespace], None]

#: The stages as the data flows (read → stabilise → retarget → solve → segment → train →
#: annotate → corpus → report), which is how ``lsfcorpus --help`` lists them: checks and
#: set-up first, one-take shortcut after the synthesis stages, corpus tools last.
PIPELINE_ORDER = (
    "check-config", "check-study", "demo", "map-markers",
    "head-frame", "stabilise", "neutral", "thinshell", "retarget", "strengths", "solve",
    "quality", "gate", "quality-table", "synthesise",
    "segment", "actor-norm", "features", "model-choice", "train", "composite",
    "train-discriminative",
    "model-set", "calibrate", "models-from", "annotate", "evaluate",
    "corpus", "elan", "preview", "export", "manifest", "report", "verify", "diff",
    "batch",
)


def add_config_arg(
    p: argparse.ArgumentParser, flag: str, key: str, **kwargs: object
) -> argparse.Action:
    """An option the workflow fills from the config key ``key`` (dotted, e.g. ``solve.k_s``).

    Its default is the schema's (:func:`lsfcorpus.config.default`), so a stage run by hand
    does what the workflow does with an empty config; the key is kept on the action
    (``action.config_key``) for ``lsfcorpus <stage> --help`` and tests/test_defaults.py.
    """
    from lsfcorpus.config import default

    action = p.add_argument(flag, default=default(key), **kwargs)  # type: ignore[arg-type]
    action.config_key = key  # type: ignore[attr-defined]
    return action


def rig_args(p: argparse.ArgumentParser, rig_help: str = "rig folder") -> None:
    """The rig options of every stage that reads the rig: its folder, neutral mesh, units and
    the cache of the parsed rig (:func:`cache_dir`)."""
    p.add_argument("--rig", required=True, help=rig_help)
    add_config_arg(p, "--rig-neutral", "rig_neutral",
                   help="file name of the neutral mesh inside the rig folder (default: "
                        "%(default)s)")
    add_config_arg(p, "--rig-units", "rig_units",
                   help="length unit of the rig's OBJ files (mm, cm, m); the rig is read into mm "
                        "(default: %(default)s)")
    p.add_argument("--cache-dir", default=None,
                   help="cache folder of the parsed rig (and of thinshell's Gram matrix), reused "
                        "while the rig files are unchanged (default: $LSFCORPUS_CACHE, else "
                        "~/.cache/lsfcorpus; never inside a study's results/)")


def cache_dir(args: argparse.Namespace) -> Path:
    """``--cache-dir``, else the user's cache (:func:`lsfcorpus.io.rig.default_cache_dir`)."""
    from lsfcorpus.io.rig import default_cache_dir

    return Path(args.cache_dir) if args.cache_dir else default_cache_dir()


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every stage registered by its wing."""
    from lsfcorpus.cli import annotation, batch, corpus, synthesis

    parser = argparse.ArgumentParser(
        prog="lsfcorpus",
        description="Annotated corpora of facial animation from marker captures.",
    )
    parser.add_argument("--version", action="version", version=f"lsfcorpus {__version__}")
    parser.add_argument(
        "--threads", type=int, default=None, metavar="N",
        help="threads of the numerical libraries (numba, BLAS); the workflow passes each "
             "rule's declared threads, so jobs running side by side do not oversubscribe "
             "the cores (default: all cores)")
    parser.add_argument(
        "--usage-out", default=None, metavar="FILE",
        help="write what the command cost to FILE (JSON: wall and CPU seconds of the process "
             "and its children, peak memory, per stage for batch); the workflow writes one per "
             "job under logs/usage/, which the manifest and the report sum")
    sub = parser.add_subparsers(dest="command", required=True, metavar="<stage>",
                                title="stages, in pipeline order")
    for wing in (synthesis, annotation, corpus, batch):
        wing.register(sub)
    rank = {name: i for i, name in enumerate(PIPELINE_ORDER)}
    sub._choices_actions.sort(key=lambda a: rank.get(a.dest, len(rank)))  # the --help listing
    return parser


def _limit_threads(argv: Sequence[str]) -> None:
    """Apply ``--threads N`` before numpy or numba are imported (they read it at import)."""
    argv = list(argv)
    for i, a in enumerate(argv):
        value = argv[i + 1] if a == "--threads" and i + 1 < len(argv) else (
            a.split("=", 1)[1] if a.startswith("--threads=") else None)
        if value is not None and value.isdigit() and int(value) > 0:
            for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                        "MKL_NUM_THREADS"):
                os.environ[var] = value
            return
        if not a.startswith("-"):
            return  # the stage name: options after it are the stage's


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``lsfcorpus`` command."""
    _limit_threads(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.usage_out is None:
        return run_command(args)
    from lsfcorpus.io.usage import Usage

    usage = Usage(args.command)
    args._usage = usage  # batch adds one entry per stage
    code = 1
    try:
        code = run_command(args)
    except SystemExit as exc:  # batch stops with its failed stage's exit code
        code = exc.code if isinstance(exc.code, int) else 1
        raise
    finally:
        usage.write(args.usage_out, code)
    return code


def run_command(args: argparse.Namespace, name: str | None = None) -> int:
    """Run one parsed command; its errors become one line on stderr naming the command
    (``name``, default ``args.command``) and the exit code: 2 bad input, 3 training
    failed, 4 an output the disk refused."""
    name = name or args.command
    try:
        args.func(args)
    except InputError as exc:
        print(f"lsfcorpus {name}: error: {exc}", file=sys.stderr)
        return 2
    except TrainingError as exc:
        print(f"lsfcorpus {name}: training failed: {exc}", file=sys.stderr)
        return 3
    except OutputError as exc:
        print(f"lsfcorpus {name}: error: {exc}", file=sys.stderr)
        return 4
    except OSError as exc:
        code = output_errno(exc)
        if code is None:
            raise
        where = exc.filename if getattr(exc, "filename", None) else "<output>"
        print(f"lsfcorpus {name}: error: {OutputError(where, code, str(exc))}",
              file=sys.stderr)
        return 4
    return 0


@contextlib.contextmanager
def naming(path: str | Path | None) -> Iterator[None]:
    """Name ``path`` in the errors raised inside: library functions work on arrays and raise
    :class:`InputError` without a file, and :class:`TrainingError` with none."""
    try:
        yield
    except InputError as exc:
        if exc.path is not None or path is None:
            raise
        raise InputError(path, exc.field, exc.problem, exc.fix) from None
    except TrainingError as exc:
        if path is None or str(exc).startswith(str(path)):
            raise
        raise TrainingError(f"{path}: {exc}") from None


def progress(
    stage: str, what: str, n_frames: int | None = None, seconds: float | None = None
) -> None:
    """One concise progress line on stderr: stage, item, frames and frames/s."""
    parts = [f"[{stage}] {what}"]
    if n_frames is not None:
        parts.append(f"{n_frames:,} frames")
    if seconds is not None:
        parts.append(f"{seconds:.2f} s")
        if n_frames and seconds > 0:
            parts.append(f"{n_frames / seconds:,.0f} frames/s")
    print(", ".join(parts), file=sys.stderr, flush=True)


def annotation_warning(message: str) -> None:
    """Where the io wing's annotation warnings go on the command line: a progress line."""
    progress("annotations", message)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
