"""A campaign: many videos extracted into one folder, resumable, on one machine or a cluster.

``stvision extract --out-dir DIR VIDEOS...`` writes ``DIR/manifest.json`` (:class:`Manifest`):
one entry per video with its status (``done``, ``failed``, ``interrupted``), exit status,
outputs, summary and the fingerprints of what it was made from (the video's size and
modification time, the options, the contents of the targets and camera files). A re-run of
the same command skips the videos recorded as done from the same inputs and runs the others
again: failed ones are retried, and the partial outputs an interrupted one left (what was
measured is kept) are replaced because the manifest records them as this campaign's own.

Where the per-video work runs (:func:`run_videos`):

- one after another in this process (``--jobs 1``);
- in ``--jobs N`` local processes (the default executor);
- on a Dask distributed cluster (``--cluster ADDRESS``, the optional ``distributed``
  package): the same function, so each video's files are byte-identical to a local run.
  The workers must see the videos and ``DIR`` at the same paths (shared storage).

The manifest is written by the coordinating process only, atomically after every video.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from stvision.errors import InputError, UserError

log = logging.getLogger(__name__)

__all__ = [
    "MANIFEST_NAME",
    "Entry",
    "Manifest",
    "fingerprint",
    "options_key",
    "run_videos",
    "ClusterError",
]

#: The manifest's file name inside the output folder.
MANIFEST_NAME = "manifest.json"
#: Version of the manifest's layout.
MANIFEST_FORMAT = 1

#: ``(video, exit status, summary text)`` of one video's work.
Outcome = tuple[str, int, str]


class ClusterError(UserError):
    """The Dask scheduler cannot be reached or used (exit status 2)."""


@dataclass
class Entry:
    """One video of a campaign, as recorded in the manifest.

    Attributes
    ----------
    video : str
        The video as given on the command line (the manifest's key).
    status : str
        ``"done"`` (exit status 0), ``"interrupted"`` (130: partial outputs kept) or
        ``"failed"`` (anything else).
    exit_code : int
        The video's exit status.
    outputs : list of str
        The files written for it.
    input : dict
        :func:`fingerprint` of the video when it was run.
    options : str
        :func:`options_key` of the run.
    summary : str
        What was printed for it.
    seconds : float
        Wall time of its work.
    finished_utc : str
        ISO 8601 time it finished.
    """

    video: str
    status: str
    exit_code: int
    outputs: list[str] = field(default_factory=list)
    input: dict[str, Any] = field(default_factory=dict)
    options: str = ""
    summary: str = ""
    seconds: float = 0.0
    finished_utc: str = ""


class Manifest:
    """``DIR/manifest.json``: what an earlier run of the campaign did (see module docstring)."""

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.path = Path(folder) / MANIFEST_NAME
        self.entries: dict[str, Entry] = {}

    @classmethod
    def load(cls, folder: str | os.PathLike[str]) -> Manifest:
        """The folder's manifest (empty if there is none yet).

        Raises
        ------
        InputError
            The file exists but is not a manifest (naming the file and what is wrong).
        """
        m = cls(folder)
        if not m.path.exists():
            return m
        try:
            data = json.loads(m.path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{m.path}: not a readable campaign manifest ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
            raise InputError(
                f"{m.path}: not a campaign manifest of format {MANIFEST_FORMAT} "
                "(move it away to start the campaign afresh)"
            )
        videos = data.get("videos")
        if not isinstance(videos, list):
            raise InputError(f"{m.path}: field 'videos' must be a list")
        names = {f.name for f in Entry.__dataclass_fields__.values()}
        for i, raw in enumerate(videos):
            if not isinstance(raw, dict) or not isinstance(raw.get("video"), str):
                raise InputError(f"{m.path}: videos[{i}] must be a mapping with a 'video' name")
            try:
                e = Entry(**{k: v for k, v in raw.items() if k in names})
            except TypeError as exc:
                raise InputError(f"{m.path}: videos[{i}]: {exc}") from None
            m.entries[e.video] = e
        return m

    def is_done(self, video: str, input_fp: Mapping[str, Any], options: str) -> bool:
        """Whether ``video`` was finished from the same input and options, and its outputs
        are all still there."""
        e = self.entries.get(video)
        return (
            e is not None
            and e.status == "done"
            and e.input == dict(input_fp)
            and e.options == options
            and all(Path(p).exists() for p in e.outputs)
        )

    def owns(self, path: str | os.PathLike[str]) -> bool:
        """Whether ``path`` is an output an earlier run of this campaign wrote."""
        p = os.path.abspath(path)
        return any(os.path.abspath(q) == p for e in self.entries.values() for q in e.outputs)

    def record(self, entry: Entry) -> None:
        """Add or replace ``entry`` and write the manifest (atomically)."""
        from stvision.outputs import AtomicFile

        self.entries[entry.video] = entry
        data = {
            "format": MANIFEST_FORMAT,
            "videos": [asdict(e) for e in self.entries.values()],
        }
        with AtomicFile(self.path, "w") as out:
            json.dump(data, out.file, indent=1)
            out.file.write("\n")

    def counts(self) -> dict[str, int]:
        """Number of entries per status."""
        out: dict[str, int] = {}
        for e in self.entries.values():
            out[e.status] = out.get(e.status, 0) + 1
        return out


def fingerprint(video: str | os.PathLike[str]) -> dict[str, Any]:
    """What identifies a video's contents cheaply: its size and modification time (ns); for
    a folder of images, their number, total size and newest modification time."""
    p = Path(video)
    try:
        if p.is_dir():
            files = [f for f in sorted(p.iterdir()) if f.is_file()]
            stats = [f.stat() for f in files]
            return {
                "files": len(files),
                "size": sum(s.st_size for s in stats),
                "mtime_ns": max((s.st_mtime_ns for s in stats), default=0),
            }
        st = p.stat()
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    except OSError:
        return {"missing": True}


def _file_digest(path: str | None) -> str:
    if path is None:
        return ""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return "unreadable"


def options_key(options: Mapping[str, Any], files: Iterable[str | None] = ()) -> str:
    """A digest of the options of a run and the contents of the files it reads besides the
    video (targets, camera): a changed option or file makes a done video stale."""
    h = hashlib.sha256()
    h.update(json.dumps(dict(options), sort_keys=True, default=repr).encode())
    for f in files:
        h.update(_file_digest(f).encode())
    return h.hexdigest()[:32]


def status_of(code: int) -> str:
    """Manifest status of an exit status."""
    return "done" if code == 0 else "interrupted" if code == 130 else "failed"


# ---------------------------------------------------------------------------- executors


def _local(
    work: Callable[[str, dict[str, Any]], Outcome],
    jobs: Sequence[tuple[str, dict[str, Any]]],
    processes: int,
) -> Iterator[tuple[Outcome, float]]:
    if processes <= 1:
        for v, kw in jobs:
            t0 = time.monotonic()
            yield work(v, kw), time.monotonic() - t0
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")
    started = time.monotonic()
    with ProcessPoolExecutor(max_workers=min(processes, len(jobs)), mp_context=ctx) as ex:
        futs = {ex.submit(work, v, kw): v for v, kw in jobs}
        try:
            for fut in as_completed(futs):
                yield fut.result(), time.monotonic() - started
        except KeyboardInterrupt:
            # the workers got the signal too: each writes what it measured; collect them
            for fut in futs:
                with contextlib.suppress(Exception):
                    if not fut.done() or fut.exception() is None:
                        yield fut.result(), time.monotonic() - started
            raise


def connect(address: str, timeout_s: float = 10.0) -> Any:
    """A ``distributed.Client`` of the scheduler at ``address`` (``tcp://HOST:PORT``).

    Raises
    ------
    ClusterError
        ``distributed`` is not installed, or the scheduler does not answer within
        ``timeout_s``.
    """
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError(
            "--cluster needs the 'distributed' package: pip install 'stvision[cluster]'"
        ) from None
    try:
        return Client(address, timeout=f"{timeout_s:g}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(
            f"--cluster {address}: cannot reach the Dask scheduler ({type(exc).__name__}: "
            f"{exc}); start one with 'dask scheduler' (see docs/campaigns.md)"
        ) from None


def _dask(
    work: Callable[[str, dict[str, Any]], Outcome],
    jobs: Sequence[tuple[str, dict[str, Any]]],
    client: Any,
) -> Iterator[tuple[Outcome, float]]:
    from distributed import as_completed

    started = time.monotonic()
    futs = [
        client.submit(work, v, kw, key=f"stvision-extract-{i}-{Path(v).name}", pure=False)
        for i, (v, kw) in enumerate(jobs)
    ]
    by_key = {f.key: v for f, (v, _) in zip(futs, jobs, strict=True)}
    try:
        for fut in as_completed(futs):
            try:
                out = fut.result()
            except Exception as exc:  # a worker died or the task raised
                out = (by_key[fut.key], 1, f"error: the cluster's worker failed: {exc}")
            yield out, time.monotonic() - started
    except KeyboardInterrupt:
        client.cancel(futs)
        raise


def run_videos(
    work: Callable[[str, dict[str, Any]], Outcome],
    jobs: Sequence[tuple[str, dict[str, Any]]],
    manifest: Manifest,
    *,
    options: str,
    outputs_of: Callable[[str], list[str]],
    processes: int = 1,
    client: Any = None,
    report: Callable[[str], None] = print,
    fingerprints: Mapping[str, Mapping[str, Any]] | None = None,
) -> int:
    """Run ``work(video, kwargs)`` for every job not done yet; record each in ``manifest``.

    Parameters
    ----------
    work : callable
        Picklable (by reference) function doing one video; returns
        ``(video, exit status, summary)``.
    jobs : sequence of (video, kwargs)
        Every video of the campaign.
    manifest : Manifest
        Read for what is done, updated after every video.
    options : str
        :func:`options_key` of this run.
    outputs_of : callable
        The output files of a video.
    processes : int
        Local processes (ignored with ``client``).
    client : distributed.Client, optional
        Run on this Dask cluster instead.
    report : callable
        Receives one line (or block) per video: skipped, or its summary with its place
        in the campaign ``[k/n]``.
    fingerprints : mapping, optional
        :func:`fingerprint` of each video, when the caller has taken them already (the
        skip decision and the manifest then rest on one look at each file).

    Returns
    -------
    int
        The worst exit status (0 when every video is done, also when skipped).
    """
    todo = []
    skipped = 0
    fps = {v: dict(fingerprints[v]) if fingerprints and v in fingerprints else fingerprint(v)
           for v, _ in jobs}  # fmt: skip
    for v, kw in jobs:
        if manifest.is_done(v, fps[v], options):
            skipped += 1
            report(f"{v}: skipped (done in an earlier run; {manifest.path})")
        else:
            todo.append((v, kw))
    n = len(todo)
    worst = 0
    done = 0
    if n == 0:
        return 0
    runner = _dask(work, todo, client) if client is not None else _local(work, todo, processes)
    try:
        for (video, code, text), seconds in runner:
            done += 1
            worst = max(worst, code)
            manifest.record(
                Entry(
                    video=video,
                    status=status_of(code),
                    exit_code=code,
                    outputs=[p for p in outputs_of(video) if Path(p).exists()],
                    input=fps.get(video, fingerprint(video)),
                    options=options,
                    summary=text,
                    seconds=round(seconds, 3),
                    finished_utc=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                )
            )
            shown = text if code in (0, 130) else f"{video}: {text}"
            report(f"[{done + skipped}/{n + skipped}] {shown}")
    except KeyboardInterrupt:
        return 130
    return worst
