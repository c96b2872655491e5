"""Frame sources: time stamps, corrupt/truncated files, image sequences, pacing."""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np
import pytest

from stvision.errors import InputError
from stvision.records import Frame
from stvision.sources import (
    CameraSource,
    ImageSequenceSource,
    VideoSource,
    natural_key,
    open_source,
)
from stvision.synth.sources import SyntheticSource


def write_video(path, n=30, fps=25.0, size=(64, 48), codec="FFV1"):
    """Frames whose content encodes their index (value 5 * i + noise-free texture)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, size, False)
    assert w.isOpened()
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 40, (size[1], size[0]), dtype=np.uint8)
    for i in range(n):
        img = tex.copy()
        img[:8, :8] = 5 * i
        w.write(img)
    w.release()
    return path


def test_video_timestamps_from_container_and_override(tmp_path):
    p = write_video(tmp_path / "a.mkv", n=12, fps=25.0)
    with VideoSource(p, grey=True) as src:
        assert src.size == (64, 48) and src.fps == 25.0
        frames = list(src)
    assert [f.index for f in frames] == list(range(12))
    np.testing.assert_allclose([f.t_s for f in frames], np.arange(12) / 25.0, atol=1e-9)
    assert frames[3].image.ndim == 2 and frames[3].image[0, 0] == 15
    with VideoSource(p, fps=100.0) as src:
        frames = list(src)
    np.testing.assert_allclose([f.t_s for f in frames], np.arange(12) / 100.0)
    assert frames[0].image.ndim == 3 and frames[0].t_capture_ns == 0


@pytest.mark.parametrize("fps", [120.0, 240.0, 59.94])
def test_millisecond_stamps_are_snapped_to_the_frame_grid(tmp_path, fps):
    """Matroska stores whole-ms stamps (8, 8, 9 ms steps at 120 fps); the source restores the
    uniform grid, since +-0.5 ms of jitter would become acceleration noise downstream."""
    p = write_video(tmp_path / "fast.mkv", n=40, fps=fps)
    cap = cv2.VideoCapture(str(p))
    raw = []
    while cap.read()[0]:
        raw.append(cap.get(cv2.CAP_PROP_POS_MSEC))
    cap.release()
    steps = np.diff(raw)
    assert np.allclose(raw, np.round(raw)) and np.ptp(steps) >= 1.0  # the container jitters
    with VideoSource(p, grey=True) as src:
        t = np.array([f.t_s for f in src])
    np.testing.assert_allclose(np.diff(t), 1 / fps, atol=1e-9)
    assert np.max(np.abs(t * 1000 - (np.array(raw) - raw[0]))) <= 0.5 + 1e-6


def test_truncated_video_keeps_decoded_frames(tmp_path, caplog):
    p = write_video(tmp_path / "a.mkv", n=40)
    data = p.read_bytes()
    q = tmp_path / "trunc.mkv"
    q.write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.WARNING), VideoSource(q, grey=True) as src:
        frames = list(src)
    assert 5 < len(frames) < 40
    for f in frames:  # content still matches the index
        assert int(f.image[0, 0]) == 5 * f.index
    assert src.problems and "last good frame" in src.problems[-1]
    assert f"frame {frames[-1].index}" in caplog.text


def test_corrupt_middle_skips_and_keeps_indices(tmp_path):
    p = write_video(tmp_path / "a.mkv", n=40)
    d = bytearray(p.read_bytes())
    rng = np.random.default_rng(1)
    a = len(d) // 3
    d[a : a + 1500] = rng.integers(0, 256, 1500, dtype=np.uint8).tobytes()
    q = tmp_path / "bad.mkv"
    q.write_bytes(bytes(d))
    with VideoSource(q, grey=True) as src:
        frames = list(src)
    assert 20 < len(frames) < 40
    assert frames[-1].index == 39  # the frames after the damage are still read
    for f in frames:
        assert f.t_s == pytest.approx(f.index / 25.0)
        if f.index < 10 or f.index > 25:  # away from the damaged bytes: intact content
            assert int(f.image[0, 0]) == 5 * f.index
    assert src.skipped >= 1 and any("undecodable" in m for m in src.problems)


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        VideoSource(tmp_path / "nope.mkv")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(InputError, match="cannot open"):
        VideoSource(junk)
    with pytest.raises(InputError, match="not found"):
        open_source(tmp_path / "nope.mkv")


def test_image_sequence_natural_order(tmp_path):
    for i in (1, 2, 10, 11, 3):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), np.full((10, 12), 10 * i, np.uint8))
    (tmp_path / "img5.png").write_bytes(b"broken")  # unreadable: skipped
    assert sorted(["a10", "a2", "a1"], key=natural_key) == ["a1", "a2", "a10"]
    with pytest.raises(InputError, match="fps"):
        ImageSequenceSource(tmp_path, None)
    with ImageSequenceSource(tmp_path, 50.0, grey=True) as src:
        frames = list(src)
    assert [int(f.image[0, 0]) for f in frames] == [10, 20, 30, 100, 110]
    assert [f.index for f in frames] == [0, 1, 2, 4, 5]  # img5 keeps its slot
    assert frames[3].t_s == pytest.approx(4 / 50.0)
    assert src.skipped == 1
    glob_src = open_source(str(tmp_path / "img1*.png"), fps=10.0)
    assert isinstance(glob_src, ImageSequenceSource) and glob_src.frame_count == 3
    with pytest.raises(InputError, match="no images"):
        ImageSequenceSource(tmp_path / "zzz*.png", 10.0)


def test_synthetic_source_pacing():
    imgs = [np.zeros((4, 4, 3), np.uint8) for _ in range(6)]
    items = [Frame(i, i / 100.0, im) for i, im in enumerate(imgs)]
    t0 = time.monotonic()
    with SyntheticSource(frames=items, realtime=True, grey=True) as src:
        out = list(src)
    assert time.monotonic() - t0 >= 0.045
    assert all(f.image.ndim == 2 for f in out)
    caps = np.array([f.t_capture_ns for f in out])
    # paced: each frame's capture time is its due time, the stamps' 10 ms apart
    np.testing.assert_allclose(np.diff(caps), 10_000_000, atol=1)
    fast = list(SyntheticSource(frames=[(0.5, imgs[0]), (0.6, imgs[1])]))
    assert [f.t_s for f in fast] == [0.5, 0.6] and fast[1].t_capture_ns == 0


def test_camera_source_on_a_stream(tmp_path):
    """A camera is any OpenCV capture: a file stands in for the device."""
    p = write_video(tmp_path / "cam.mkv", n=5)
    with CameraSource(str(p), grey=True) as cam:
        frames = list(cam)
    assert len(frames) == 5
    caps = [f.t_capture_ns for f in frames]
    assert all(b > a for a, b in zip(caps, caps[1:], strict=False)) and caps[0] > 0
    assert frames[0].t_s == 0.0 and frames[-1].t_s > 0
    with pytest.raises(InputError):
        CameraSource(str(tmp_path / "missing.mkv"))


def test_grey_video_decoded_grey_directly_and_identically(tmp_path):
    p = write_video(tmp_path / "g.mkv", n=6)
    with VideoSource(p, grey=True) as src:
        assert src.decodes_grey
        direct = [f.image for f in src]
    with VideoSource(p) as src:  # the BGR expansion, converted here
        via_bgr = [cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in src]
    assert all(a.ndim == 2 and a.dtype == np.uint8 for a in direct)
    np.testing.assert_array_equal(np.array(direct), np.array(via_bgr))
    # a colour video is not grey at the decoder: converted after decoding as before
    q = tmp_path / "c.avi"
    w = cv2.VideoWriter(str(q), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48), True)
    for i in range(3):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    with VideoSource(q, grey=True) as src:
        assert not src.decodes_grey
        assert all(f.image.ndim == 2 for f in src)
