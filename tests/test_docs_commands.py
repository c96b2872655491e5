"""Every `stvision ...` command shown in the README and docs/ parses with today's command line
(no stale option, no deprecated spelling): the docs cannot drift from the CLI unseen."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from stvision.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _commands(path: Path) -> list[str]:
    out = []
    for block in re.findall(r"```(?:bash|sh|console)?\n(.*?)```", path.read_text(), re.S):
        text = block.replace("\\\n", " ")
        for line in text.splitlines():
            line = line.split(" #")[0].strip()
            if line.startswith("$ "):
                line = line[2:]
            for part in re.split(r"&&|\|\||;|\|", line):
                part = part.strip()
                words = part.split()
                # (a line of output such as "stvision extract: error: ..." is not a command)
                if words[:1] == ["stvision"] and len(words) > 1 and not words[1].endswith(":"):
                    out.append(part)
    return out


CASES = [(p.name, c) for p in DOCS for c in _commands(p)]


def test_the_docs_show_commands() -> None:
    assert len(CASES) >= 15


@pytest.mark.parametrize(("doc", "command"), CASES)
def test_documented_command_parses(doc: str, command: str, capsys) -> None:
    argv = shlex.split(command)[1:]
    argv = [a for a in argv if not a.startswith(">")]  # shell redirections
    if "--help" in argv or "-h" in argv or argv[:1] == ["--version"]:
        return
    try:
        build_parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"{doc}: {command!r} does not parse: {capsys.readouterr().err.strip()}")
        raise exc
    err = capsys.readouterr().err
    assert "deprecated" not in err, f"{doc}: {command!r} uses an old spelling: {err}"
