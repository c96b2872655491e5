"""The command line's shape: help, usage errors, exit codes."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from stvision import cli
from stvision.cli import ORDER, commands, main
from stvision.commands.bench import find_benchmarks


def test_top_level_help(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in commands():
        assert name in out


def test_builtin_commands_are_registered_in_help_order() -> None:
    names = list(commands())
    assert names[: len(ORDER)] == list(ORDER)


def test_other_commands_come_after_the_builtins_sorted(monkeypatch) -> None:
    eps = [
        EntryPoint(name, f"pkg.{name}", cli.GROUP) for name in ("zeta", "simulate", "alpha", "demo")
    ]
    monkeypatch.setattr(cli, "entry_points", lambda group: [e for e in eps if e.group == group])
    assert list(commands()) == ["demo", "simulate", "alpha", "zeta"]


def test_bench_finds_the_checkout_not_the_working_directory(tmp_path, monkeypatch) -> None:
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "__main__.py").write_text("raise SystemExit('wrong one')\n")
    monkeypatch.chdir(tmp_path)
    root = find_benchmarks()
    assert root == Path(cli.__file__).resolve().parents[1] != tmp_path.resolve()
    assert (root / "benchmarks" / "__main__.py").is_file()


@pytest.mark.parametrize("name", ORDER)
def test_every_subcommand_has_help(name: str, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: stvision {name}")


def test_unknown_command_is_one_line_exit_2(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["frobnicate"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "invalid choice" in err


def test_no_command_exits_2(capsys) -> None:
    assert main([]) == 2


@pytest.mark.slow
def test_user_error_is_one_line_without_traceback() -> None:
    """A UserError from a subcommand: one line on stderr, exit 2, no traceback."""
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "stvision",
            "extract",
            "/nonexistent/video.mkv",
            "--targets",
            "/nonexistent/targets.yaml",
            "-o",
            "/nonexistent/out.csv",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stvision extract: error:"), r.stderr
    assert "Traceback" not in r.stderr


def test_version() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "stvision", "--version"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout.startswith("stvision ")
