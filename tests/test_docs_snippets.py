"""The documentation cannot rot: every ```python block of README.md and docs/**/*.md runs, and every `rlaif ...`
command line in them parses with the CLI's own parser.

A block whose first line is ``# snippet: skip (REASON)`` is reported as skipped with that reason (one test per
block, named FILE:LINE). Blocks run in this process, each in a fresh namespace and an empty working directory, so
the interpreter's imports are paid once. Command lines are read from fenced shell blocks and from inline code
spans; each is parsed by the sub-command's argument parser (flags and their types), without running anything.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import re
import shlex
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```[ \t]*$", re.M | re.S)
SKIP = re.compile(r"^#\s*snippet:\s*skip\b\s*(?:\((?P<why>.*)\))?", re.I)
SHELL = {"", "bash", "sh", "shell", "console"}


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _blocks():
    for path in DOCS:
        text = path.read_text()
        for m in FENCE.finditer(text):
            yield path, text.count("\n", 0, m.start()) + 1, m.group(1).lower(), m.group(2)


PYTHON = [pytest.param(f"{_rel(p)}:L{line}", code, id=f"{_rel(p)}:L{line}")
          for p, line, lang, code in _blocks() if lang in ("python", "py")]


@pytest.mark.parametrize("where, code", PYTHON)
def test_python_block_runs(where, code, tmp_path, monkeypatch):
    first = code.lstrip().splitlines()[0] if code.strip() else ""
    skip = SKIP.match(first)
    if skip:
        pytest.skip(f"{where}: marked in the docs: {skip.group('why') or 'no reason given'}")
    monkeypatch.chdir(tmp_path)  # snippets may write runs/..., labels.jsonl: keep them out of the checkout
    exec(compile(code, f"<{where}>", "exec"), {"__name__": "__docs_snippet__"})


# ------------------------------------------------------------------ command lines
def _command_lines():
    """(where, argv after `rlaif`) of every `rlaif SUB ...` in shell blocks and inline code spans."""
    out = []
    for path in DOCS:
        text = path.read_text()
        for m in FENCE.finditer(text):
            if m.group(1).lower() not in SHELL:
                continue
            line0 = text.count("\n", 0, m.start()) + 2
            joined = re.sub(r"\\\n", " ", m.group(2))  # line continuations
            for i, line in enumerate(joined.splitlines()):
                out += [(f"{_rel(path)}:L{line0 + i}", argv) for argv in _rlaif_argvs(line)]
        prose = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
        for m in re.finditer(r"(?<!`)`([^`\n]+(?:\n[^`\n]+)*)`(?!`)", prose):
            span = m.group(1).replace("\n", " ")
            if re.match(r"\s*(\S*/)?rlaif\s", span) or " -m rlaif_recipes.cli " in span:
                where = f"{_rel(path)}:L{prose.count(chr(10), 0, m.start()) + 1}"
                out += [(where, argv) for argv in _rlaif_argvs(span)]
    return out


def _rlaif_argvs(line: str) -> list[list[str]]:
    """The `rlaif` invocations of one shell line (comments dropped; `;`, `&&`, `|` separate commands)."""
    try:
        tokens = shlex.split(line, comments=True)
    except ValueError:
        return []
    argvs, current = [], None
    for tok in tokens:
        if tok in (";", "&&", "||", "|"):
            current = None
            continue
        if current is not None:
            current.append(tok)
        elif tok == "rlaif" or tok.endswith("/rlaif"):
            current = []
            argvs.append(current)
        elif tok == "rlaif_recipes.cli":  # python -m rlaif_recipes.cli SUB ..., torchrun ... -m rlaif_recipes.cli SUB
            current = []
            argvs.append(current)
    # `rlaif COMMAND --help`: an upper-case placeholder stands for any command
    return [a for a in argvs if a and not a[0].startswith("-") and not re.fullmatch(r"[A-Z][A-Z_]*", a[0])]


COMMANDS = _command_lines()


def _cli():
    try:
        return importlib.import_module("rlaif_recipes.cli")
    except ModuleNotFoundError:
        return importlib.import_module("recipes.cli")


def test_the_docs_name_commands():
    assert len(COMMANDS) > 20, "the command-line check found almost no `rlaif ...` lines: is its parser broken?"


@pytest.mark.parametrize("argv", [pytest.param(a, id=f"{w}:{a[0]}") for w, a in COMMANDS])
def test_command_line_parses(argv):
    cli = _cli()
    config = importlib.import_module(cli.__name__.rsplit(".", 1)[0] + "._config")
    sub, rest = argv[0], argv[1:]
    assert sub in cli.COMMANDS, f"`rlaif {sub}` is not a command; the commands are {', '.join(cli.COMMANDS)}"
    module = importlib.import_module(cli.COMMANDS[sub][0])
    positional = getattr(module, "POSITIONAL", None)
    if positional and rest and not rest[0].startswith("-"):
        rest = [f"--{positional}", *rest]
    parser = config._build_parser(module.CONFIG, f"rlaif {sub}", None)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            parser.parse_args(rest)
    except SystemExit as exc:
        assert exc.code == 0, f"`rlaif {' '.join(argv)}` does not parse: {err.getvalue().strip().splitlines()[-1]}"
