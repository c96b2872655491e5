"""Campaigns (extract --out-dir): the manifest skips what is done and retries the rest,
results on a Dask LocalCluster are byte-identical to a local run, clear errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from stvision.campaign import Entry, Manifest, fingerprint, options_key
from stvision.cli import main


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("campaign") / "scene"
    argv = ["synth", "-o", str(out), "--duration-s", "0.4", "--fps", "60"]
    argv += ["--resolution", "640x360", "--size-mm", "120", "--no-progress"]
    assert main(argv) == 0
    return out


def _videos(scene: Path, tmp: Path, names: list[str]) -> list[str]:
    folder = tmp / "videos"
    folder.mkdir(exist_ok=True)
    out = []
    for n in names:
        p = folder / f"{n}.mkv"
        shutil.copyfile(scene / "video.mkv", p)
        out.append(str(p))
    return out


def _extract(scene: Path, videos: list[str], out_dir: Path, *extra: str) -> int:
    argv = ["extract", *videos, "--camera", str(scene / "camera.yaml")]
    argv += ["--targets", str(scene / "targets.yaml"), "--out-dir", str(out_dir), *extra]
    return main(argv)


def test_manifest_round_trip_and_errors(tmp_path: Path) -> None:
    m = Manifest.load(tmp_path)
    assert m.entries == {}
    m.record(Entry(video="a.mkv", status="done", exit_code=0, outputs=["x.csv"], options="k"))
    again = Manifest.load(tmp_path)
    assert again.entries["a.mkv"].status == "done" and again.counts() == {"done": 1}
    assert again.owns("x.csv") and not again.owns("y.csv")
    assert not again.is_done("a.mkv", {}, "k")  # x.csv does not exist
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(Exception, match="manifest.json: not a readable campaign manifest"):
        Manifest.load(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": 99, "videos": []}))
    with pytest.raises(Exception, match="not a campaign manifest of format 1"):
        Manifest.load(tmp_path)


def test_options_key_follows_options_and_file_contents(tmp_path: Path) -> None:
    f = tmp_path / "targets.yaml"
    f.write_text("a")
    k1 = options_key({"fps": None, "rest": None}, [str(f)])
    assert k1 == options_key({"rest": None, "fps": None}, [str(f)])
    assert k1 != options_key({"fps": 30.0, "rest": None}, [str(f)])
    f.write_text("b")
    assert k1 != options_key({"fps": None, "rest": None}, [str(f)])


def test_fingerprint_changes_with_the_file(tmp_path: Path) -> None:
    p = tmp_path / "v.mkv"
    p.write_bytes(b"12345")
    a = fingerprint(p)
    p.write_bytes(b"123456")
    assert fingerprint(p) != a and fingerprint(tmp_path / "none") == {"missing": True}


@pytest.mark.slow
def test_rerun_skips_done_videos_and_retries_failed_ones(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    videos = _videos(scene, tmp_path, ["run1", "run2"])
    broken = Path(videos[0]).with_name("run3.mkv")
    broken.write_bytes(b"this is not a video")
    videos.append(str(broken))
    out = tmp_path / "out"
    code = _extract(scene, videos, out)
    text = capsys.readouterr().out
    assert code == 2 and "[3/3]" in text
    m = Manifest.load(out)
    assert {v: e.status for v, e in m.entries.items()} == {
        videos[0]: "done",
        videos[1]: "done",
        str(broken): "failed",
    }
    first = {p: Path(p).read_bytes() for p in m.entries[videos[0]].outputs}
    mtimes = {p: Path(p).stat().st_mtime_ns for p in first}
    assert first and all(p.endswith(".csv") for p in first)
    # the broken file is replaced by a good one: only it runs again, no --force needed
    shutil.copyfile(videos[0], broken)
    code = _extract(scene, videos, out)
    text = capsys.readouterr().out
    assert code == 0
    assert text.count("skipped (done in an earlier run") == 2 and "[3/3]" in text
    assert Manifest.load(out).counts() == {"done": 3}
    assert {p: Path(p).stat().st_mtime_ns for p in first} == mtimes  # untouched
    # the same video under another name gives the same result bytes
    assert (out / "run3.csv").read_bytes() == (out / "run1.csv").read_bytes()
    # a changed option makes every video stale: all run again, replacing their own outputs
    code = _extract(scene, videos, out, "--positions", "measured")
    assert code == 0 and "skipped" not in capsys.readouterr().out


@pytest.mark.slow
def test_an_output_the_campaign_did_not_write_needs_force(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    videos = _videos(scene, tmp_path, ["a"])
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.csv").write_text("somebody else's file\n")
    assert _extract(scene, videos, out) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "a.csv").read_text() == "somebody else's file\n"


@pytest.mark.slow
def test_dask_local_cluster_gives_byte_identical_results(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    distributed = pytest.importorskip("distributed")
    videos = _videos(scene, tmp_path, ["v1", "v2"])
    local = tmp_path / "local"
    assert _extract(scene, videos, local) == 0
    with distributed.LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        remote = tmp_path / "remote"
        code = _extract(scene, videos, remote, "--cluster", cluster.scheduler_address)
    text = capsys.readouterr().out
    assert code == 0 and "[2/2]" in text
    for name in ("v1.csv", "v2.csv"):
        assert (remote / name).read_bytes() == (local / name).read_bytes()
    assert Manifest.load(remote).counts() == {"done": 2}


@pytest.mark.slow
def test_unreachable_cluster_is_a_clear_error(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    videos = _videos(scene, tmp_path, ["v"])
    addr = f"tcp://127.0.0.1:{port}"
    code = _extract(scene, videos, tmp_path / "o", "--cluster", addr, "--cluster-timeout-s", "2")
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "cannot reach the Dask scheduler" in err[0] and str(port) in err[0]
    assert not (tmp_path / "o" / "v.csv").exists()


def test_cluster_needs_out_dir(scene: Path, tmp_path: Path, capsys) -> None:
    argv = ["extract", str(scene / "video.mkv"), "--targets", str(scene / "targets.yaml")]
    argv += ["-o", str(tmp_path / "r.csv"), "--cluster", "tcp://127.0.0.1:1"]
    assert main(argv) == 2
    assert "--cluster needs --out-dir" in capsys.readouterr().err
