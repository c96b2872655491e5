"""The command line's shared conventions: renamed options keep their old spelling with a
one-line notice, help shows defaults only where they exist, logging options after the
subcommand, units in time options' names, and the printed sheets' paper check."""

from __future__ import annotations

import argparse

import pytest

from stvision.cli import build_parser, main
from stvision.cli_options import _Deprecated
from stvision.commands.board import paper_warning

#: (subcommand argv prefix, old spelling, new spelling, value)
RENAMED = [
    (["synth", "-o", "d"], "--duration", "--duration-s", "2.5"),
    (["synth", "-o", "d"], "--noise", "--noise-grey", "1.5"),
    (["synth", "-o", "d"], "--exposure", "--exposure-fraction", "0.25"),
    (["synth", "-o", "d"], "--tag-mm", "--size-mm", "90"),
    (["synth", "-o", "d"], "--peak-mm", "--peak-disp-mm", "12"),
    (["synth-calib"], "--noise", "--noise-grey", "3"),
    (["demo"], "--duration", "--duration-s", "1.5"),
    (["demo"], "--sim-duration", "--sim-duration-s", "4"),
    (["live", "--source", "synthetic"], "--duration", "--duration-s", "2"),
    (["live", "--source", "synthetic"], "--coast", "--coast-s", "0.02"),
    (["live", "--source", "synthetic"], "--latency-offset", "--latency-offset-s", "0.004"),
    (["listen", "udp://127.0.0.1:0", "-o", "x.csv"], "--duration", "--duration-s", "3"),
    (["listen", "udp://127.0.0.1:0", "-o", "x.csv"], "--idle-timeout", "--idle-timeout-s", "2"),
    (["extract", "v.mkv", "--targets", "t.yaml"], "--rest", "--rest-s", "0:1"),
    (["extract", "v.mkv", "--targets", "t.yaml"], "--check-seconds", "--check-s", "3"),
]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


@pytest.mark.parametrize(("prefix", "old", "new", "value"), RENAMED)
def test_old_spelling_does_what_the_new_one_does_with_one_notice(
    prefix: list[str], old: str, new: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = build_parser()
    want = parser.parse_args([*prefix, new, value])
    assert capsys.readouterr().err == ""
    got = parser.parse_args([*prefix, old, value])
    err = capsys.readouterr().err.strip().splitlines()
    assert vars(got) == vars(want)
    assert len(err) == 1 and old in err[0] and new in err[0] and "deprecated" in err[0]


def test_old_spellings_are_hidden_from_help_and_bounded_like_the_new() -> None:
    subs = _subparsers()
    for prefix, old, new, _ in RENAMED:
        sp = subs[prefix[0]]
        text = sp.format_help()
        assert new in text and f"{old} " not in text.replace(new, "")
        if old == "--rest":  # T0:T1, parsed by the command (test_extract_cli)
            continue
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args([*prefix, old, "nan"])
        assert exc.value.code == 2


def test_help_shows_defaults_only_where_they_exist_and_marks_required() -> None:
    for name, sp in _subparsers().items():
        text = " ".join(sp.format_help().split())
        assert "(default: None)" not in text, name
        assert "(default: [])" not in text, name
        for action in sp._actions:
            if action.help == argparse.SUPPRESS or not action.option_strings:
                continue
            helped = sp.formatter_class(sp.prog)._get_help_string(action)
            assert helped.count("(default:") <= 1, (name, action.option_strings)
            if action.required:
                assert "(required)" in helped, (name, action.option_strings)


def test_every_option_has_help_and_a_metavar_or_choices() -> None:
    # the measurement subcommands (the controller's follow the same rule in their module)
    for name in ("demo", "synth", "synth-calib", "calibrate", "board", "tags", "extract"):
        for action in _subparsers()[name]._actions:
            if not action.option_strings or isinstance(action, _Deprecated):
                continue
            assert action.help, (name, action.option_strings)
            if action.nargs != 0 and action.option_strings != ["-h", "--help"]:
                assert action.metavar or action.choices, (name, action.option_strings)


def test_time_options_carry_their_unit() -> None:
    for name in ("demo", "synth", "extract", "live", "listen", "compare"):
        for action in _subparsers()[name]._actions:
            if isinstance(action, _Deprecated) or action.metavar != "S":
                continue
            assert action.option_strings[-1].endswith("-s"), (name, action.option_strings)


def test_logging_options_after_the_subcommand() -> None:
    parser = build_parser()
    for argv in (
        ["-v", "tags", "--ids", "0", "--size-mm", "50", "-o", "t.png"],
        ["tags", "--ids", "0", "--size-mm", "50", "-o", "t.png", "-v"],
    ):
        args = parser.parse_args(argv)
        assert args.verbose is True and args.debug is False
    args = parser.parse_args(["tags", "--ids", "0", "--size-mm", "50", "-o", "t.png", "--debug"])
    assert args.debug is True and args.verbose is False


def test_folder_outputs_are_dash_o_out() -> None:
    subs = _subparsers()
    for name in ("demo", "synth", "synth-calib"):
        flags = {s for a in subs[name]._actions for s in a.option_strings}
        assert {"-o", "--out"} <= flags, name


def test_paper_warning_by_size() -> None:
    # A4 is 210 x 297 mm with 5 mm printer margins: 200 x 287 mm printable, either way
    assert paper_warning(200, 287, "a4") is None
    assert paper_warning(287, 200, "a4") is None
    w = paper_warning(201, 287, "a4")
    assert w is not None and "A3" in w and "201 x 287" in w
    w = paper_warning(500, 500, "a4")
    assert w is not None and "split" in w
    assert paper_warning(500, 500, "none") is None
    assert paper_warning(280, 400, "a3") is None


def test_tags_sheet_larger_than_the_paper_is_warned(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "t.png"
    assert main(["tags", "--ids", "0-3", "--size-mm", "150", "-o", str(out), "--dpi", "50"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "A4" in err
    out2 = tmp_path / "t2.png"
    argv = ["tags", "--ids", "0", "--size-mm", "100", "-o", str(out2), "--dpi", "50"]
    assert main(argv) == 0
    assert "warning" not in capsys.readouterr().err
