"""docs/ARCHITECTURE.md names real code (issue 15).

Every Python name in backticks is written in full (``lsfcorpus.<wing>.<module>.<name>``) and
must import; no other dotted or ``module:function`` form may appear, so a reference cannot
silently go stale under a short name. Every command of ``PIPELINE_ORDER`` has a row in the
stage table, in pipeline order, naming the adapter the parser really calls and at least one
wing function; every paper equation 1-9 names a function; the wings import one way, as
the page says; and every module over 500 lines or function of 100 lines or more is named
under "Remaining items".
"""

from __future__ import annotations

import argparse
import ast
import glob
import importlib
import re
from pathlib import Path

import pytest

from lsfcorpus.cli import PIPELINE_ORDER, build_parser

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "ARCHITECTURE.md"
TEXT = DOC.read_text(encoding="utf-8")
SPANS = re.findall(r"`([^`\n]+)`", TEXT)

#: The one reference syntax: the full dotted path of a module or of a name in one.
REFERENCE = re.compile(r"lsfcorpus(?:\.[A-Za-z_]\w*)+")
#: Other forms that look like Python references and are not allowed.
DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+")
COLON = re.compile(r"[a-z_][a-z0-9_./]*:[A-Za-z_]\w*")
#: Dotted spans that are file names, not references (``config.yaml``, ``modes.png``).
FILE_SUFFIXES = {"py", "smk", "yaml", "yml", "json", "csv", "npz", "parquet", "glb", "eaf",
                 "mp4", "html", "md", "c3d", "trc", "obj", "png", "toml", "txt"}
#: Backticked paths inside the repository that must exist.
REPO_DIRS = ("src/", "tests/", "workflow/", "benchmarks/", "profiles/", "docs/")

REFERENCES = sorted({s for s in SPANS if REFERENCE.fullmatch(s)})


def resolve(ref: str) -> object:
    """Import the longest module prefix of ``ref`` and get the rest as attributes."""
    parts = ref.split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:  # the module exists but one of its imports does not
                raise
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                raise AssertionError(f"docs/ARCHITECTURE.md: `{ref}`: {name} has no "
                                     f"{'.'.join(parts[i:])!r} (renamed or moved? update the page)")
            obj = getattr(obj, attr)
        return obj
    raise AssertionError(f"docs/ARCHITECTURE.md: `{ref}`: no such module")


def table_rows(first_cell: re.Pattern[str]) -> list[list[str]]:
    """The cells of the Markdown table rows whose first cell matches ``first_cell``."""
    rows = []
    for line in TEXT.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if first_cell.fullmatch(cells[0]):
                rows.append(cells)
    return rows


def refs_in(cell: str) -> list[str]:
    return [s for s in re.findall(r"`([^`\n]+)`", cell) if REFERENCE.fullmatch(s)]


def test_the_page_names_code():
    assert len(REFERENCES) > 100, "the page lost its references (or the syntax changed)"


@pytest.mark.parametrize("ref", REFERENCES)
def test_every_reference_imports(ref):
    resolve(ref)


def test_references_use_one_syntax():
    """No short forms (``solve.solve_frames``, ``io/markers.py:_finish``): they go stale
    unseen. File names and the repository paths named must exist."""
    bad, missing = [], []
    for span in SPANS:
        if REFERENCE.fullmatch(span):
            continue
        if DOTTED.fullmatch(span) and span.rsplit(".", 1)[1] not in FILE_SUFFIXES:
            bad.append(span)
        elif COLON.fullmatch(span) or ".py:" in span:
            bad.append(span)
        elif span.startswith(REPO_DIRS) and not glob.glob(str(REPO / span)):
            missing.append(span)
    assert not bad, f"write these as full lsfcorpus.<wing>.<module>.<name> references: {bad}"
    assert not missing, f"paths named in docs/ARCHITECTURE.md that do not exist: {missing}"


def test_every_command_is_in_the_stage_table():
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    rows = table_rows(re.compile(r"`lsfcorpus [a-z-]+`"))
    commands = [row[0].strip("`").split()[1] for row in rows]
    assert commands == list(PIPELINE_ORDER), (
        "the stage table must list every command of PIPELINE_ORDER once, in its order; "
        f"missing {sorted(set(PIPELINE_ORDER) - set(commands))}, "
        f"not commands {sorted(set(commands) - set(PIPELINE_ORDER))}")
    for command, row in zip(commands, rows, strict=True):
        func = sub.choices[command].get_default("func")
        assert refs_in(row[1]) == [f"{func.__module__}.{func.__qualname__}"], (
            f"`lsfcorpus {command}` runs {func.__module__}.{func.__qualname__}, "
            f"the page says {row[1]}")
        wing = [r for r in refs_in(row[2]) if not r.startswith("lsfcorpus.cli.")]
        assert wing, f"`lsfcorpus {command}`: name the wing function it calls"


def test_every_paper_equation_names_a_function():
    rows = {int(row[0]): row for row in table_rows(re.compile(r"[1-9]"))}
    assert sorted(rows) == list(range(1, 10)), "one row per paper equation, 1 to 9"
    for eq, row in rows.items():
        assert any(callable(resolve(r)) for r in refs_in(row[2])), f"eq. {eq}: name its function"


#: What each wing may import (besides itself), from the page's data flow.
BASE = {"errors", "arrays", "config", "__init__"}
ALLOWED = {
    "errors": set(),
    "arrays": set(),
    "config": {"errors"},
    "io": BASE,
    "synthesis": BASE | {"io"},
    "annotation": BASE | {"io", "synthesis"},
    "corpus": BASE | {"io", "synthesis", "annotation"},
    "report": BASE | {"io", "synthesis", "annotation", "corpus"},
    "demo": BASE | {"io"},
}


def test_wings_import_one_way():
    src = REPO / "src" / "lsfcorpus"
    wrong = []
    for path in sorted(src.rglob("*.py")):
        rel = path.relative_to(src).parts
        wing = rel[0] if len(rel) > 1 else path.stem
        if wing not in ALLOWED:
            continue  # cli and the entry points use every wing
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for name in names:
                parts = name.split(".")
                if parts[0] != "lsfcorpus":
                    continue
                target = parts[1] if len(parts) > 1 else "__init__"
                if target != wing and target not in ALLOWED[wing]:
                    wrong.append(f"{path.relative_to(REPO)}:{node.lineno} imports {name}")
    assert not wrong, "imports against the data flow of docs/ARCHITECTURE.md:\n" + "\n".join(wrong)


#: Sizes the page must justify in its "Remaining items" (issue 15 §4: ~500 and ~100 lines).
MODULE_LINES, FUNCTION_LINES = 500, 100


def _large_code() -> tuple[list[str], list[str]]:
    """Dotted names of the modules over MODULE_LINES lines and of the functions of
    FUNCTION_LINES lines or more (docstrings included)."""
    src = REPO / "src"
    modules, functions = [], []
    for path in sorted((src / "lsfcorpus").rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        dotted = ".".join(path.relative_to(src).with_suffix("").parts)
        if text.count("\n") > MODULE_LINES:
            modules.append(dotted)

        def visit(node: ast.AST, prefix: str) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    name = f"{prefix}.{child.name}"
                    if (not isinstance(child, ast.ClassDef)
                            and child.end_lineno - child.lineno + 1 >= FUNCTION_LINES):
                        functions.append(name)
                    visit(child, name)

        visit(ast.parse(text), dotted)
    return modules, functions


def test_large_modules_and_functions_are_justified():
    section = TEXT.split("## Remaining items", 1)[-1].split("\n## ", 1)[0]
    named = set(refs_in(section))
    modules, functions = _large_code()
    missing = [m for m in modules + functions if m not in named]
    assert not missing, ("over ~500 lines (modules) or ~100 lines (functions) and not "
                         f"justified under 'Remaining items' in docs/ARCHITECTURE.md: {missing}")
