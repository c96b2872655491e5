"""``stvision extract --out-dir``: the campaign's command-line side (see
:mod:`stvision.campaign` for the manifest and the executors)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from stvision.commands.extract import (
    _outputs,
    _worker,
    camera_motion_path,
    check_extract_outputs,
)

__all__ = ["run_campaign"]


def _files(outputs: dict[str, Path | None]) -> list[Path]:
    """Every file a video's extraction may write (its camera motion beside the CSV too)."""
    files = [p for p in outputs.values() if p is not None]
    if outputs.get("csv") is not None:
        files.append(camera_motion_path(outputs["csv"]))
    return files


def run_campaign(
    args: argparse.Namespace, videos: list[str], kwargs: dict[str, Any], tty: bool
) -> int:
    """``--out-dir``: every video into DIR, resumable through DIR's manifest, locally or on a
    Dask cluster (:mod:`stvision.campaign`)."""
    from stvision.campaign import Manifest, connect, fingerprint, options_key, run_videos

    manifest = Manifest.load(args.out_dir)
    key = options_key(
        {k: v for k, v in kwargs.items() if k != "force"}, files=[args.targets, args.camera]
    )
    one = len(videos) == 1
    fps = {v: fingerprint(v) for v in videos}
    jobs = []
    for v in videos:
        outs = _outputs(v, args, True)
        if manifest.is_done(v, fps[v], key):
            jobs.append((v, {}))  # skipped by run_videos
            continue
        # outputs an earlier run of this campaign wrote (an interrupted video's partial
        # result) are replaced without --force; any other existing file needs it
        owned = all(manifest.owns(p) for p in _files(outs) if p.exists())
        force = args.force or owned
        check_extract_outputs(videos, outs, targets=args.targets, camera=args.camera, force=force)
        kw = {**kwargs, "force": force, "outputs": outs, "progress": tty and one}
        if one and not args.cluster:
            kw["jobs"] = args.jobs  # one video: --jobs N splits it into segments
        jobs.append((v, kw))

    def outputs_of(v: str) -> list[str]:
        return [str(p) for p in _files(_outputs(v, args, True))]

    client = connect(args.cluster, args.cluster_timeout_s) if args.cluster else None
    try:
        code = run_videos(
            _worker,
            jobs,
            manifest,
            options=key,
            outputs_of=outputs_of,
            processes=1 if one else args.jobs,
            client=client,
            report=lambda text: print(text, flush=True),
            fingerprints=fps,
        )
    finally:
        if client is not None:
            client.close()
    c = manifest.counts()
    print(
        f"campaign {manifest.path}: "
        + ", ".join(f"{c[s]} {s}" for s in ("done", "interrupted", "failed") if s in c)
    )
    return code
