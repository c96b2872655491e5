"""The recorded video (../shared/datasets/building-model-4storey): all 28 dots through the jumps."""

from __future__ import annotations

import glob
from pathlib import Path

import numpy as np
import pytest

from stvision.records import Frame
from stvision.targets import load_targets
from stvision.track import make_tracker

REPO = Path(__file__).resolve().parents[1]
VIDEO = REPO.parent / "shared" / "datasets" / "building-model-4storey"
TARGETS = REPO / "datasets" / "building-model-4storey.targets.yaml"


@pytest.mark.slow
@pytest.mark.skipif(not VIDEO.is_dir(), reason="../shared dataset not available")
def test_recorded_video_all_dots_tracked_and_floors_consistent():
    import cv2

    cfg = load_targets(TARGETS)
    assert len(cfg.targets) == 28 and all(t.kind == "dot" for t in cfg.targets)
    trk = make_tracker(cfg)
    files = sorted(glob.glob(str(VIDEO / "frames" / "*.jpg")))[:140]  # release at ~86
    P = np.full((len(files), 28, 2), np.nan)
    for k, f in enumerate(files):
        g = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
        for j, o in enumerate(trk.track(Frame(k, k / 20.0, g))):
            P[k, j] = (o.u_px, o.v_px)
    assert np.isfinite(P).all()  # every dot, every frame
    D = P - P[0]
    assert np.ptp(D[:, 21:, 0], axis=0).min() > 100  # the top floor really moved (~170 px)
    for fl in range(4):
        idx = list(range(7 * fl, 7 * fl + 7))
        for i in idx:
            ref = D[:, [j for j in idx if j != i], 0].mean(axis=1)
            A = np.stack([np.ones_like(ref), ref], axis=1)
            r = D[:, i, 0] - A @ np.linalg.lstsq(A, D[:, i, 0], rcond=None)[0]
            # a wrong lock (neighbour dot ~155 px away) would leave residuals of tens of px
            assert np.abs(r).max() < 2.0, (fl, i)
            assert np.sqrt(np.mean(r**2)) < 0.6, (fl, i)
