"""Safe outputs (stvision.outputs): refused before work, written whole or not at all."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest

from stvision.cli import main
from stvision.outputs import (
    AtomicFile,
    OutputError,
    StagedDir,
    atomic_path,
    check_output_dir,
    check_outputs,
)
from stvision.records import Feedback, State
from stvision.sinks.csv import CsvSink
from stvision.sinks.mcap import McapSink


def _fb(i: int) -> Feedback:
    st = {"a": State(i, i / 100, "a", 0.1 * i, 0.2, 1.0, 2.0, 3.0, 4.0, np.full(6, 0.01))}
    return Feedback(i, i, i / 100, st, 10**9 + i)


def _no_temporaries(folder: Path) -> bool:
    return not [
        p for p in folder.iterdir() if p.name.endswith((".part", ".tmp")) or ".tmp" in p.name
    ]


def test_output_that_is_an_input_or_twice_named_is_refused(tmp_path: Path) -> None:
    video = tmp_path / "victim.mkv"
    video.write_bytes(b"precious")
    link = tmp_path / "link.mkv"
    os.link(video, link)  # same inode, another name
    with pytest.raises(OutputError, match="is an input"):
        check_outputs({"-o": video}, inputs=[video], force=True)
    with pytest.raises(OutputError, match="is an input"):
        check_outputs({"-o": link}, inputs=[video], force=True)
    with pytest.raises(OutputError, match="name the same file"):
        check_outputs({"-o": tmp_path / "x.csv", "--plot": tmp_path / "x.csv"})
    with pytest.raises(OutputError, match="exists: give --force"):
        check_outputs({"-o": video})
    with pytest.raises(OutputError, match="it is a folder"):
        check_outputs({"-o": tmp_path}, force=True)
    assert video.read_bytes() == b"precious"


def test_atomic_file_keeps_the_earlier_file_on_failure(tmp_path: Path) -> None:
    out = tmp_path / "r.csv"
    out.write_text("earlier\n")
    f = AtomicFile(out)
    f.write("half a ro")
    f.abort()
    assert out.read_text() == "earlier\n" and _no_temporaries(tmp_path)
    with pytest.raises(RuntimeError), AtomicFile(out) as g:
        g.write("new")
        raise RuntimeError("writer failed")
    assert out.read_text() == "earlier\n" and _no_temporaries(tmp_path)
    with AtomicFile(out) as g:
        g.write("new\n")
    assert out.read_text() == "new\n" and _no_temporaries(tmp_path)


def test_disk_full_on_write_and_at_close_is_an_error_and_leaves_nothing(
    tmp_path: Path, monkeypatch
) -> None:
    """A patched writer: ENOSPC in the middle and at the final flush (the CSV sink)."""
    out = tmp_path / "r.csv"
    out.write_text("earlier\n")
    real_fsync = os.fsync

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    sink = CsvSink(out, ["a"])
    for i in range(10):
        sink.write(_fb(i))
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OutputError, match="No space left"):
        sink.close()
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert out.read_text() == "earlier\n" and _no_temporaries(tmp_path)
    # ENOSPC while writing a row (the file object's write fails)
    sink = CsvSink(out, ["a"])

    real = sink._f.file  # type: ignore[union-attr]

    class Full:  # the real file, whose write fails as on a full disk
        def write(self, s):  # noqa: ANN001
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):  # noqa: ANN001
            return getattr(real, name)

    sink._f.file = Full()  # type: ignore[union-attr]
    with pytest.raises(OutputError, match="No space left"):
        sink.write(_fb(0))
    assert out.read_text() == "earlier\n" and _no_temporaries(tmp_path)


def test_dev_full_is_an_error(tmp_path: Path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    with pytest.raises(OutputError, match="No space left"):
        with AtomicFile("/dev/full") as f:
            f.write("x" * 100_000)
    with pytest.raises(OutputError, match="No space left"), McapSink("/dev/full", ["a"]) as m:
        for i in range(2000):
            m.write(_fb(i))


def test_mcap_is_written_as_part_and_renamed(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    m = McapSink(out, ["a"])
    m.write(_fb(0))
    assert not out.exists() and (tmp_path / "run.mcap.part").exists()
    m.close()
    assert out.exists() and not (tmp_path / "run.mcap.part").exists()


def test_atomic_path_and_staged_dir(tmp_path: Path) -> None:
    p = tmp_path / "plot.png"
    with pytest.raises(ValueError), atomic_path(p) as tmp:
        tmp.write_bytes(b"half")
        raise ValueError("savefig failed")
    assert not p.exists() and _no_temporaries(tmp_path)
    d = tmp_path / "out"
    with StagedDir(d) as st:
        (st.staging / "a.txt").write_text("a")
        (st.staging / "sub").mkdir()
        (st.staging / "sub" / "b.txt").write_text("b")
    assert (d / "a.txt").read_text() == "a" and (d / "sub" / "b.txt").read_text() == "b"
    (d / "mine.txt").write_text("mine")
    with pytest.raises(OutputError, match="not empty"):
        check_output_dir(d)
    check_output_dir(d, force=True)
    with pytest.raises(KeyboardInterrupt), StagedDir(d) as st:
        (st.staging / "a.txt").write_text("A")
        raise KeyboardInterrupt
    assert (d / "a.txt").read_text() == "a"  # nothing moved in
    with StagedDir(d) as st:
        (st.staging / "a.txt").write_text("A")
    assert (d / "a.txt").read_text() == "A" and (d / "mine.txt").read_text() == "mine"
    assert not [x for x in d.iterdir() if x.name.startswith(".")]


def test_tags_and_board_refuse_and_respect_existing(tmp_path: Path, capsys) -> None:
    out = tmp_path / "t.png"
    assert main(["tags", "--ids", "0", "--size-mm", "20", "-o", str(out)]) == 0
    first = out.read_bytes()
    assert main(["tags", "--ids", "0-1", "--size-mm", "20", "-o", str(out)]) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == first
    assert main(["tags", "--ids", "0", "--size-mm", "20", "-o", str(tmp_path / "t.xyz")]) == 2
    assert main(["tags", "--ids", "0-1", "--size-mm", "20", "-o", str(out), "--force"]) == 0
    assert out.read_bytes() != first


def test_a_full_filesystem_leaves_no_partial_file(full_fs: Path, capsys) -> None:
    out = full_fs / "tags.png"
    code = main(["tags", "--ids", "0-15", "--size-mm", "40", "-o", str(out)])
    cap = capsys.readouterr()
    assert code == 2 and "No space left" in cap.err and "wrote" not in cap.out
    assert not out.exists() and _no_temporaries(full_fs)


@pytest.mark.parametrize("cmd", ["--help"])
def test_every_writing_command_documents_force(cmd: str, capsys) -> None:
    for name in ("extract", "calibrate", "board", "tags", "synth", "listen", "live", "recover",
                 "simulate", "control"):  # fmt: skip
        with pytest.raises(SystemExit):
            main([name, cmd])
        assert "--force" in capsys.readouterr().out, name
