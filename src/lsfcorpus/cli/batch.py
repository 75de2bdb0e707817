"""``lsfcorpus batch``: several stage commands in one process (issue 27 §2).

The workflow runs an actor's synthesis stages (and a model set's training stages) as one
job: one Python start-up, the rig read once, instead of one process per stage and take.
Each stage is still the command a user would type, with the same arguments, reading and
writing the same files in the same order, so a batch writes exactly what the separate
commands write.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

from lsfcorpus.cli import progress

#: Separates the stage commands of a batch on its command line.
SEPARATOR = "---"


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``batch`` command."""
    p = sub.add_parser(
        "batch",
        help="run several stage commands, separated by ---, in one process (the workflow's "
             "per-actor and per-model-set jobs)",
        description="Run stage commands one after the other in one process: 'lsfcorpus "
                    "batch stabilise a.c3d ... --- retarget ...'. Every command is parsed "
                    "before the first runs; the first that fails stops the batch with its "
                    "own error line and exit code.",
    )
    p.add_argument("commands", nargs=argparse.REMAINDER,
                   help=f"stage commands, each a stage name and its arguments, separated by "
                        f"{SEPARATOR}")
    p.set_defaults(func=cmd_batch)


def split_commands(words: list[str]) -> list[list[str]]:
    """``[a, b, ---, c]`` -> ``[[a, b], [c]]``; empty commands are dropped."""
    out: list[list[str]] = [[]]
    for w in words:
        if w == SEPARATOR:
            out.append([])
        else:
            out[-1].append(w)
    return [c for c in out if c]


def cmd_batch(args: argparse.Namespace) -> None:
    """Parse every stage command, then run them in order; stop at the first failure."""
    from lsfcorpus.cli import build_parser, run_command

    commands = split_commands(list(args.commands))
    if not commands:
        raise SystemExit("lsfcorpus batch: error: no stage command given "
                         f"(lsfcorpus batch <stage> <args> {SEPARATOR} <stage> <args> ...)")
    parser = build_parser()
    parsed = []
    for argv in commands:
        if argv[0].startswith("-") or argv[0] == "batch":
            raise SystemExit(f"lsfcorpus batch: error: '{argv[0]}' is not a stage command "
                             "(global options such as --threads go before 'batch')")
        parsed.append(parser.parse_args(argv))  # a bad command exits 2 before any work
    usage = getattr(args, "_usage", None)
    t0 = time.perf_counter()
    for k, sub_args in enumerate(parsed, 1):
        sub_args.usage_out, sub_args.threads = None, args.threads
        timer = usage.stage(sub_args.command) if usage else contextlib.nullcontext()
        with timer:
            code = run_command(sub_args)
        if code:
            progress("batch", f"stopped at command {k} of {len(parsed)} "
                     f"({sub_args.command}), exit {code}")
            sys.exit(code)
    progress("batch", f"{len(parsed)} commands", seconds=time.perf_counter() - t0)
